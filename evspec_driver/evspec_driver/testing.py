"""Test helpers for spinning evspec nodes in-process, launch-free.

Used by the repo-level ``conftest.py`` fixtures and by anyone who wants to test these nodes
inside their own stack: a private :class:`rclpy.Context` per test on its own
``ROS_DOMAIN_ID``, and a bounded spin-until-predicate loop.
"""

import os
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor

LOCALHOST_ONLY = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def force_localhost_discovery():
    """Keep DDS discovery on loopback in this process (never multicast onto the LAN)."""
    os.environ.update(LOCALHOST_ONLY)


class RosTestContext:
    """A private rclpy context with its own executor; create nodes with ``context=self.context``.

    ``domain_id`` isolates the test's DDS traffic from other tests and other processes.
    """

    def __init__(self, domain_id):
        force_localhost_discovery()
        self.domain_id = int(domain_id)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self._nodes = []

    def add(self, node):
        """Register ``node`` with the executor (and for clean-up); return it."""
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, predicate, timeout_s=5.0, step_s=0.02):
        """Spin until ``predicate()`` is true or ``timeout_s`` passes; return the last value."""
        deadline = time.monotonic() + timeout_s
        value = predicate()
        while not value and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=step_s)
            value = predicate()
        return value

    def spin_for(self, duration_s, step_s=0.02):
        """Spin for ``duration_s`` seconds regardless of what happens."""
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=step_s)

    def wait_for_future(self, future, timeout_s=5.0):
        """Spin until ``future`` is done; return its result (raise TimeoutError if not done)."""
        if not self.spin_until(future.done, timeout_s):
            raise TimeoutError(f'future not done after {timeout_s} s')
        return future.result()

    def close(self):
        """Destroy every registered node and shut the context down."""
        for node in self._nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self._nodes.clear()
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)


# --- package contracts shared by every package's tests -----------------------------------

PEP257_IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107',
                 'D203', 'D213', 'D404']
"""ament's pep257 convention, with the summary on the docstring's first line (D212 kept,
D213 dropped), as PEP 257 itself recommends."""


def flake8_errors(package_dir):
    """Run flake8 with ament's configuration over ``package_dir``; return the error lines.

    Runs in a fresh interpreter: flake8 forks a process pool, and forking a test process
    that already runs rclpy / DDS threads can deadlock.
    """
    import re
    import subprocess
    import sys
    result = subprocess.run([sys.executable, '-m', 'ament_flake8.main', str(package_dir)],
                            capture_output=True, text=True, timeout=240)
    if result.returncode == 0:
        return []
    errors = [line for line in result.stdout.splitlines()
              if re.match(r'^\S+\.py:\d+:\d+: ', line)]
    return errors or [result.stdout[-2000:] + result.stderr[-2000:]]


def pep257_errors(package_dir):
    """Run ament_pep257 (first-line summaries) over ``package_dir``; return its exit code."""
    from ament_pep257.main import main
    return main(argv=['--ignore', *PEP257_IGNORE, '--', str(package_dir)])


def installed_executables(package):
    """List the executables ``ros2 run <package>`` would find: ``lib/<package>/*``.

    Resolves the package through the ament index, exactly as ``ros2 run`` does.
    """
    from ament_index_python.packages import get_package_prefix
    lib_dir = os.path.join(get_package_prefix(package), 'lib', package)
    if not os.path.isdir(lib_dir):
        return []
    return sorted(name for name in os.listdir(lib_dir)
                  if os.access(os.path.join(lib_dir, name), os.X_OK))


def console_scripts(setup_py):
    """Return the console-script names a package's setup.py declares."""
    import ast
    tree = ast.parse(open(setup_py).read())
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                ' = ' in node.value and ':' in node.value:
            names.append(node.value.split('=')[0].strip())
    return sorted(names)


