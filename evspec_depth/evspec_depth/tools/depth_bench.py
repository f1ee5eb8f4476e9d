"""depth_bench: per-scan speed of depth on one core, and the live node's latency.

Scans are VGA frames of the virtual rig (portable, full physics, EVT 3.0 encoded; scene
``plane`` at 0.6 m ≈ 307 k events by default). Measured per scan, medians and p95:

- ``median_ms`` / ``p95_ms``: depth from decoded events (``DepthEstimator.
  depth_from_events``: time map, latency field, lines, refinement, filter, triangulation);
- ``with_decode_median_ms`` / ``with_decode_p95_ms``: EVT 3.0 decode of the scan's bytes
  (from the decoder state the stream left before the scan, as in the node) + depth;
  ``decode_median_ms``: the decode alone; ``with_messages_median_ms`` / ``_p95_ms``: that
  + building the ``depth/image`` and ``depth/points`` messages
  (``evspec_depth.conversions``);
- ``at_close_median_ms`` / ``at_close_p95_ms``: what is left when a scan closes when the
  time map and the latency votes are built per 1 ms packet while it arrives (as
  ``DepthStream`` / depth_node do, up to the time the node's ``ScanAssembler`` closes it:
  ``close_after_us`` after the origin with the node's ``scan_tail_us``) and the rows
  whose latency field is settled are decoded in bands as they complete
  (``decode_while_arriving``; off with ``--no-decode-while-arriving``), the envelope's
  two passes and the sub-line fit, support filter and triangulation running over those
  rows too
  (``refine_while_arriving``, the close goes on after them;
  off with ``--no-refine-while-arriving``, here and in the live node);
  ``per_packet_ms_per_scan``: that work, summed over the scan's packets;
- ``stages_median_ms``: the pipeline's stages;
- ``latency_ms`` / ``latency_p95_ms`` (unless ``--no-latency``): driver_node (virtual rig,
  real time) in its own process (``--one-process``: in this one) and depth_node + the
  measuring subscriber in this process, on a private ROS domain; per received
  ``depth/image``: receive time − ``header.stamp`` (the ROS time the driver closed the
  packet holding the scan's last event), i.e. scan end → depth image in the subscriber;
  ``node_latency_median_ms``: the node's own part (receive of that packet → publish);
  ``--rate`` slows the virtual rig when the machine cannot sustain 60 scans/s.

Runs on one core: numba kernels are single threaded and the BLAS / OpenMP pools are pinned
to one thread. Like the nodes' ``main``, the bench keeps freed heap memory in the process
(``evspec_driver.core.memory``: no page faults for each scan's fresh megabyte buffers);
``--default-malloc`` measures glibc's defaults instead, here and in the driver process.
The last stdout line is the JSON.
"""

import argparse
import copy
import os
import subprocess
import sys
import time

for _name in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS',
              'NUMBA_NUM_THREADS'):
    os.environ.setdefault(_name, '1')

import numpy as np  # noqa: E402

from evspec_depth.tools.common import (add_depth_options, depth_config, fail,  # noqa: E402
                                       percentile, print_json)
from evspec_driver.core import memory  # noqa: E402


