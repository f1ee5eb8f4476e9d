"""Package contracts of evspec_spectral: lint, pure cores, and the `ros2 run` contract."""

from pathlib import Path

import pytest

from evspec_driver import testing

PACKAGE = 'evspec_spectral'
PACKAGE_DIR = Path(__file__).resolve().parents[1]


def test_flake8_ament_config():
    errors = testing.flake8_errors(PACKAGE_DIR)
    assert not errors, '\n'.join(errors)


def test_pep257():
    assert testing.pep257_errors(PACKAGE_DIR) == 0, 'pep257 found docstring problems'


def test_core_imports_without_ros():
    rc, output = testing.import_core_without_ros(PACKAGE)
    assert rc == 0, output


def test_every_console_script_is_installed_where_ros2_run_looks():
    declared = testing.console_scripts(PACKAGE_DIR / 'setup.py')
    installed = testing.installed_executables(PACKAGE)
    assert declared, 'setup.py declares no executables'
    missing = sorted(set(declared) - set(installed))
    assert not missing, f'not in lib/{PACKAGE}/ (rebuild with make build?): {missing}'


@pytest.mark.parametrize('executable', testing.console_scripts(PACKAGE_DIR / 'setup.py'))
def test_executable_starts_and_stops_cleanly(executable, ros_env):
    from ament_index_python.packages import get_package_prefix
    path = Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / executable
    if executable.endswith('_node'):
        rc, output = testing.run_until_sigint([str(path)], ros_env, ready_text='ready')
        assert rc == 0, f'{executable} exit code {rc} on SIGINT:\n{output}'
    else:
        import subprocess
        result = subprocess.run([str(path), '--help'], env=ros_env, capture_output=True,
                                text=True, timeout=60)
        assert result.returncode == 0, result.stdout + result.stderr
        assert 'usage' in result.stdout.lower()
