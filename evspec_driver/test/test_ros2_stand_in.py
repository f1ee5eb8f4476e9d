"""scripts/bin/ros2: the venv's stand-in for `ros2 run` / `ros2 pkg executables`."""

import subprocess
import sys
from pathlib import Path

ROS2 = Path(__file__).resolve().parents[2] / 'scripts' / 'bin' / 'ros2'


def _ros2(ros_env, *args):
    return subprocess.run([sys.executable, str(ROS2), *args], env=ros_env,
                          capture_output=True, text=True, timeout=60)


def test_ros2_run_starts_an_installed_tool_with_its_arguments(ros_env):
    result = _ros2(ros_env, 'run', 'evspec_depth', 'depth_offline', '--help')
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith('usage: depth_offline')


def test_ros2_pkg_executables_lists_the_nodes(ros_env):
    result = _ros2(ros_env, 'pkg', 'executables', 'evspec_depth')
    assert result.returncode == 0, result.stderr
    assert 'evspec_depth depth_node' in result.stdout.splitlines()


def test_unknown_package_executable_or_verb_is_a_clear_error(ros_env):
    missing = _ros2(ros_env, 'run', 'no_such_package', 'x')
    assert missing.returncode == 1 and "Package 'no_such_package' not found" in missing.stderr
    no_exe = _ros2(ros_env, 'run', 'evspec_depth', 'no_such_tool')
    assert no_exe.returncode == 1 and 'No executable found' in no_exe.stderr
    verb = _ros2(ros_env, 'topic', 'list')
    assert verb.returncode == 2 and 'usage: ros2 run' in verb.stderr