def build_parser():
    parser = argparse.ArgumentParser(prog='depth_bench', description=__doc__.split('\n')[0])
    parser.add_argument('--calib', default='portable')
    parser.add_argument('--scene', default='plane')
    parser.add_argument('--distance-m', type=float, default=0.6)
    parser.add_argument('--frames', type=int, default=30, help='scans timed')
    parser.add_argument('--warmup', type=int, default=3, help='scans before timing')
    parser.add_argument('--repeats', type=int, default=1, help='timings per scan')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--no-latency', action='store_true', help='skip the live-node part')
    parser.add_argument('--latency-s', type=float, default=6.0,
                        help='seconds of live streaming for the latency')
    parser.add_argument('--rate', type=float, default=1.0,
                        help="driver_node's time factor for the live part (1 = 60 scans/s; "
                             'lower when the machine cannot sustain 60 Hz)')
    parser.add_argument('--one-process', action='store_true',
                        help='live part: driver_node in this process too (the old setup; '
                             'the two nodes then compete for the GIL)')
    parser.add_argument('--packet-time-us', type=int, default=1000,
                        help="live part: driver_node's packet_time_us")
    parser.add_argument('--live-source', choices=('sim', 'bag'), default='sim',
                        help='live part: driver_node simulating the rig (sim), or replaying '
                             'a bag of the same scene recorded first (bag: no simulation '
                             'cost on the machine; its packets restamped as published)')
    parser.add_argument('--executor', choices=('single', 'events'), default='single',
                        help="live part: depth_node's executor (single = ros2 run's "
                             "SingleThreadedExecutor; events = rclpy's experimental "
                             'EventsExecutor)')
    parser.add_argument('--bag-frames', type=int, default=60,
                        help='live part with --live-source bag: scans recorded (looped)')
    parser.add_argument('--no-decode-while-arriving', action='store_true',
                        help='decode every row at the scan close, offline and in the live '
                             'node (the default decodes settled rows while a per-packet '
                             'scan arrives: the same depth, less work at the close)')
    parser.add_argument('--no-refine-while-arriving', action='store_true',
                        help="leave the envelope's first pass and the sub-line fit, "
                             'support filter and triangulation of the early rows to the '
                             'scan close (the default runs them as the rows are decoded '
                             'and goes on after them at the close)')
    parser.add_argument('--quick', action='store_true', help='5 scans, no live part')
    parser.add_argument('--default-malloc', action='store_true',
                        help="keep glibc's mmap / trim thresholds (freed megabyte buffers go "
                             'back to the kernel; every scan faults fresh pages in), here '
                             'and in the driver process')
    add_depth_options(parser)
    return parser


def simulate(calib, scene, distance_m, frames, seed):
    """Per rig frame: EVT 3.0 bytes, decoded events, trigger time, decoder state before it.

    A frame's bytes continue the stream (no TIME_HIGH until the next 4 096 µs step), so
    they decode completely only with the state the earlier frames left: the fourth item,
    a copy of the decoder before this frame, for the timed decode to start from.
    """
    from evspec_driver.core.evt3 import Evt3Decoder
    from evspec_driver.core.virtual_rig import VirtualRig
    rig = VirtualRig(scene, calib, seed=seed, encode=True,
                     scene_params={'distance_m': distance_m})
    out = []
    decoder = Evt3Decoder(rig.width, rig.height)
    for _ in range(frames):
        frame = rig.frame()
        before = copy.deepcopy(decoder)
        events, triggers = decoder.decode(frame.evt3)
        out.append((frame.evt3, events, int(triggers['t'][0]), before))
    return out


