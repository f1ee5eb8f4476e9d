"""demo: the main job of the stack, as far as it is built (``make demo``).

Today (issue 2): prints what is installed (ROS 2 wheels, the scientific stack, the evspec
packages and their executables as ``ros2 run`` resolves them), then proves the ROS graph
works: it starts every package's node as a separate process on a private loopback-only
domain, and waits until each is seen in the graph and publishing diagnostics. Exits 0 only
if all of them are. The last line of stdout is a JSON summary.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from importlib import metadata

PACKAGES = {
    'evspec_driver': 'driver_node',
    'evspec_depth': 'depth_node',
    'evspec_spectral': 'spectral_node',
    'evspec_segmentation': 'segmentation_node',
}
DISTRIBUTIONS = ('ros-jazzy-rclpy', 'ros-jazzy-rmw-fastrtps-cpp', 'ros-jazzy-common-interfaces',
                 'numpy', 'opencv-python-headless', 'open3d-cpu', 'rosbags', 'mcap', 'pytest')


def _installed_versions():
    versions = {}
    for name in DISTRIBUTIONS:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _graph_check(domain_id, timeout_s):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from evspec_driver.testing import installed_executables

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain_id))
    from ament_index_python.packages import get_package_prefix
    processes = {
        package: subprocess.Popen([os.path.join(get_package_prefix(package), 'lib', package, exe)],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for package, exe in PACKAGES.items() if exe in installed_executables(package)
    }
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    from rclpy.executors import SingleThreadedExecutor
    observer = Node('evspec_demo_observer', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(observer)
    reporting = set()

    def on_diagnostics(array):
        for status in array.status:
            reporting.add(status.name.split(':')[0])

    observer.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    expected = {'evspec_' + package.split('_', 1)[1] for package in processes}
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and not expected <= reporting:
            executor.spin_once(timeout_sec=0.1)
        in_graph = set(observer.get_node_names())
    finally:
        executor.remove_node(observer)
        observer.destroy_node()
        rclpy.try_shutdown(context=context)
        for process in processes.values():
            process.send_signal(signal.SIGINT)
        exit_codes = {package: process.wait(timeout=10) for package, process in processes.items()}
    return {'nodes_expected': sorted(expected), 'nodes_in_graph': sorted(in_graph & expected),
            'nodes_reporting': sorted(reporting & expected), 'exit_codes': exit_codes,
            'missing_executables': sorted(set(PACKAGES) - set(processes))}


def main(argv=None):
    """Entry point of ``make demo`` / ``ros2 run evspec_driver demo``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--timeout', type=float, default=20.0, help='graph check limit [s]')
    parser.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 42)))
    args = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from evspec_driver.testing import installed_executables
    versions = _installed_versions()
    print(f'python {sys.version.split()[0]}')
    for name, version in versions.items():
        print(f'  {name:28s} {version or "MISSING"}')
    executables = {package: installed_executables(package) for package in PACKAGES}
    for package, names in executables.items():
        print(f'  ros2 run {package:20s} {" | ".join(names) or "NOTHING INSTALLED"}')
    graph = _graph_check(args.domain_id, args.timeout)
    ok = (graph['nodes_reporting'] == graph['nodes_expected'] and not graph['missing_executables']
          and all(code == 0 for code in graph['exit_codes'].values()))
    print(f'ROS graph: {len(graph["nodes_reporting"])}/{len(PACKAGES)} nodes seen and reporting '
          f'diagnostics on loopback domain {args.domain_id}: {"OK" if ok else "FAILED"}')
    print(json.dumps({'ok': ok, 'versions': versions, 'executables': executables, **graph}))
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
