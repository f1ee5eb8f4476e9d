"""demo: the whole job — events → depth → colour → leaf / branch / background (``make demo``).

Real nodes as separate processes on real DDS (a private, loopback-only domain), watched by
an observer node in this process, in two phases:

1. **canopy** — the Masoala-style sample recording ``bags/masoala_canopy`` replayed by
   driver_node (``backend:=bag``): depth scans, then a recorded R, G, B threshold sweep.
   depth_node turns the scans into depth, spectral_node (``mode:=replay``) assembles the
   recorded sweep into a cube and ``spectral/rgb``, segmentation_node fuses the colour
   image with the depth image into labels. With ``--live`` (``make demo LIVE=1``) the
   same job runs on the live virtual rig instead (canopy scene): the demo sends the
   SpectralSweep goal to spectral_node after the first depth scans.
2. **chart** — the live virtual rig in front of the colour chart at 0.6 m: depth scans,
   then one RGB sweep through the ``sweep`` action (driver services), scored with the CIE
   1976 ΔE*ab of the 24 patches.

bag_record records every output topic into ``OUT/output_bag`` (rosbag2 MCAP; Foxglove opens
it). Written to ``OUT`` (default ``out/``): ``depth.png`` (TURBO, black = none),
``cloud.ply`` (points coloured by ``spectral/rgb``), ``rgb.png``, ``labels.png``,
``overlay.png``, ``montage.png`` (colour | depth | overlay), ``chart/{depth,rgb}.png``,
``chart/cloud.ply`` and ``summary.json``: scans/s, latencies (the nodes' own diagnostics
and receive − stamp here), depth error and fill against the ground truth (the
recording's ``ground_truth/*`` topics, or the rig's render when live), IoU per class,
chart ΔE. A progress bar runs on stderr. The last stdout
line is the summary JSON; exit 0 when every stage produced its output.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

NODE_NAMES = {'driver_node': 'evspec_driver', 'depth_node': 'evspec_depth',
              'spectral_node': 'evspec_spectral', 'segmentation_node': 'evspec_segmentation'}
OUTPUT_TOPICS = ('depth/image', 'depth/camera_info', 'spectral/cube', 'spectral/rgb',
                 'segmentation/labels', 'segmentation/overlay', 'rig_state', 'camera_info',
                 '/diagnostics')
SAMPLE_BAG = Path('bags') / 'masoala_canopy'
REPLAY_RATE = 0.5
"""Default driver time factor of the bag replay (``--rate``)."""
CANOPY_REFLECTANCE_MAX = 0.15
"""depth_node ``reflectance_max`` in the canopy phase: the brightest canopy surface at the
scan laser, x the 99 % panel (default 1.0 suits the chart's white patches)."""
LIVE_CANOPY = {'scene': 'canopy', 'seed': 21, 'distance_m': 0.9}
CHART = {'scene': 'color_chart', 'seed': 0, 'distance_m': 0.6}
RGB_GOAL = {'sweep_bias': 'bias_pr', 'start': 1800, 'stop': 975, 'steps': 30, 'flashes': 2}


class Progress:
    """A one-line progress bar on stderr (``[#####.....]  50 % text``)."""

    def __init__(self, stream=sys.stderr, width=30):
        self.stream, self.width = stream, width
        self.tty = stream.isatty()
        self._last = ''

    def show(self, fraction, text):
        fraction = min(max(float(fraction), 0.0), 1.0)
        filled = int(round(fraction * self.width))
        line = f'[{"#" * filled}{"." * (self.width - filled)}] {100 * fraction:3.0f} % {text}'
        if line == self._last:
            return
        self._last = line
        if self.tty:
            self.stream.write('\r' + line[:120].ljust(120))
        else:
            self.stream.write(line + '\n')
        self.stream.flush()

    def done(self, text):
        self.show(1.0, text)
        if self.tty:
            self.stream.write('\n')
            self.stream.flush()


class Observer:
    """In-process node that watches the outputs, keeps the latest of each, sends goals."""

    def __init__(self, domain_id):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.action import ActionClient
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import Image

        from evspec_driver.ros_utils import SENSOR_QOS, reliable_qos
        from evspec_msgs.action import SpectralSweep
        from evspec_msgs.msg import MultispectralCube
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node('evspec_demo_observer', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.latest, self.counts, self.diagnostics = {}, {}, {}
        self.depth_latency_ms, self.depth_times = [], []
        self.sweep_feedback = 0.0
        self.sweep_client = ActionClient(self.node, SpectralSweep, 'sweep')
        self._goal_type = SpectralSweep.Goal
        self.node.create_subscription(Image, 'depth/image', self._on('depth'), SENSOR_QOS)
        self.node.create_subscription(Image, 'spectral/rgb', self._on('rgb'), reliable_qos(2))
        self.node.create_subscription(MultispectralCube, 'spectral/cube', self._on('cube'),
                                      reliable_qos(2))
        for key, topic in (('labels', 'segmentation/labels'),
                           ('overlay', 'segmentation/overlay')):
            self.node.create_subscription(Image, topic, self._on(key), reliable_qos(2))
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      50)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='demo_observer', daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on(self, key):
        def callback(msg):
            now_ns = self.node.get_clock().now().nanoseconds
            with self.lock:
                self.latest[key] = msg
                self.counts[key] = self.counts.get(key, 0) + 1
                if key == 'depth':
                    stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                    self.depth_latency_ms.append((now_ns - stamp_ns) / 1e6)
                    self.depth_times.append(time.monotonic())
        return callback

    def _on_diagnostics(self, array):
        with self.lock:
            for status in array.status:
                node = status.name.split(':')[0]
                entry = self.diagnostics.setdefault(node, {})
                entry.update({v.key: v.value for v in status.values})
                entry['_message'] = status.message

    def count(self, key):
        with self.lock:
            return self.counts.get(key, 0)

    def get(self, key):
        with self.lock:
            return self.latest.get(key)

    def reporting(self):
        with self.lock:
            return set(self.diagnostics)

    def diag(self, node, key, default=None):
        with self.lock:
            return self.diagnostics.get(node, {}).get(key, default)

    def send_sweep(self, goal_fields, timeout_s=10.0):
        """Send a SpectralSweep goal; return a future of the result (or raise RuntimeError)."""
        if not self.sweep_client.wait_for_server(timeout_sec=timeout_s):
            raise RuntimeError('spectral_node sweep action server not available')
        goal = self._goal_type(bands=[], sweep_bias=goal_fields['sweep_bias'],
                               start=goal_fields['start'], stop=goal_fields['stop'],
                               steps=goal_fields['steps'],
                               flashes_per_step=goal_fields['flashes'], method=0)
        accepted = threading.Event()
        holder = {}

        def feedback(msg):
            self.sweep_feedback = float(msg.feedback.fraction_done)

        def on_goal(future):
            handle = future.result()
            holder['handle'] = handle
            if handle.accepted:
                holder['result'] = handle.get_result_async()
            accepted.set()

        self.sweep_client.send_goal_async(goal, feedback_callback=feedback).add_done_callback(
            on_goal)
        if not accepted.wait(timeout_s) or 'result' not in holder:
            raise RuntimeError('spectral_node did not accept the sweep goal')
        return holder['result']

    def close(self):
        import rclpy
        self._stop.set()
        self._thread.join(2.0)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _executable(package, name):
    from ament_index_python.packages import get_package_prefix
    return os.path.join(get_package_prefix(package), 'lib', package, name)


def _start(package, exe, params, env, log_path):
    command = [_executable(package, exe)]
    if params:
        command += ['--ros-args'] + [a for k, v in params.items() for a in ('-p', f'{k}:={v}')]
    log = open(log_path, 'wb')
    return subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)


