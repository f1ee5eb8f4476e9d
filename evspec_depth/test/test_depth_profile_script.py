"""scripts/profile_kernel.py: perf samples of numba code mapped to its functions and loops."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / 'scripts' / 'profile_kernel.py'

pytestmark = pytest.mark.skipif(not SCRIPT.exists(),
                                reason='scripts/ is not beside this package (colcon install)')


def _module():
    spec = importlib.util.spec_from_file_location('profile_kernel', SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_samples_are_attributed_to_the_function_and_block_that_hold_them():
    pk = _module()
    # two loaded objects: a (entry at 0x1000 + 0x40, size 0x100) and b (0x5000, 0x80)
    regions = sorted([(0x1040, 0x1140, 'kernel_a', 'a.o', 0x1000),
                      (0x5000, 0x5080, 'kernel_b', 'b.o', 0x5000)])
    ips = [0x1040, 0x1041, 0x107f, 0x1080, 0x5010, 0x9999, 0x0fff, 0x1140]
    functions, blocks, offsets = pk.attribute(ips, regions)
    assert functions == {'kernel_a': 4, 'kernel_b': 1}      # 0x9999, 0xfff, 0x1140 outside
    assert blocks[('kernel_a', 'a.o', 0x40)] == 3            # offsets 0x40, 0x41, 0x7f
    assert blocks[('kernel_a', 'a.o', 0x80)] == 1
    assert blocks[('kernel_b', 'b.o', 0x00)] == 1
    assert offsets[('a.o', 0x41)] == 1


def test_without_perf_it_says_why_and_exits_2(monkeypatch, capsys):
    pk = _module()
    monkeypatch.setattr(pk.shutil, 'which', lambda name: None)
    assert pk.main(['--kernel', 'lateral_refine']) == 2
    assert 'perf is not installed' in capsys.readouterr().err


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(SCRIPT.parents[1] / p) for p in ('evspec_depth', 'evspec_driver')]
        + [os.environ.get('PYTHONPATH', '')]))


@pytest.mark.slow
def test_a_failing_perf_is_reported_apart_from_the_kernel(tmp_path):
    fake = tmp_path / 'bin'
    fake.mkdir()
    (fake / 'perf').write_text('#!/bin/sh\necho "perf: cannot open events" >&2\nexit 1\n')
    (fake / 'perf').chmod(0o755)
    env = _env()
    env['PATH'] = f'{fake}{os.pathsep}{env["PATH"]}'
    run = subprocess.run([sys.executable, str(SCRIPT), '--kernel', 'lateral_refine',
                          '--seconds', '1', '--out', str(tmp_path / 'p')],
                         capture_output=True, text=True, env=env, timeout=240)
    assert run.returncode == 3, run.stderr[-2000:]
    assert 'perf record failed' in run.stderr and 'cannot open events' in run.stderr
    assert run.stdout == ''


@pytest.mark.slow
def test_a_kernel_profile_names_the_kernel_as_the_hot_function(tmp_path):
    pk = _module()
    problem = pk.perf_problem()
    if problem:
        pytest.skip(problem)
    run = subprocess.run([sys.executable, str(SCRIPT), '--kernel', 'lateral_refine',
                          '--seconds', '1', '--top', '3', '--out', str(tmp_path / 'p')],
                         capture_output=True, text=True, env=_env(), timeout=240)
    if run.returncode == 3 and 'Traceback' not in run.stderr:
        pytest.skip('perf cannot record here: ' + run.stderr.strip()[-300:])
    assert run.returncode == 0, run.stderr[-2000:]
    payload = json.loads(run.stdout)
    assert payload['kernel'] == 'lateral_refine' and payload['calls'] > 0
    assert payload['samples_in_numba_code'] > 0
    assert payload['functions'][0]['function'] == 'lateral_refine'
    assert payload['functions'][0]['share'] > 0.5
    assert len(payload['hot_blocks']) == 3
