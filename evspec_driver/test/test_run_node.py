"""ros_utils.run_node: how a node's main loop ends.

In a child process: run_node owns rclpy's default context and the signal handlers.
"""

import subprocess
import sys

import pytest

CHILD = '''
import sys
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from evspec_driver.ros_utils import run_node

def spin(self):
    if sys.argv[1] == 'after_shutdown':
        rclpy.shutdown()      # what rclpy's SIGINT handler does before the interrupt lands
    raise RuntimeError("Unable to convert call argument '0' to Python object")

SingleThreadedExecutor.spin = spin
sys.exit(run_node(lambda: Node('run_node_probe'), program='probe'))
'''


@pytest.mark.parametrize('case, code', [('after_shutdown', 0), ('context_ok', 1)])
def test_a_runtime_error_ends_cleanly_only_when_the_context_is_down(case, code, ros_env):
    # a SIGINT landing inside rclpy's C++ take: pybind11 reports the KeyboardInterrupt as
    # a RuntimeError after rclpy's handler shut the context down — a shutdown, exit 0; the
    # same error with the context still up is a real bug and must surface
    result = subprocess.run([sys.executable, '-c', CHILD, case], env=ros_env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == code, result.stderr
    if code:
        assert 'Unable to convert call argument' in result.stderr