def _stop_all(processes):
    from evspec_driver.tools.demo import _stop
    return _stop(processes)


def _wait(condition, timeout_s, progress=None, fraction=lambda: 0.0, text=lambda: ''):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        if progress is not None:
            progress.show(fraction(), text())
        time.sleep(0.1)
    return condition()


def depth_caught_up(observer):
    """Tell whether depth_node has taken in every event packet driver_node published.

    From their diagnostics: the depth node's received, lost and refused packets reach the
    driver's published count, and its intake holds none waiting (the scans still queued
    after that are the last few; the caller waits for the depth images to settle). Packets
    lost after the last one received are never counted: the caller's wait is bounded.
    """
    published, backlog, *taken = [
        _number(observer.diag(node, key)) for node, key in (
            ('evspec_driver', 'published_packets'), ('evspec_depth', 'intake_backlog_packets'),
            ('evspec_depth', 'packets'), ('evspec_depth', 'lost_packets'),
            ('evspec_depth', 'bad_packets'), ('evspec_depth', 'geometry_mismatch'))]
    if not all(isinstance(v, int) for v in [published, backlog] + taken):
        return False        # a count not reported (yet)
    return sum(taken) >= published and backlog == 0


def _image(msg):
    from evspec_depth import conversions as conv
    return np.array(conv.image_to_numpy(msg))


