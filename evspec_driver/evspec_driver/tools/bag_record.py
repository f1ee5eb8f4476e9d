"""bag_record: record topics of a running evspec graph into a rosbag2 MCAP bag.

Writes ``OUT/metadata.yaml`` + ``OUT/OUT.mcap`` with message definitions and the offered
QoS embedded (``ros2 bag play`` and Foxglove open it). Stops after ``--duration`` seconds,
``--max-messages`` messages, or Ctrl-C. Last stdout line: JSON with per-topic counts,
bytes, MB/s and (``--count-events``) Mev/s.
"""

import argparse
import json
import os
import signal
import sys
import time

DEFAULT_TOPICS = ('events', 'rig_state', 'camera_info', 'projector/camera_info')


def main(argv=None):
    """Entry point of ``ros2 run evspec_driver bag_record``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--out', required=True, help='new bag folder to create')
    parser.add_argument('--topics', nargs='+', default=list(DEFAULT_TOPICS),
                        help='topics to record (relative names resolve in --namespace)')
    parser.add_argument('--namespace', default='', help='namespace of the recorder node')
    parser.add_argument('--duration', type=float, default=0.0, help='stop after [s]; 0 = never')
    parser.add_argument('--max-messages', type=int, default=0, help='stop after N; 0 = never')
    parser.add_argument('--count-events', action='store_true',
                        help='decode event packets at the end to report Mev/s')
    args = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

    import rclpy
    from rclpy.executors import ExternalShutdownException

    from evspec_driver.core.bags import BagError
    from evspec_driver.recording import BagRecorder

    rclpy.init(args=None)
    try:
        recorder = BagRecorder(args.out, args.topics, namespace=args.namespace or None)
    except BagError as error:
        print(f'bag_record: {error}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    stop = {'flag': False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(flag=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    started = time.monotonic()
    try:
        while not stop['flag'] and rclpy.ok():
            rclpy.spin_once(recorder, timeout_sec=0.05)
            total = sum(recorder.counts.values())
            if args.max_messages and total >= args.max_messages:
                break
            if args.duration and time.monotonic() - started >= args.duration:
                break
    except ExternalShutdownException:
        pass
    counts = recorder.close()
    summary = _summary(recorder, counts, args)
    recorder.destroy_node()
    rclpy.try_shutdown()
    print(f'recorded {sum(counts.values())} messages into {args.out}')
    print(json.dumps(summary))
    return 0


def _summary(recorder, counts, args):
    span_s = ((recorder.last_ns - recorder.started_ns) / 1e9
              if recorder.started_ns is not None and recorder.last_ns != recorder.started_ns
              else 0.0)
    megabytes = recorder.bytes_written / 1e6
    summary = {'out': args.out, 'counts': counts, 'messages': sum(counts.values()),
               'span_s': round(span_s, 3), 'megabytes': round(megabytes, 3),
               'not_seen': recorder.pending_topics}
    if span_s:
        summary['mb_per_s'] = round(megabytes / span_s, 2)
    if args.count_events:
        from evspec_driver.core.bags import count_bag_events
        events = count_bag_events(args.out)
        summary['events'] = events
        if span_s:
            summary['mev_per_s'] = round(events / span_s / 1e6, 3)
    return summary


if __name__ == '__main__':
    raise SystemExit(main())
