"""bag_play: replay a rosbag2 bag with its original timing, QoS and a /clock.

Nodes started with ``use_sim_time:=true`` follow the bag's clock. ``--rate`` scales time,
``--loop`` restarts at the end, ``--start-offset`` skips the first seconds. Last stdout
line: JSON with per-topic published counts.
"""

import argparse
import json
import os
import signal
import sys


def main(argv=None):
    """Entry point of ``ros2 run evspec_driver bag_play``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='bag folder (metadata.yaml + .mcap)')
    parser.add_argument('--rate', type=float, default=1.0, help='time factor (> 0)')
    parser.add_argument('--loop', action='store_true', help='restart at the end')
    parser.add_argument('--start-offset', type=float, default=0.0, help='skip the first [s]')
    parser.add_argument('--topics', nargs='+', default=None, help='only these topics')
    parser.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    args = parser.parse_args(argv)
    if not args.rate > 0:
        parser.error(f'--rate must be > 0, got {args.rate}')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

    import rclpy

    from evspec_driver.core.bags import BagError
    from evspec_driver.recording import BagPlayer

    rclpy.init(args=None)
    try:
        player = BagPlayer(args.bag, rate=args.rate, loop=args.loop,
                           start_offset_s=args.start_offset, topics=args.topics,
                           publish_clock=not args.no_clock)
    except BagError as error:
        print(f'bag_play: {error}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    if not player.published:
        print(f'bag_play: {args.bag}: no topic to replay '
              f'({player.skipped_topics or "the bag is empty"})', file=sys.stderr)
        player.destroy_node()
        rclpy.try_shutdown()
        return 2
    signal.signal(signal.SIGINT, lambda *_: player.stop(0.0))
    signal.signal(signal.SIGTERM, lambda *_: player.stop(0.0))
    player.start()
    while not player.finished.is_set() and rclpy.ok():
        rclpy.spin_once(player, timeout_sec=0.05)
    error = player.error
    summary = {'bag': args.bag, 'published': dict(player.published),
               'loops': player.loops_done, 'skipped_topics': player.skipped_topics,
               'error': error}
    player.destroy_node()
    rclpy.try_shutdown()
    print(json.dumps(summary))
    if error:
        print(f'bag_play: {error}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