def _write_png(path, rgb):
    import cv2
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f'{path}: cannot write PNG')


def _write_outputs(observer, out, calibration, prefix=''):
    """Depth PNG, coloured PLY, RGB / labels / overlay PNGs of the latest outputs."""
    from evspec_depth.core import io
    from evspec_depth.core.geometry import build_geometry
    written = {}
    depth_msg, rgb_msg = observer.get('depth'), observer.get('rgb')
    depth = _image(depth_msg).astype(np.float32) if depth_msg is not None else None
    rgb = _image(rgb_msg).astype(np.uint8) if rgb_msg is not None else None
    if depth is not None:
        written['depth_png'] = str(io.write_depth_png(out / f'{prefix}depth.png', depth))
        g = build_geometry(calibration)
        valid = np.isfinite(depth)
        points = io.depth_points(depth, g.ray_x, g.ray_y)
        colours = rgb[valid] if rgb is not None and rgb.shape[:2] == depth.shape else None
        written['cloud_ply'] = str(io.write_ply(out / f'{prefix}cloud.ply', points, colours))
        written['cloud_points'] = int(points.shape[0])
        written['cloud_coloured'] = colours is not None
    if rgb is not None:
        _write_png(out / f'{prefix}rgb.png', rgb)
        written['rgb_png'] = str(out / f'{prefix}rgb.png')
    labels_msg, overlay_msg = observer.get('labels'), observer.get('overlay')
    if labels_msg is not None:
        from evspec_segmentation.core.classifier import OVERLAY_COLOURS
        labels = _image(labels_msg).astype(np.uint8)
        _write_png(out / f'{prefix}labels.png', OVERLAY_COLOURS[np.minimum(labels, 2)])
        written['labels_png'] = str(out / f'{prefix}labels.png')
    overlay = None
    if overlay_msg is not None:
        overlay = _image(overlay_msg).astype(np.uint8)
        _write_png(out / f'{prefix}overlay.png', overlay)
        written['overlay_png'] = str(out / f'{prefix}overlay.png')
    panels = [p for p in (rgb, io.depth_colormap(depth)[..., ::-1] if depth is not None
                          else None, overlay) if p is not None]
    if len({p.shape for p in panels}) == 1 and panels:
        _write_png(out / f'{prefix}montage.png', np.hstack(panels))
        written['montage_png'] = str(out / f'{prefix}montage.png')
    return depth, rgb, written


def _depth_scores(depth, truth_depth, mask):
    """Per-pixel depth error against the ground truth on ``mask`` (rounded for the summary)."""
    if depth is None or truth_depth is None:
        return None
    from evspec_depth.core.metrics import pixel_depth_errors
    scores = pixel_depth_errors(depth, truth_depth, mask)
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in scores.items()}


def _iou(observer, truth_labels):
    msg = observer.get('labels')
    if msg is None or truth_labels is None:
        return None
    from evspec_segmentation.core.metrics import iou_scores
    labels = _image(msg).astype(np.uint8)
    if labels.shape != truth_labels.shape:
        return {'error': f'labels {labels.shape} vs ground truth {truth_labels.shape}'}
    scores = iou_scores(labels, truth_labels)
    return {k: (round(float(v), 4) if isinstance(v, (float, np.floating)) else v)
            for k, v in scores.items()}


