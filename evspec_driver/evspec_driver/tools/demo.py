"""demo: the driver's part of the job — the live virtual rig recorded without loss.

(``make demo`` runs the whole job: ``evspec_segmentation``'s ``demo``.)

1. Prints what is installed (ROS 2 wheels, the scientific stack, and every package's
   executables as ``ros2 run`` resolves them).
2. Starts the real nodes as separate processes on a private loopback-only domain:
   driver_node on the live virtual rig (portable rig, canopy scene), bag_record recording
   ``events``, ``rig_state``, ``camera_info`` and ``projector/camera_info`` into
   ``OUT/demo_bag`` (rosbag2 MCAP), and the depth / spectral / segmentation nodes.
3. Once every node reports and events flow (``make setup`` compiled their numba kernels;
   a cold cache costs the depth node a minute of compiling at its first start), it lets the
   rig stream for ``--seconds``, stops the nodes, reads the bag back and prints a summary:
   events/s, packets, packets lost (sequence gaps) and the driver's own drop counter.

Exits 0 only if every node came up, the bag holds events and nothing was lost. The last
line of stdout is a JSON summary; each process logs to ``OUT/demo_logs/NAME.log``, and the
summary's ``failures`` quotes the log tail of every node that failed or never reported.
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

NODES = {
    'evspec_driver': 'driver_node',
    'evspec_depth': 'depth_node',
    'evspec_spectral': 'spectral_node',
    'evspec_segmentation': 'segmentation_node',
}
DISTRIBUTIONS = ('ros-jazzy-rclpy', 'ros-jazzy-rmw-fastrtps-cpp', 'ros-jazzy-common-interfaces',
                 'numpy', 'opencv-python-headless', 'open3d-cpu', 'rosbags', 'mcap', 'pytest',
                 'numba')
STOP_TIMEOUT_S = 20.0    # a node's time to exit after SIGINT before SIGABRT
RECORDED_TOPICS = ('events', 'rig_state', 'camera_info', 'projector/camera_info')


def _installed_versions():
    versions = {}
    for name in DISTRIBUTIONS:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _executable(package, name):
    from ament_index_python.packages import get_package_prefix
    return os.path.join(get_package_prefix(package), 'lib', package, name)


def _watch_graph(domain_id, expected, seconds, startup_timeout_s=120.0):
    """Wait until every node reports and the driver streams, then watch ``seconds`` more.

    The first start after an install compiles the numba kernels (several seconds), so the
    timed window only opens once events flow. Returns (nodes reporting, nodes in the
    graph, the driver's last diagnostic values).
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    observer = Node('evspec_demo_observer', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(observer)
    reporting, driver_values = set(), {}

    def on_diagnostics(array):
        for status in array.status:
            name = status.name.split(':')[0]
            reporting.add(name)
            if name == 'evspec_driver':
                driver_values.update({v.key: v.value for v in status.values})

    def streaming():
        return expected <= reporting and int(driver_values.get('published_packets', 0)) > 0

    observer.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    deadline = time.monotonic() + startup_timeout_s
    try:
        while time.monotonic() < deadline and not streaming():
            executor.spin_once(timeout_sec=0.1)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        in_graph = set(observer.get_node_names())
    finally:
        executor.remove_node(observer)
        observer.destroy_node()
        rclpy.try_shutdown(context=context)
    return sorted(reporting & expected), sorted(in_graph & expected), driver_values


def _bag_summary(bag):
    from evspec_driver.core.bags import BagReader, deserialize
    from evspec_driver.core.packets import evt3_event_count
    counts, seqs, events = {}, [], 0
    with BagReader(bag) as reader:
        for info in reader.topics():
            counts[info.name] = info.count
        for topic, msgtype, _, cdr in reader.messages(topics=['/events']):
            msg = deserialize(cdr, msgtype)
            seqs.append(int(msg.seq))
            events += evt3_event_count(np.asarray(msg.events).view('<u2'))[0]
        span_s = (reader.end_time_ns - reader.start_time_ns) / 1e9
    gaps = int(np.sum(np.diff(seqs) - 1)) if len(seqs) > 1 else 0
    return {'topics': counts, 'packets': len(seqs), 'events': events,
            'span_s': round(span_s, 2), 'events_per_s': round(events / span_s) if span_s else 0,
            'packets_lost_seq_gaps': gaps}


def _log_tail(path, chars=500):
    """Return the last ``chars`` characters of a node's log (or why there is none)."""
    try:
        return path.read_bytes()[-chars:].decode(errors='replace').strip()
    except OSError as error:
        return f'(no log: {error})'


def _stop(processes, timeout_s=STOP_TIMEOUT_S):
    """Stop the processes one after another, the last started first.

    Returns ``(codes, exit_s)``: each process's exit code, and its seconds from its SIGINT
    to its exit.

    Each gets SIGINT and, once it has exited, the one started before it (the source before
    its consumers, a recorder after what it records): a node then tears down while
    its peers are still there. Stopped all at once, every participant destroys its
    endpoints while the others' leave — the window of Fast DDS's destruction deadlocks
    (eProsima/Fast-DDS#6193, #6502), and one CI run here saw driver_node not exit.
    """
    codes, exit_s = {}, {}
    for name, process in reversed(processes.items()):
        sent = time.monotonic()
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            codes[name] = process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            # a node that ignores Ctrl-C: SIGABRT first, so that its faulthandler (run_node)
            # writes every thread's stack to its log — then kill it. The code says so: a
            # bare -6 would read like a crash of the node's own
            process.send_signal(signal.SIGABRT)
            try:
                code = process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                code = process.wait()
            codes[name] = f'{code} (still running {timeout_s:g} s after SIGINT: SIGABRT sent)'
        exit_s[name] = round(time.monotonic() - sent, 2)
    return codes, exit_s


def main(argv=None):
    """Entry point of ``ros2 run evspec_driver demo``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=5.0, help='live run length [s]')
    parser.add_argument('--out', default='out', help='output folder')
    parser.add_argument('--scene', default='canopy', help='virtual-rig scene')
    parser.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 42)))
    args = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain_id))
    from evspec_driver.testing import installed_executables

    versions = _installed_versions()
    print(f'python {sys.version.split()[0]}')
    for name, version in versions.items():
        print(f'  {name:28s} {version or "MISSING"}')
    executables = {package: installed_executables(package) for package in NODES}
    for package, names in executables.items():
        print(f'  ros2 run {package:20s} {" | ".join(names) or "NOTHING INSTALLED"}')

    out = Path(args.out)
    bag = out / 'demo_bag'
    shutil.rmtree(bag, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    # each process logs to a file: a pipe nobody reads until the end blocks a chatty node
    logs = out / 'demo_logs'
    logs.mkdir(exist_ok=True)
    commands = {'bag_record': [_executable('evspec_driver', 'bag_record'), '--out', str(bag),
                               '--topics', *RECORDED_TOPICS]}
    for package, exe in NODES.items():
        commands[exe] = [_executable(package, exe)]
        if exe == 'driver_node':
            commands[exe] += ['--ros-args', '-p', f'scene:={args.scene}']
    processes = {}
    for name, command in commands.items():
        with open(logs / f'{name}.log', 'wb') as log:
            processes[name] = subprocess.Popen(command, env=env, stdout=log,
                                               stderr=subprocess.STDOUT)
        if name == 'bag_record':
            time.sleep(1.0)  # the recorder subscribes as soon as publishers appear
    print(f'running the virtual rig live for {args.seconds:g} s (scene {args.scene}) ...',
          flush=True)
    expected = set(NODES)       # each node reports under its package's name
    reporting, in_graph, driver = _watch_graph(args.domain_id, expected, args.seconds)
    codes, exit_s = _stop(processes)
    silent = {exe for package, exe in NODES.items() if package not in reporting}
    failures = {name: _log_tail(logs / f'{name}.log') for name in processes
                if codes[name] != 0 or name in silent}
    summary = {'versions': versions, 'executables': executables,
               'nodes_reporting': reporting, 'nodes_in_graph': in_graph, 'exit_codes': codes,
               'exit_s': exit_s,
               'failures': failures, 'bag': str(bag)}
    try:
        summary['recorded'] = _bag_summary(bag)
    except Exception as error:  # the bag is what the demo is for: report why it is missing
        summary['recorded'] = {'error': str(error)}
    recorded = summary['recorded']
    summary['driver'] = {key: driver.get(key) for key in (
        'event_rate_ev_s', 'packet_rate_hz', 'dropped_packets', 'backlog_packets',
        'delay_median_ms', 'delay_p95_ms', 'pacing_resets')}
    ok = (reporting == sorted(expected) and not failures and recorded.get('events', 0) > 0
          and recorded.get('packets_lost_seq_gaps', 1) == 0 and
          str(driver.get('dropped_packets', '0')) == '0')
    summary['ok'] = ok
    print(f'nodes reporting: {len(reporting)}/{len(NODES)}; bag {bag}: '
          f'{recorded.get("packets", 0)} packets, {recorded.get("events", 0)} events, '
          f'{recorded.get("events_per_s", 0) / 1e6:.2f} Mev/s, '
          f'{recorded.get("packets_lost_seq_gaps", "?")} lost, driver drops '
          f'{driver.get("dropped_packets", "?")}: {"OK" if ok else "FAILED"}')
    print(json.dumps(summary))
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