def bench_scans(estimator, scans, warmup, repeats):
    """Time depth alone and decode + depth + messages per scan; return the timing dict."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    from evspec_depth import conversions as conv
    from evspec_depth.core.scans import NODE_TAIL_US, ScanAssembler
    g = estimator.geometry
    close_after_us = ScanAssembler(g.frame_period_us, g.active_scan_us, g.scan_start_us,
                                   tail_us=NODE_TAIL_US).close_after_us
    header = Header(stamp=Time(sec=1, nanosec=0), frame_id='evspec_camera_optical_frame')
    depth_ms, full_ms, close_ms, packet_ms, stages = [], [], [], [], {}
    decode_ms, messages_ms = [], []
    for i, (payload, events, origin, primed) in enumerate(scans):
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = estimator.depth_from_events(events, origin)
            t1 = time.perf_counter()
            decoder = copy.deepcopy(primed)     # the stream's state before this scan
            t2 = time.perf_counter()
            ev, _ = decoder.decode(payload)
            if ev.size != events.size:
                raise ValueError(f'the timed decode gave {ev.size} events, the scan has '
                                 f'{events.size}')
            t_decoded = time.perf_counter()
            result = estimator.depth_from_events(ev, origin)
            t3 = time.perf_counter()
            conv.depth_image_msg(result.depth, header)
            conv.pointcloud_msg(result.depth, g.ray_x, g.ray_y, header)
            t_messages = time.perf_counter()
            # the node's way: time map + latency votes per 1 ms packet while the scan
            # arrives, the rest when it closes — where depth_node's stream closes it: the
            # events after origin + close_after_us belong to no scan (ScanAssembler)
            partial = estimator.open_time_map(origin)
            if partial is not None:
                arrived = events[:np.searchsorted(events['t'], origin + close_after_us)]
                t_rel = arrived['t'] - arrived['t'][0]
                cuts = np.searchsorted(t_rel, np.arange(1000, int(t_rel[-1]) + 1000, 1000))
                for chunk in np.split(arrived, cuts):
                    partial.add(chunk)
                t4 = time.perf_counter()
                estimator.depth_from_partial(partial)
                t5 = time.perf_counter()
            if i < warmup:
                continue
            if partial is not None:
                close_ms.append(1e3 * (t5 - t4))
                packet_ms.append(partial.ms)
            depth_ms.append(1e3 * (t1 - t0))
            full_ms.append(1e3 * (t3 - t2))
            decode_ms.append(1e3 * (t_decoded - t2))
            messages_ms.append(1e3 * (t_messages - t2))
            for k, v in result.ms.items():
                stages.setdefault(k, []).append(v)
    return {
        'median_ms': percentile(depth_ms, 50), 'p95_ms': percentile(depth_ms, 95),
        'with_decode_median_ms': percentile(full_ms, 50),
        'with_decode_p95_ms': percentile(full_ms, 95),
        'decode_median_ms': percentile(decode_ms, 50),
        'with_messages_median_ms': percentile(messages_ms, 50),
        'with_messages_p95_ms': percentile(messages_ms, 95),
        'at_close_median_ms': percentile(close_ms, 50) if close_ms else None,
        'at_close_p95_ms': percentile(close_ms, 95) if close_ms else None,
        'per_packet_ms_per_scan': percentile(packet_ms, 50) if packet_ms else None,
        'events_per_scan': int(np.median([s[1].size for s in scans])),
        'scans_timed': len(depth_ms),
        'stages_median_ms': {k: round(percentile(v, 50), 3) for k, v in stages.items()},
        'fill_rate': result.stats['valid'] / max(result.stats['pixels_with_events'], 1),
    }


def node_overrides(config):
    """depth_node parameters that give it the timed part's pipeline options (all of them)."""
    from rclpy.parameter import Parameter

    from evspec_depth.depth_node import LIVE_PARAMETERS
    if config is None:
        return []
    return [Parameter(name, value=getattr(config, name)) for name in LIVE_PARAMETERS]


