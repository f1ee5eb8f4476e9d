"""msg_bench: cost of filling a large EventPacket and its round-trip time over real DDS.

Prints human-readable lines, then one JSON object as the last line:
``fill_numpy_assign_s``, ``fill_fast_path_s``, ``fill_speedup``, ``round_trip_median_ms``,
``round_trip_p95_ms``, ``packet_bytes``, ``repeats``. Two nodes in this process (a pinger
and an echoer) on a private loopback-only ROS domain.
"""

import argparse
import json
import os
import time

import numpy as np


def _time_fill(words, repeats):
    from evspec_driver.conversions import set_packet_bytes
    from evspec_msgs.msg import EventPacket
    fast = []
    for _ in range(repeats):
        msg = EventPacket(encoding='evt3')
        start = time.perf_counter()
        set_packet_bytes(msg, words)
        fast.append(time.perf_counter() - start)
    msg = EventPacket(encoding='evt3')
    start = time.perf_counter()
    msg.events = words.view(np.uint8)  # the slow path DESIGN §7 warns about, timed once
    slow = time.perf_counter() - start
    return slow, float(np.median(fast))


def _time_round_trip(words, repeats, domain_id):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from evspec_driver.conversions import set_packet_bytes
    from evspec_driver.ros_utils import reliable_qos
    from evspec_msgs.msg import EventPacket

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=context)
    pinger = Node('msg_bench_pinger', context=context)
    echoer = Node('msg_bench_echoer', context=context)
    qos = reliable_qos(2)
    echo_publisher = echoer.create_publisher(EventPacket, 'pong', qos)
    echoer.create_subscription(EventPacket, 'ping', echo_publisher.publish, qos)
    returned = []
    pinger.create_subscription(EventPacket, 'pong', returned.append, qos)
    ping_publisher = pinger.create_publisher(EventPacket, 'ping', qos)
    for node in (pinger, echoer):
        executor.add_node(node)
    deadline = time.monotonic() + 10.0
    while (ping_publisher.get_subscription_count() == 0 or
           echo_publisher.get_subscription_count() == 0) and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    msg = EventPacket(height=480, width=640, encoding='evt3')
    set_packet_bytes(msg, words)
    times = []
    try:
        for seq in range(repeats + 1):
            msg.seq = seq
            returned.clear()
            start = time.perf_counter()
            ping_publisher.publish(msg)
            deadline = time.monotonic() + 10.0
            while not returned and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
            if not returned:
                raise RuntimeError(f'packet {seq} did not come back within 10 s')
            if seq:  # the first one warms the DDS buffers up
                times.append(time.perf_counter() - start)
        if not np.array_equal(np.frombuffer(returned[0].events, np.uint16), words):
            raise RuntimeError('the echoed packet differs from the one sent')
    finally:
        for node in (pinger, echoer):
            executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return times


def main(argv=None):
    """Entry point of ``ros2 run evspec_driver msg_bench``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--size-mb', type=float, default=11.0, help='packet size [MiB]')
    parser.add_argument('--repeats', type=int, default=10, help='round trips to time')
    parser.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 42)))
    args = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    words = np.random.default_rng(0).integers(0, 2**16, size=int(args.size_mb * 2**19),
                                              dtype=np.uint16)
    slow, fast = _time_fill(words, args.repeats)
    print(f'fill {words.nbytes / 2**20:.1f} MiB: numpy assign {slow * 1e3:.0f} ms, '
          f'fast path {fast * 1e3:.2f} ms')
    times = np.asarray(_time_round_trip(words, args.repeats, args.domain_id))
    print(f'round trip: median {np.median(times) * 1e3:.1f} ms over {len(times)}')
    print(json.dumps({
        'packet_bytes': int(words.nbytes), 'repeats': len(times),
        'fill_numpy_assign_s': round(slow, 4), 'fill_fast_path_s': round(fast, 6),
        'fill_speedup': round(slow / fast, 1),
        'round_trip_median_ms': round(float(np.median(times)) * 1e3, 2),
        'round_trip_p95_ms': round(float(np.percentile(times, 95)) * 1e3, 2),
    }))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
