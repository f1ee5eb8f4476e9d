"""stream_bench: driver_node and bag_record throughput, measured over real DDS.

Three measurements, each with the real executables as separate processes on a private
loopback-only domain:

- ``sim``: driver_node on the live virtual rig (portable rig, ``--scene``) for
  ``--seconds``: achieved frame rate (EXT_TRIGGER vsyncs received per second), event rate,
  the driver process's CPU % (of one core) and the end-to-end delay from a packet's last
  simulated sensor time to its publication (the driver's own diagnostic, median / p95).
- ``raw``: driver_node replaying a RAW file as fast as possible (``realtime:=false``,
  looping): Mev/s published, counted by this process.
- ``record``: bag_record (separate process) under virtual-rig scan packets published for
  ``--seconds`` at 1x, 2x, 3x, 4x the live rate: the highest sustained rate with zero loss
  (every packet in the bag, in order, bytes identical by SHA-256), as MB/s and Mev/s.

Last stdout line: one JSON object with a key per measurement.
"""

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _executable(name):
    from ament_index_python.packages import get_package_prefix
    return str(Path(get_package_prefix('evspec_driver')) / 'lib' / 'evspec_driver' / name)


class _Listener:
    """An in-process rclpy context with one node; spin it with :meth:`spin_for`."""

    def __init__(self, domain_id):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('stream_bench', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_for(self, seconds, until=None):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not (until and until()):
            self.executor.spin_once(timeout_sec=0.01)

    def close(self):
        import rclpy
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _stop(process):
    import signal
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def bench_sim(env, domain_id, seconds, scene):
    """Measure driver_node's sim backend; return a dict."""
    import psutil
    from diagnostic_msgs.msg import DiagnosticArray

    from evspec_driver.core.packets import evt3_event_count
    from evspec_driver.ros_utils import events_qos
    from evspec_msgs.msg import EventPacket
    driver = subprocess.Popen([_executable('driver_node'), '--ros-args', '-p', f'scene:={scene}'],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listener = _Listener(domain_id)
    counts = {'packets': 0, 'events': 0, 'triggers': 0}
    diagnostics = []

    def on_packet(msg):
        events, triggers = evt3_event_count(np.frombuffer(msg.events, np.uint16))
        counts['packets'] += 1
        counts['events'] += events
        counts['triggers'] += triggers

    listener.node.create_subscription(EventPacket, 'events', on_packet, events_qos(1000))
    listener.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    try:
        listener.spin_for(30.0, until=lambda: counts['packets'] > 100)  # warm-up
        process = psutil.Process(driver.pid)
        cpu_start, wall_start = process.cpu_times(), time.monotonic()
        start = dict(counts)
        diagnostics.clear()
        listener.spin_for(seconds)
        cpu_end, wall = process.cpu_times(), time.monotonic() - wall_start
    finally:
        _stop(driver)
        listener.close()
    delay = {}
    for array in diagnostics:
        for status in array.status:
            values = {v.key: v.value for v in status.values}
            if status.name.startswith('evspec_driver') and 'delay_median_ms' in values:
                delay = {'delay_median_ms': float(values['delay_median_ms']),
                         'delay_p95_ms': float(values['delay_p95_ms']),
                         'dropped_packets': int(values['dropped_packets']),
                         'pacing_resets': int(values['pacing_resets'])}
    cpu_s = (cpu_end.user - cpu_start.user) + (cpu_end.system - cpu_start.system)
    events = counts['events'] - start['events']
    frames = counts['triggers'] - start['triggers']
    return {'scene': scene, 'seconds': round(wall, 2), 'frame_rate_hz': round(frames / wall, 2),
            'event_rate_mev_s': round(events / wall / 1e6, 3),
            'events_per_frame': round(events / max(frames, 1)),
            'packets_per_s': round((counts['packets'] - start['packets']) / wall, 1),
            'cpu_percent_of_one_core': round(100 * cpu_s / wall, 1), **delay}


def bench_raw(env, domain_id, path, seconds):
    """Measure driver_node's raw backend as fast as possible; return a dict."""
    from evspec_driver.core.packets import evt3_event_count
    from evspec_driver.ros_utils import events_qos
    from evspec_msgs.msg import EventPacket
    driver = subprocess.Popen([_executable('driver_node'), '--ros-args', '-p', 'backend:=raw',
                               '-p', f'input_path:={path}', '-p', 'realtime:=false',
                               '-p', 'loop:=true'],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listener = _Listener(domain_id)
    counts = {'events': 0, 'packets': 0}

    def on_packet(msg):
        counts['events'] += evt3_event_count(np.frombuffer(msg.events, np.uint16))[0]
        counts['packets'] += 1

    listener.node.create_subscription(EventPacket, 'events', on_packet, events_qos(1000))
    try:
        listener.spin_for(30.0, until=lambda: counts['packets'] > 50)
        start, started = dict(counts), time.monotonic()
        listener.spin_for(seconds)
        wall = time.monotonic() - started
    finally:
        _stop(driver)
        listener.close()
    return {'file': Path(path).name, 'seconds': round(wall, 2),
            'mev_s_published': round((counts['events'] - start['events']) / wall / 1e6, 3),
            'packets_per_s': round((counts['packets'] - start['packets']) / wall, 1)}


def _scan_packets(frames, scene):
    from evspec_driver.core.packets import EventPacketizer
    from evspec_driver.core.virtual_rig import VirtualRig
    rig = VirtualRig(scene, 'portable', encode=False)
    packetizer = EventPacketizer(1000, width=rig.width, height=rig.height)
    chunks = []
    for _ in range(frames):
        frame = rig.frame()
        chunks += packetizer.feed(frame.events, frame.triggers)
    return chunks + packetizer.flush(), rig.calibration.scan.frame_period_us


def bench_record(env, domain_id, scene, factors, frames, seconds):
    """Highest sustained zero-loss rate into bag_record (a separate process); return a dict.

    Each trial publishes recorded virtual-rig scan packets for ``seconds`` at ``factor``
    times the live rate (cycling over ``frames`` frames of packets, each with a new seq)
    and checks that the bag holds every packet, in order, bytes identical. The sustained
    rate is what the recorder itself wrote per second: bytes / (last - first receive time
    in the bag), so buffering cannot flatter it.
    """
    from evspec_driver.conversions import set_packet_bytes
    from evspec_driver.core.bags import BagReader, deserialize
    from evspec_driver.ros_utils import events_qos
    from evspec_msgs.msg import EventPacket
    chunks, frame_us = _scan_packets(frames, scene)
    live_packets_per_s = len(chunks) / (frames * frame_us / 1e6)
    digests = [hashlib.sha256(c.payload).hexdigest() for c in chunks]
    trials = []
    workdir = Path(tempfile.mkdtemp(prefix='evspec_stream_bench_'))
    try:
        for factor in factors:
            bag = workdir / f'bag_{factor}x'
            recorder = subprocess.Popen([_executable('bag_record'), '--out', str(bag),
                                         '--topics', 'events'], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            listener = _Listener(domain_id)
            publisher = listener.node.create_publisher(EventPacket, 'events', events_qos(100))
            listener.spin_for(20.0, until=lambda: publisher.get_subscription_count() > 0)
            listener.spin_for(1.0)
            count = int(seconds * live_packets_per_s * factor)
            msg = EventPacket(height=480, width=640, encoding='evt3')
            started = time.monotonic()
            for seq in range(count):
                due = started + seq / (live_packets_per_s * factor)
                while time.monotonic() < due:
                    time.sleep(0)
                msg.seq = seq
                set_packet_bytes(msg, chunks[seq % len(chunks)].payload)
                publisher.publish(msg)
            took = time.monotonic() - started
            listener.spin_for(3.0)
            listener.close()
            _stop(recorder)
            got, stamps, size = [], [], 0
            with BagReader(bag) as reader:
                for _, msgtype, stamp, cdr in reader.messages():
                    packet = deserialize(cdr, msgtype)
                    got.append((int(packet.seq), hashlib.sha256(bytes(packet.events)).hexdigest()))
                    stamps.append(stamp)
                    size += len(packet.events)
            expected = [(seq, digests[seq % len(chunks)]) for seq in range(count)]
            lossless = got == expected
            span_s = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else took
            events = sum(chunks[seq % len(chunks)].event_count for seq, _ in got)
            trials.append({'factor': factor, 'publish_s': round(took, 2),
                           'record_span_s': round(span_s, 2), 'sent': count,
                           'recorded': len(got), 'lossless': lossless,
                           'sustained_mb_s': round(size / 1e6 / span_s, 1),
                           'sustained_mev_s': round(events / 1e6 / span_s, 2)})
            print('  record trial:', trials[-1], flush=True)
            shutil.rmtree(bag, ignore_errors=True)
            if not lossless:
                break
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    best = max((t for t in trials if t['lossless']), key=lambda t: t['sustained_mb_s'],
               default=None)
    return {'scene': scene, 'live_packets_per_s': round(live_packets_per_s, 1),
            'trials': trials,
            'zero_loss_mb_s': best['sustained_mb_s'] if best else 0.0,
            'zero_loss_mev_s': best['sustained_mev_s'] if best else 0.0}


def main(argv=None):
    """Entry point of ``ros2 run evspec_driver stream_bench``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', nargs='+', choices=['sim', 'raw', 'record'],
                        default=['sim', 'raw', 'record'])
    parser.add_argument('--seconds', type=float, default=10.0, help='per measurement [s]')
    parser.add_argument('--scene', default='canopy')
    parser.add_argument('--raw', default=None,
                        help='RAW file for the raw measurement (default: the shared Gen3 '
                             'EVT 2.0 sample, if present)')
    parser.add_argument('--factors', type=float, nargs='+', default=[1, 2, 3, 4])
    parser.add_argument('--record-frames', type=int, default=30,
                        help='distinct scan frames cycled through by the record trials')
    parser.add_argument('--domain-id', type=int, default=190)
    args = parser.parse_args(argv)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(args.domain_id))
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    result = {}
    if 'sim' in args.only:
        result['sim'] = bench_sim(env, args.domain_id, args.seconds, args.scene)
        print('sim:', result['sim'], flush=True)
    if 'raw' in args.only:
        from evspec_driver.core.codec_bench import default_prophesee_data_dir
        raw = args.raw or str(default_prophesee_data_dir() / 'evt2_sample.raw')
        if Path(raw).exists():
            result['raw'] = bench_raw(env, args.domain_id, raw, args.seconds)
        else:
            result['raw'] = {'skipped': f'{raw} not found; pass --raw FILE'}
        print('raw:', result['raw'], flush=True)
    if 'record' in args.only:
        result['record'] = bench_record(env, args.domain_id, args.scene, args.factors,
                                        args.record_frames, args.seconds)
        print('record:', result['record'], flush=True)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