def live_latency(scene, distance_m, seconds, rate=1.0, separate_driver=True,
                 packet_time_us=1000, config=None, source='sim', bag_frames=60, seed=0,
                 domain_id=None, executor='single', decode_while_arriving=True):
    """Receive − stamp of depth/image: driver_node in its own process (as a user runs it).

    depth_node and the measuring subscriber share this process; with ``separate_driver``
    false driver_node runs here too. ``config``: the DepthConfig whose options depth_node
    gets; ``source`` ``bag``: driver_node replays (looped) a bag of ``bag_frames`` scans of
    the scene recorded first, restamped as published (``restamp``), so receive − stamp is
    scan end → depth image as with the virtual rig, without its simulation competing for
    the CPU. ``domain_id``: the private ROS domain (default: from
    the process id); ``executor``: what depth_node spins on (``single``, as ``ros2 run``
    does; ``events``: rclpy's experimental EventsExecutor); ``decode_while_arriving``:
    depth_node's parameter of that name.
    """
    if source == 'bag':
        import tempfile
        with tempfile.TemporaryDirectory(prefix='depth_bench_') as tmp:
            bag = record_bag(scene, distance_m, bag_frames, seed, tmp)
            out = live_latency(scene, distance_m, seconds, rate, True, packet_time_us,
                               config, source=bag, domain_id=domain_id, executor=executor,
                               decode_while_arriving=decode_while_arriving)
        out.update(live_source='bag', bag_frames=int(bag_frames))
        return out
    bag_path = None if source == 'sim' else source
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from evspec_depth.depth_node import DepthNode
    from evspec_driver.driver_node import DriverNode
    from evspec_driver.ros_utils import SENSOR_QOS, make_executor
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is None:
        domain_id = 100 + os.getpid() % 100
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    # depth_node on its own executor thread, as `ros2 run` spins it (ros_utils.run_node: a
    # SingleThreadedExecutor; executor='events' measures rclpy's EventsExecutor instead);
    # the measuring client on another, so its image callbacks do not queue behind the
    # node's packets
    node_executor = make_executor(executor, context)
    client_executor = SingleThreadedExecutor(context=context)
    nodes = []
    process = driver = None
    spinning = threading.Event()
    spinner = None
    try:
        if separate_driver:
            process = _start_driver(domain_id, scene, distance_m, rate, packet_time_us,
                                    bag_path)
        else:
            driver = DriverNode(context=context, parameter_overrides=[
                Parameter('scene', value=scene),
                Parameter('scene_distance_m', value=distance_m),
                Parameter('rate', value=float(rate)),
                Parameter('packet_time_us', value=int(packet_time_us))])
        depth = DepthNode(context=context, parameter_overrides=node_overrides(config) + [
            Parameter('decode_while_arriving', value=bool(decode_while_arriving))])
        client = Node('depth_bench_client', context=context)
        memory.freeze_startup_objects()     # as run_node does once the node is built
        nodes = [n for n in (driver, depth) if n is not None]
        latencies = []

        def on_image(msg):
            now = client.get_clock().now().nanoseconds
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            latencies.append((now - stamp) / 1e6)

        client.create_subscription(Image, 'depth/image', on_image, SENSOR_QOS)
        for node in nodes:
            node_executor.add_node(node)
        client_executor.add_node(client)
        spinning.set()

        def spin_nodes():
            while spinning.is_set() and context.ok():
                node_executor.spin_once(timeout_sec=0.05)

        spinner = threading.Thread(target=spin_nodes, name='depth_bench_nodes', daemon=True)
        spinner.start()
        deadline = time.monotonic() + seconds + 20.0     # start-up: discovery, JIT caches
        started = None
        while time.monotonic() < deadline:
            client_executor.spin_once(timeout_sec=0.05)
            if latencies and started is None:
                started = time.monotonic()
                latencies.clear()           # drop the start-up scans (JIT, discovery)
                deadline = started + seconds
        node_ms = list(depth.latency_ms)[-len(latencies):] if latencies else []
        process_ms = list(depth.process_ms)[-len(latencies):] if latencies else []
        return {'latency_ms': percentile(latencies, 50), 'latency_p95_ms':
                percentile(latencies, 95), 'latency_samples': len(latencies),
                'live_rate': rate, 'scans_per_s': len(latencies) / seconds,
                'live_setup': 'driver process' if separate_driver else 'one process',
                'live_source': 'sim', 'live_executor': executor,
                'packet_time_us': int(packet_time_us),
                'node_latency_median_ms': percentile(node_ms, 50),
                'node_latency_p95_ms': percentile(node_ms, 95),
                'node_processing_median_ms': percentile(process_ms, 50),
                'node_dropped_scans': int(depth.counters['dropped_scans']),
                'node_lost_packets': int(depth.counters['lost_packets']),
                'driver_pacing_resets': (int(driver.counters['pacing_resets'])
                                         if driver is not None else None),
                'live_load_average': list(os.getloadavg())}
    finally:
        spinning.clear()
        if spinner is not None:
            spinner.join(timeout=5.0)
        if process is not None:
            process.terminate()
            try:
                process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                process.kill()
        for node in nodes:
            node_executor.remove_node(node)
            node.destroy_node()
        node_executor.shutdown(timeout_sec=1.0)
        client_executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=context)