def _node_figures(observer):
    keys = {'evspec_depth': ('scans', 'scans_per_s', 'fill_rate', 'processing_ms_median',
                             'processing_ms_p95', 'latency_ms_median', 'latency_ms_p95',
                             'dropped_scans', 'incomplete_scans', 'lost_packets',
                             'bad_packets', 'empty_scans', 'early_deferred', 'resets'),
            'evspec_spectral': ('cubes', 'replay_sweeps', 'sweeps_ok', 'sweeps_failed',
                                'lost_packets', 'bad_packets', 'last_result'),
            'evspec_segmentation': ('paired', 'published', 'latency_ms', 'segments',
                                    'unpaired_colour', 'unpaired_depth', 'size_mismatch',
                                    'queue_dropped', 'fraction_background', 'fraction_leaf',
                                    'fraction_branch', 'modality'),
            'evspec_driver': ('event_rate_ev_s', 'published_packets', 'published_events',
                              'dropped_packets', 'delay_median_ms', 'delay_p95_ms')}
    out = {}
    for node, names in keys.items():
        with observer.lock:
            values = dict(observer.diagnostics.get(node, {}))
        out[node] = {k: _number(values[k]) for k in names if k in values}
        if node == 'evspec_depth':      # the scan assembler's counters (scans_not_scan, …)
            out[node].update({k: _number(v) for k, v in values.items()
                              if k.startswith('scans_')})
        if '_message' in values:
            out[node]['status'] = values['_message']
    return out


def _number(text):
    try:
        value = float(text)
        return int(value) if value.is_integer() and 'e' not in text.lower() else value
    except (TypeError, ValueError):
        return text


