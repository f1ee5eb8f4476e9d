"""ros_utils.run_node: how a node's main loop ends.

In a child process: run_node owns rclpy's default context and the signal handlers.
"""

import subprocess
import sys

import pytest

CHILD = '''
import os
import signal
import sys
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from evspec_driver.ros_utils import run_node

case = sys.argv[1]
calls = []
spin_once = SingleThreadedExecutor.spin_once

def fake_spin_once(self, timeout_sec=None):
    calls.append(timeout_sec)
    if case == 'after_shutdown':
        rclpy.shutdown()      # an rclpy.shutdown elsewhere in the process
        raise RuntimeError("Unable to convert call argument '0' to Python object")
    if case == 'context_ok':
        raise RuntimeError("Unable to convert call argument '0' to Python object")
    if len(calls) == 3:
        os.kill(os.getpid(), signal.SIGINT if case == 'sigint' else signal.SIGTERM)
    spin_once(self, timeout_sec)

class Probe(Node):
    def destroy_node(self):
        # the order run_node promises: the node goes while the context is still up
        print(f'destroy_node with context ok={self.context.ok()}', flush=True)
        return super().destroy_node()

SingleThreadedExecutor.spin_once = fake_spin_once
code = run_node(lambda: Probe('run_node_probe'), program='probe')
print(f'after the signal: {len(calls) - 3} more waits; context ok={rclpy.ok()}', flush=True)
sys.exit(code)
'''


def _run(case, ros_env):
    return subprocess.run([sys.executable, '-c', CHILD, case], env=ros_env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize('case, code', [('after_shutdown', 0), ('context_ok', 1)])
def test_a_runtime_error_ends_cleanly_only_when_the_context_is_down(case, code, ros_env):
    # the context shut down elsewhere in the process (rclpy.shutdown): a shutdown, exit 0;
    # the same error with the context still up and no signal is a real bug and must surface
    result = _run(case, ros_env)
    assert result.returncode == code, result.stderr
    if code:
        assert 'Unable to convert call argument' in result.stderr


@pytest.mark.parametrize('case', ['sigint', 'sigterm'])
def test_a_signal_stops_the_loop_and_the_node_goes_before_the_context(case, ros_env):
    # rclpy's own handler shut the context down from its thread while this one destroyed
    # the node (the teardown crashes of session 17): now the signal only stops the loop,
    # within one wait, and destroy_node runs with the context still up
    result = _run(case, ros_env)
    assert result.returncode == 0, result.stderr
    assert 'destroy_node with context ok=True' in result.stdout, result.stdout
    assert 'after the signal: 0 more waits; context ok=False' in result.stdout, result.stdout


SLOW_TEARDOWN = '''
import sys
import time
from rclpy.node import Node
import evspec_driver.ros_utils as ros_utils

class SlowToGo(Node):
    def __init__(self):
        super().__init__('slow_teardown_probe')

    def destroy_node(self):
        time.sleep(1.5)       # a teardown stuck (in DDS, say) past the report time
        return super().destroy_node()

ros_utils.TEARDOWN_REPORT_S = 0.3
import os, signal, threading
threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
sys.exit(ros_utils.run_node(SlowToGo, program='probe'))
'''


def test_a_teardown_that_hangs_prints_every_threads_stack(ros_env):
    # the log of a node that does not exit then says where it is stuck (a CI machine's
    # logs are all there is); the node still exits 0 once the teardown is done
    result = subprocess.run([sys.executable, '-c', SLOW_TEARDOWN], env=ros_env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert 'most recent call first' in result.stderr, result.stderr
    assert 'in destroy_node' in result.stderr, result.stderr