def record_bag(scene, distance_m, frames, seed, folder):
    """Record ``frames`` scans of the virtual rig into a bag under ``folder``; its path."""
    import contextlib
    import io

    from evspec_driver.tools import rig_sim
    bag = os.path.join(folder, 'bag')
    with contextlib.redirect_stdout(io.StringIO()):
        code = rig_sim.main(['--scene', scene, '--distance-m', str(float(distance_m)),
                             '--frames', str(int(frames)), '--seed', str(int(seed)),
                             '--out', os.path.join(folder, 'sim'), '--bag', bag,
                             '--no-progress'])
    if code:
        raise ValueError(f'rig_sim could not record {scene} (exit {code})')
    return bag


def _start_driver(domain_id, scene, distance_m, rate, packet_time_us, bag_path=None):
    """Start driver_node as its own process on ``domain_id``, loopback only.

    The virtual rig, or with ``bag_path`` the bag's replay (looped, restamped, once
    depth_node's subscription is matched).
    """
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    command = [sys.executable, '-c', 'import sys; from evspec_driver.driver_node import main; '
               'sys.exit(main())', '--ros-args', '--log-level', 'warn',
               '-p', f'scene:={scene}', '-p', f'scene_distance_m:={float(distance_m)}',
               '-p', f'rate:={float(rate)}', '-p', f'packet_time_us:={int(packet_time_us)}']
    if bag_path is not None:
        command += ['-p', 'backend:=bag', '-p', f'input_path:={bag_path}', '-p', 'loop:=true',
                    '-p', 'restamp:=true', '-p', 'wait_for_subscribers:=1']
    return subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL)


def main(argv=None):
    """Entry point of ``ros2 run evspec_depth depth_bench``."""
    args = build_parser().parse_args(argv)
    if args.quick:
        args.frames, args.warmup, args.no_latency = 5, 1, True
    if args.default_malloc:
        os.environ[memory.DEFAULT_MALLOC_ENV] = '1'     # inherited by the driver process
    retained = memory.retain_freed_memory()
    try:
        from evspec_depth.core.pipeline import DepthEstimator
        estimator = DepthEstimator(args.calib, depth_config(args))
        estimator.decode_while_arriving = not args.no_decode_while_arriving
        if args.no_refine_while_arriving:
            # (the class attribute: the live part's depth_node runs in this process)
            DepthEstimator.refine_while_arriving = False
        estimator.warm_up()     # every kernel loaded, as depth_node does before its first scan
        scans = simulate(args.calib, args.scene, args.distance_m, args.frames + args.warmup,
                         args.seed)
        memory.freeze_startup_objects()     # as run_node does once the node is built
        payload = bench_scans(estimator, scans, args.warmup, args.repeats)
        payload.update(scene=args.scene, distance_m=args.distance_m,
                       backend=estimator.backend, retained_freed_memory=retained,
                       decode_while_arriving=estimator.decode_while_arriving,
                       refine_while_arriving=estimator.refine_while_arriving,
                       cpu_count=os.cpu_count(),
                       load_average=list(os.getloadavg()))
        if not args.no_latency:
            if args.live_source == 'bag' and args.one_process:
                raise ValueError('--live-source bag runs driver_node in its own process: '
                                 'drop --one-process')
            payload.update(live_latency(args.scene, args.distance_m, args.latency_s, args.rate,
                                        not args.one_process, args.packet_time_us,
                                        estimator.config, args.live_source,
                                        args.bag_frames, args.seed,
                                        executor=args.executor,
                                        decode_while_arriving=estimator.decode_while_arriving))
    except (ValueError, OSError) as error:
        return fail('depth_bench', str(error))
    close = payload['at_close_median_ms']
    at_close = '' if close is None else (
        f' (at scan close {close:.2f} ms after {payload["per_packet_ms_per_scan"]:.2f} ms '
        'per scan while it arrived)')
    print(f'depth_bench: depth {payload["median_ms"]:.2f} ms median{at_close}, decode+depth '
          f'{payload["with_decode_median_ms"]:.2f} ms (+ messages '
          f'{payload["with_messages_median_ms"]:.2f} ms), {payload["events_per_scan"]} '
          'events per scan')
    print_json(payload)
    return 0


if __name__ == '__main__':
    sys.exit(main())