def _rates(observer, live):
    with observer.lock:
        times = list(observer.depth_times)
        latency = sorted(observer.depth_latency_ms)
    out = {'depth_images': len(times)}
    if len(times) > 1 and times[-1] > times[0]:
        out['depth_images_per_s'] = round((len(times) - 1) / (times[-1] - times[0]), 2)
    if latency and live:    # on replay the stamps are the recording's times
        out['depth_receive_minus_stamp_ms_median'] = round(latency[len(latency) // 2], 2)
        out['depth_receive_minus_stamp_ms_p95'] = round(latency[int(0.95 * (len(latency) - 1))],
                                                        2)
    return out


def _bag_truth(bag):
    """Ground truth carried by a sample bag: (depth, labels, lit, duration [s])."""
    from evspec_depth.tools.common import bag_ground_truth
    from evspec_driver.core.bags import BagReader
    with BagReader(bag) as reader:
        duration_s = (reader.end_time_ns - reader.start_time_ns) / 1e9
    truth = bag_ground_truth(bag)
    depth = truth.get('depth')
    lit = truth.get('lit', np.isfinite(depth) if depth is not None else None)
    return depth, truth.get('labels'), lit, duration_s


def _render_truth(calibration, scene, seed, distance_m):
    from evspec_driver.core.scenes import make_scene
    render = make_scene(scene, distance_m=distance_m, seed=seed).render(calibration)
    return (np.asarray(render.depth, np.float32), getattr(render, 'label', None),
            np.asarray(render.lit, bool))


def run_phase(name, args, env, out, progress, calibration, live, scene=None):
    """Run one phase (``canopy`` or ``chart``); return its summary dict."""
    log_dir = out / 'logs'
    log_dir.mkdir(parents=True, exist_ok=True)
    chart = name == 'chart'
    prefix = 'chart/' if chart else ''
    (out / 'chart').mkdir(exist_ok=True)
    bag_out = out / ('chart_output_bag' if chart else 'output_bag')
    shutil.rmtree(bag_out, ignore_errors=True)
    summary = {'phase': name, 'source': 'live virtual rig' if live else str(args.bag)}
    if live:
        driver = {'backend': 'sim', 'scene': scene['scene'], 'seed': scene['seed'],
                  'scene_distance_m': scene['distance_m'],
                  'rate': 1.0 if args.rate is None else args.rate}
        if not chart:
            # a canopy's OFF events saturate the readout at Gen3.1's default (evspec_depth/
            # doc/measurements.md, "Readout saturation"); the sample bag is recorded with the same
            from evspec_driver.core.biases import DENSE_SCENE_BIAS_DIFF_OFF
            driver['bias_diff_off'] = DENSE_SCENE_BIAS_DIFF_OFF
        truth_depth, truth_labels, lit = _render_truth(calibration, scene['scene'],
                                                       scene['seed'], scene['distance_m'])
        summary['scene'] = scene
        expected_s = args.scan_seconds + 12.0
    else:
        truth_depth, truth_labels, lit, expected_s = _bag_truth(args.bag)
        # started last, after the other nodes report; the delay lets DDS match them first
        rate = REPLAY_RATE if args.rate is None else args.rate
        driver = {'backend': 'bag', 'input_path': str(Path(args.bag).resolve()),
                  'rate': rate, 'loop': False, 'wait_for_subscribers': 2,
                  'start_delay_s': 1.0}
        expected_s = expected_s / rate
    # generous timeouts: on a loaded 2-core machine the rig simulation runs slower than real time
    spectral = {'mode': 'live' if live else 'replay', 'step_timeout_s': 30.0,
                'driver_timeout_s': 10.0}
    if not live:
        # replay loses nothing it can keep: on one loaded core the sweep's flood flashes
        # (18 Mev/s) left the spectral node > 500 packets behind (669 lost, IoU leaf 0)
        spectral['events_history'] = 2000
    # live, best-effort DDS on a loaded machine loses packets now and then (a CI run: 160
    # of ~15 000, one scan half empty, and it was the last one written out): publish only
    # whole scans there (the node counts the rest in incomplete_scans / dropped_scans)
    if live:
        depth = {'drop_incomplete_scans': True}
    else:
        depth = {'skip_when_behind': False, 'events_history': 1000}
    nodes = {'depth_node': depth, 'spectral_node': spectral}
    if not chart:
        # the canopy's brightest surfaces at the 638 nm scan laser: bark 12.5 %, the far
        # wall 15.6 % (leaves 5-7 %): the latency floor's prior (evspec_depth/doc/measurements.md)
        depth['reflectance_max'] = CANOPY_REFLECTANCE_MAX
        nodes['segmentation_node'] = {'sync_tolerance_s': 2.0 if live else 60.0,
                                      'stream_timeout_s': 600.0}
    nodes['driver_node'] = driver
    topics = list(OUTPUT_TOPICS) + ([] if live else ['depth/points'])
    processes = {'bag_record': subprocess.Popen(
        [_executable('evspec_driver', 'bag_record'), '--out', str(bag_out), '--topics', *topics],
        env=env, stdout=open(log_dir / f'{name}_bag_record.log', 'wb'),
        stderr=subprocess.STDOUT)}
    observer = Observer(args.domain_id)
    t_start = time.monotonic()
    ok = True
    try:
        expected = {NODE_NAMES[e] for e in nodes}
        consumers = expected - {'evspec_driver'}
        for exe, params in nodes.items():
            if exe == 'driver_node':   # the source last: nothing it sends is missed
                _wait(lambda: consumers <= observer.reporting(), args.startup_timeout_s,
                      progress, lambda: 0.01, lambda: f'{name}: starting nodes')
            processes[exe] = _start(NODE_NAMES[exe], exe, params, env,
                                    log_dir / f'{name}_{exe}.log')
        up = _wait(lambda: expected <= observer.reporting(), args.startup_timeout_s, progress,
                   lambda: 0.02, lambda: f'{name}: starting nodes '
                   f'({len(observer.reporting() & expected)}/{len(expected)} reporting)')
        summary['nodes_reporting'] = sorted(observer.reporting() & expected)
        if not up:
            raise RuntimeError(f'nodes not reporting after {args.startup_timeout_s:g} s: '
                               f'{sorted(expected - observer.reporting())}')
        t_up = time.monotonic()

        def stage():
            return (f'{name}: depth {observer.count("depth")}, sweep '
                    f'{100 * observer.sweep_feedback:.0f} %, rgb {observer.count("rgb")}, '
                    f'labels {observer.count("labels")}')

        def elapsed_fraction(span):
            return lambda: 0.05 + 0.9 * min((time.monotonic() - t_up) / span, 1.0)

        if live:
            _wait(lambda: observer.count('depth') >= args.scans, args.scan_seconds + 60,
                  progress, elapsed_fraction(expected_s), stage)
            result_future = observer.send_sweep(dict(RGB_GOAL, steps=args.steps,
                                                     flashes=args.flashes))
            _wait(result_future.done, args.sweep_timeout_s, progress,
                  elapsed_fraction(expected_s), stage)
            if not result_future.done():
                raise RuntimeError(f'sweep not finished in {args.sweep_timeout_s:g} s')
            result = result_future.result().result
            summary['sweep_result'] = {'error_code': int(result.error_code),
                                       'message': result.message}
            if result.error_code != 0:
                raise RuntimeError(f'sweep failed: {result.message}')
        else:
            _wait(lambda: observer.diag('evspec_driver', '_message') == 'source finished',
                  expected_s + 60, progress, elapsed_fraction(expected_s), stage)
            # the depth node may still work through the sweep's flood of flash packets
            # (a loaded machine: seconds): wait until it has taken in every packet the
            # driver published, then until no new depth image came for 3 s (so the scan
            # after the sweep is counted)
            _wait(lambda: depth_caught_up(observer), 60, progress, lambda: 0.92, stage)
            last = {'count': -1, 'since': time.monotonic()}

            def depth_settled():
                count = observer.count('depth')
                if count != last['count']:
                    last.update(count=count, since=time.monotonic())
                return time.monotonic() - last['since'] > 3.0

            _wait(depth_settled, 60, progress, lambda: 0.93, stage)
        _wait(lambda: observer.count('rgb') > 0, 60, progress, lambda: 0.95, stage)
        if not chart:   # labels exist only once a colour image came (after the sweep)
            _wait(lambda: observer.count('labels') > 0, 60, progress, lambda: 0.97, stage)
        time.sleep(1.2)  # one more diagnostics period of every node
        summary['seconds'] = round(time.monotonic() - t_start, 1)
        depth, rgb, written = _write_outputs(observer, out, calibration, prefix)
        summary['outputs'] = written
        summary['rates'] = _rates(observer, live)
        summary['nodes'] = _node_figures(observer)
        summary['depth_vs_ground_truth'] = _depth_scores(depth, truth_depth, lit)
        if truth_labels is not None and not chart:   # the canopy itself (leaves, branches)
            summary['depth_vs_ground_truth_foreground'] = _depth_scores(
                depth, truth_depth, lit & (truth_labels > 0))
        if chart:
            summary['chart_delta_e'] = _chart_scores(observer, scene)
        else:
            summary['segmentation_iou'] = _iou(observer, truth_labels)
        missing = [k for k in ('depth_png', 'rgb_png') + (() if chart else ('overlay_png',))
                   if k not in written]
        if missing:
            raise RuntimeError(f'{name}: no output for {missing}')
    except RuntimeError as error:
        ok = False
        summary['error'] = str(error)
    finally:
        observer.close()
        codes, summary['exit_s'] = _stop_all(processes)
        summary['exit_codes'] = codes
    summary['output_bag'] = str(bag_out)
    try:
        from evspec_driver.core.bags import BagReader
        with BagReader(bag_out) as reader:
            summary['output_bag_topics'] = {t.name: t.count for t in reader.topics()}
    except Exception as error:  # the summary says why the bag is unreadable
        summary['output_bag_topics'] = {'error': str(error)}
        ok = False
    bad_exit = {k: v for k, v in codes.items() if v != 0}
    if bad_exit:
        ok = False
        summary.setdefault('error', f'processes exited with {bad_exit} (logs in {log_dir})')
        # the logs' ends (a native crash's stacks from faulthandler) travel with the summary:
        # a CI machine's temporary folder is gone by the time anyone reads them
        from evspec_driver.tools.demo import _log_tail
        summary['failure_logs'] = {k: _log_tail(log_dir / f'{name}_{k}.log', chars=3000)
                                   for k in bad_exit}
    summary['ok'] = ok
    return summary


def _chart_scores(observer, scene):
    msg = observer.get('cube')
    if msg is None:
        return None
    from evspec_spectral.conversions import cube_from_msg
    from evspec_spectral.core.chart import chart_delta_e_from_cube
    cube = cube_from_msg(msg)
    scores = chart_delta_e_from_cube(cube.reflectance, cube.wavelengths_nm,
                                     distance_m=scene['distance_m'],
                                     bandwidths_nm=cube.bandwidths_nm)
    return {'raw': round(scores['raw'], 2), 'wb': round(scores['wb'], 2),
            'curve': round(scores['curve'], 2),
            'patches': 'ColorChecker 24 (BabelColor averages), D65, CIE 1931 2°'}


def build_parser():
    parser = argparse.ArgumentParser(prog='demo', description=__doc__.split('\n')[0])
    parser.add_argument('--out', default='out', help='output folder')
    parser.add_argument('--bag', default=None,
                        help=f'sample recording to replay (default <repo>/{SAMPLE_BAG})')
    parser.add_argument('--live', action='store_true',
                        help='canopy phase on the live virtual rig instead of the bag')
    parser.add_argument('--phases', default='canopy,chart', help='comma-separated subset')
    parser.add_argument('--rate', type=float, default=None,
                        help='driver time factor; default 1 on the live rig, '
                             f'{REPLAY_RATE:g} on bag replay (the flood flashes of the '
                             'recorded sweep, 18 Mev/s, overrun 2 cores at 1: lost '
                             'packets)')
    parser.add_argument('--scans', type=int, default=8,
                        help='live: depth images before the sweep starts')
    parser.add_argument('--scan-seconds', type=float, default=4.0)
    parser.add_argument('--steps', type=int, default=RGB_GOAL['steps'],
                        help='live sweeps: bias steps per band')
    parser.add_argument('--flashes', type=int, default=RGB_GOAL['flashes'],
                        help='live sweeps: flashes per step')
    parser.add_argument('--sweep-timeout-s', type=float, default=180.0)
    parser.add_argument('--startup-timeout-s', type=float, default=120.0)
    parser.add_argument('--domain-id', type=int,
                        default=int(os.environ.get('ROS_DOMAIN_ID', 42)))
    return parser


def main(argv=None):
    """Entry point of ``make demo`` / ``ros2 run evspec_segmentation demo``."""
    args = build_parser().parse_args(argv)
    root = Path(os.environ.get('EVSPEC_ROOT', '.'))
    args.bag = Path(args.bag) if args.bag else root / SAMPLE_BAG
    phases = [p.strip() for p in args.phases.split(',') if p.strip()]
    unknown = set(phases) - {'canopy', 'chart'}
    if unknown:
        print(f'demo: unknown phase(s) {sorted(unknown)}; choose canopy, chart', file=sys.stderr)
        return 2
    if 'canopy' in phases and not args.live and not (args.bag / 'metadata.yaml').is_file():
        print(f'demo: {args.bag} is not a rosbag2 folder (run `python bags/generate_bags.py`'
              ' or pass --live)', file=sys.stderr)
        return 2
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain_id), PYTHONUNBUFFERED='1')
    from evspec_driver.core.calibration import load_calibration
    calibration = load_calibration('portable')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = Progress()
    summary = {'phases': {}, 'live': bool(args.live), 'domain_id': args.domain_id,
               'cpu_count': os.cpu_count(), 'load_average_start': list(os.getloadavg())}
    for phase in phases:
        scene = CHART if phase == 'chart' else LIVE_CANOPY
        result = run_phase(phase, args, env, out, progress, calibration,
                           live=args.live or phase == 'chart', scene=scene)
        summary['phases'][phase] = result
        progress.done(f'{phase}: {"ok" if result["ok"] else "FAILED: " + result["error"]}')
    summary['load_average_end'] = list(os.getloadavg())
    summary['ok'] = all(p['ok'] for p in summary['phases'].values())
    (out / 'summary.json').write_text(json.dumps(summary, indent=1))
    for phase, result in summary['phases'].items():
        for process, tail in result.get('failure_logs', {}).items():
            print(f'--- {phase}: end of {process} log ---\n{tail}', file=sys.stderr)
    for phase, result in summary['phases'].items():
        depth = result.get('depth_vs_ground_truth') or {}
        line = (f'{phase}: {result.get("rates", {}).get("depth_images", 0)} depth images, '
                f'depth rmse {depth.get("rmse_cm")} cm fill {depth.get("fill_rate")}')
        if result.get('segmentation_iou'):
            iou = result['segmentation_iou']
            line += f', IoU leaf {iou.get("leaf")} branch {iou.get("branch")}'
        if result.get('chart_delta_e'):
            line += f', chart ΔE {result["chart_delta_e"]}'
        print(line + ('' if result['ok'] else f' — FAILED: {result.get("error")}'))
    print(f'demo: {"OK" if summary["ok"] else "FAILED"}; outputs in {out}/ '
          f'(summary.json, depth.png, cloud.ply, rgb.png, overlay.png, output_bag/)')
    print(json.dumps(summary))
    return 0 if summary['ok'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