def run_until_sigint(command, env, ready_text='ready', timeout_s=20.0):
    """Start ``command``, wait for ``ready_text`` in its output, send SIGINT, wait for exit.

    Returns (returncode, output). returncode is None if the process exited before it became
    ready (a crash at start-up) and -9 if it had to be killed (it ignored SIGINT).
    """
    import signal
    import subprocess
    import threading
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines = []
    ready = threading.Event()

    def read_output():
        for line in process.stdout:
            lines.append(line)
            if ready_text in line:
                ready.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    deadline = time.monotonic() + timeout_s
    while not ready.is_set() and process.poll() is None and time.monotonic() < deadline:
        ready.wait(0.05)
    if not ready.is_set():
        exited = process.poll() is not None
        if not exited:
            process.kill()
        process.wait()
        reader.join(2.0)
        return (None if exited else -9), ''.join(lines)
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        reader.join(2.0)
        return -9, ''.join(lines)
    reader.join(2.0)
    return process.returncode, ''.join(lines)


_BLOCK_ROS_IMPORTS = '''
import importlib, importlib.abc, pkgutil, sys
class _NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split('.')[0]
        if top in ('rclpy', 'rosidl_runtime_py') or top.endswith(('_msgs', '_srvs')):
            raise ImportError('core module imported ROS package ' + name)
        return None
sys.meta_path.insert(0, _NoRos())
import {package}.core as core
for info in pkgutil.walk_packages(core.__path__, core.__name__ + '.'):
    importlib.import_module(info.name)
    print('imported', info.name)
'''


def import_core_without_ros(package, env=None):
    """Import every module of ``<package>.core`` in a fresh interpreter with ROS blocked.

    Returns (returncode, output); a non-zero code means some core module needs rclpy or a
    message package (or fails to import at all).
    """
    import subprocess
    import sys
    result = subprocess.run([sys.executable, '-c', _BLOCK_ROS_IMPORTS.format(package=package)],
                            env=env, capture_output=True, text=True, timeout=120)
    return result.returncode, result.stdout + result.stderr


def package_contract_tests(package, package_dir):
    """Return the package-contract tests of one evspec package, for a test module's globals.

    Lint (ament_flake8 config, ament_pep257), the core importing without rclpy, every
    console script installed where ``ros2 run`` looks, nodes logging ``ready`` and exiting 0
    on SIGINT, tools answering ``--help``. Use in ``test/test_<pkg>_package_contract.py``::

        globals().update(package_contract_tests('evspec_depth', Path(__file__).parents[1]))
    """
    import subprocess
    from pathlib import Path

    import pytest
    package_dir = Path(package_dir)

    def test_flake8_ament_config():
        errors = flake8_errors(package_dir)
        assert not errors, '\n'.join(errors)

    def test_pep257():
        assert pep257_errors(package_dir) == 0, 'pep257 found docstring problems'

    def test_core_imports_without_ros():
        rc, output = import_core_without_ros(package)
        assert rc == 0, output

    def test_every_console_script_is_installed_where_ros2_run_looks():
        declared = console_scripts(package_dir / 'setup.py')
        installed = installed_executables(package)
        assert declared, 'setup.py declares no executables'
        missing = sorted(set(declared) - set(installed))
        assert not missing, f'not in lib/{package}/ (rebuild with make build?): {missing}'

    @pytest.mark.parametrize('executable', console_scripts(package_dir / 'setup.py'))
    def test_executable_starts_and_stops_cleanly(executable, ros_env):
        from ament_index_python.packages import get_package_prefix
        path = Path(get_package_prefix(package)) / 'lib' / package / executable
        if executable.endswith('_node'):
            rc, output = run_until_sigint([str(path)], ros_env, ready_text='ready')
            assert rc == 0, f'{executable} exit code {rc} on SIGINT:\n{output}'
        else:
            result = subprocess.run([str(path), '--help'], env=ros_env, capture_output=True,
                                    text=True, timeout=60)
            assert result.returncode == 0, result.stdout + result.stderr
            assert 'usage' in result.stdout.lower()

    return {name: value for name, value in locals().items() if name.startswith('test_')}
