"""make setup stops with one clear line naming a missing prerequisite."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize('missing, expected', [
    ('cmake', 'cmake not found'),
    ('python', 'no python3.11 found'),
])
def test_missing_prerequisite_is_named(missing, expected, tmp_path):
    tools = {'dirname', 'date', 'cmake', 'cc', 'c++', 'git', 'grep', 'id', 'ldconfig',
             'touch', 'cat', 'sha256sum', 'cut'}
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir()
    for name in tools - {missing}:
        found = shutil.which(name)
        if found:
            (bin_dir / name).symlink_to(found)
    if missing != 'python':
        (bin_dir / 'python3.11').symlink_to(shutil.which('python3.11') or
                                            shutil.which('python3'))
    env = {'PATH': str(bin_dir), 'HOME': str(tmp_path)}
    result = subprocess.run([shutil.which('bash'), str(ROOT / 'scripts' / 'setup.sh'),
                             '--no-build'], env=env, capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('evspec setup: ') and expected in lines[0], \
        result.stderr
