"""depth_node: event-based structured light → REP 118 depth images and point clouds.

Subscribes ``events`` (evspec_msgs/EventPacket, best effort), ``event_camera/events``
(event_camera_msgs/EventPacket, only when that package is importable), ``rig_state``
(latched), ``camera_info`` (latched) and, optionally, ``spectral/rgb`` (rgb8, colours the
cloud). Publishes ``depth/image`` (32FC1 [m], NaN = none), ``depth/points`` (PointCloud2
x y z [+ rgb]) and ``depth/camera_info``, all sensor-data QoS, with the header of the
scan's last packet, plus 1 Hz ``/diagnostics``.

Threads: the events callback only validates a packet and queues it (bounded: beyond
``intake_packets`` the oldest is dropped and counted). A worker thread decodes the queued
packets, cuts scans (:class:`~.core.stream.DepthStream`) and turns every completed scan
into depth (numba kernels release the GIL) and messages right away; completed scans it
cannot reach wait in a bounded queue (``queue_size``; when full the oldest is dropped and
counted); a completed scan is also dropped (counted) while more than
``SKIP_BACKLOG_PACKETS`` newer packets wait, so that under overload the latency stays
bounded and the newest scan is the one processed. The time map of the open scan is built
per packet (``DepthStream``); while the worker is behind in that way, the open scan's
per-packet map is dropped (``incremental_dropped``) and a scan processed after all takes
the whole-scan path. Bad input is counted, logged (throttled)
and dropped. A jump back in sensor time or node time (bag loop) resets the scan state with
one warning.
"""

import collections
import threading
import time
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Header

from evspec_depth import conversions as conv
from evspec_depth.core.pipeline import DepthConfig, DepthConfigError
from evspec_depth.core.readout import READOUT_LIMIT_MEV_S, ReadoutMonitor
from evspec_depth.core.scans import NODE_TAIL_US
from evspec_depth.core.stream import DepthStream, PacketDecoder, PacketError
from evspec_depth.core.time_map import TIME_STATISTICS
from evspec_driver.conversions import PacketFormatError, packet_words
from evspec_driver.core.calibration import load_calibration
from evspec_driver.core.packets import packets_lost
from evspec_driver.ros_utils import (SENSOR_QOS, declare_bool, declare_float, declare_int,
                                     declare_str, diagnostic_array, events_qos, latched_qos,
                                     reliable_qos, rig_state_qos, run_node)
from evspec_msgs.msg import EventPacket, RigState

try:  # the ROS event-camera ecosystem's packet (metavision_driver); optional
    from event_camera_msgs.msg import EventPacket as EcosystemEventPacket
except ImportError:  # pragma: no cover - depends on the installation
    EcosystemEventPacket = None

LIVE_PARAMETERS = ('time_statistic', 'min_depth_m', 'max_depth_m', 'refine',
                   'refine_half_window', 'refine_lateral_px', 'refine_lateral_lines',
                   'outlier_filter', 'min_support', 'per_pixel_latency',
                   'layer_split', 'layer_surfaces', 'layer_extend', 'envelope',
                   'envelope_radius_px', 'envelope_near', 'envelope_surface_gate',
                   'envelope_edge_screen', 'envelope_passes', 'latency_block_px',
                   'reflectance_max', 'latency_tolerance_us', 'pixel_floor',
                   'pixel_floor_tolerance_us', 'surface_support_lines')
"""The DepthConfig fields that are depth_node parameters settable while it runs."""
CLOCK_JUMP_NS = 1_000_000_000     # node clock going back this much = bag loop
THROTTLE_S = 5.0
INTAKE_PACKETS = 4000             # 4 s of 1 ms packets
INTAKE_EVENTS = 16_000_000        # decoded events waiting (≈ 0.8 s at 20 Mev/s, 208 MB)
SKIP_BACKLOG_PACKETS = 12         # a scan with this much newer data waiting is skipped
EARLY_BACKLOG_PACKETS = 2         # more waiting: the open scan's early rows wait too


@dataclass(frozen=True)
class NodeConfig:
    """Read-only parameters of the node (units in the names)."""

    calibration: str
    frame_id: str
    use_triggers: bool
    scan_tail_us: float
    gap_us: float
    nominal_depth_m: float
    queue_size: int
    organized_cloud: bool
    publish_points: bool
    skip_when_behind: bool
    drop_incomplete_scans: bool
    events_history: int
    event_camera_topic: str
    readout_limit_mev_s: float
    backend: str
    decode_while_arriving: bool


@dataclass
class _Token:
    """What the events callback remembers of a packet: header, receive time, losses.

    ``after_loss``: packets before this one were lost (a sequence gap, or one dropped here).
    """

    header: object
    received: float
    after_loss: bool = False


def load_kernels(estimator, readout):
    """Load every numba kernel the node runs, now rather than on the first scan.

    With a cold numba cache (the first start after an install) compiling one holds the GIL
    for seconds while packets arrive; ``make setup`` runs this for the installed package
    (``scripts/warm_kernels.py``). ``estimator``: the stream's
    :class:`~evspec_depth.core.pipeline.DepthEstimator`; ``readout``: the node's
    :class:`~evspec_depth.core.readout.ReadoutMonitor`. The packet decoders' kernels load
    when :class:`~evspec_depth.core.stream.PacketDecoder` is made.
    """
    readout.warm_up()
    warm = estimator.warm_up()
    g = estimator.geometry
    conv.depth_image_msg(warm.depth, Header())
    conv.pointcloud_msg(warm.depth, g.ray_x, g.ray_y, Header())


class DepthNode(Node):
    """Turns projector scans seen as events into depth images and point clouds."""

    def __init__(self, **kwargs):
        super().__init__('evspec_depth', **kwargs)
        self.node_config, depth_config = self._declare_parameters()
        self.calibration = load_calibration(self.node_config.calibration)
        cam = self.calibration.camera
        self.width, self.height = int(cam.width), int(cam.height)
        self.stream = DepthStream(self.calibration, depth_config,
                                  use_triggers=self.node_config.use_triggers,
                                  tail_us=self.node_config.scan_tail_us,
                                  gap_us=self.node_config.gap_us,
                                  nominal_depth_m=self.node_config.nominal_depth_m)
        self.decoder = PacketDecoder(self.width, self.height)
        self.readout = ReadoutMonitor(self.node_config.readout_limit_mev_s)
        self.geometry = self.stream.estimator.geometry
        # the rows decoded while a scan arrives (DepthEstimator.decode_while_arriving):
        # _ingest defers them while packets wait, so a busy worker adds no work per packet
        self.stream.estimator.decode_while_arriving = self.node_config.decode_while_arriving
        load_kernels(self.stream.estimator, self.readout)
        self.frame_id = self.node_config.frame_id or cam.frame_id or \
            'evspec_camera_optical_frame'
        self.counters = collections.Counter()
        self._stream_lock = threading.Lock()
        self._queue = collections.deque()     # completed scans (worker thread only)
        self._intake = collections.deque()    # decoded packets from the callback
        self._intake_events = 0
        self._queue_ready = threading.Condition()
        self._stop = threading.Event()
        self._pending_config = None
        self._throttle = {}
        self._last_clock_ns = None
        self._rgb = None
        self._camera_info = None
        self.process_ms = collections.deque(maxlen=300)
        self.latency_ms = collections.deque(maxlen=300)
        self.fill_rates = collections.deque(maxlen=300)
        self._rate_window = (time.monotonic(), 0)

        self._image_pub = self.create_publisher(Image, 'depth/image', SENSOR_QOS)
        self._points_pub = self.create_publisher(PointCloud2, 'depth/points', SENSOR_QOS)
        self._info_pub = self.create_publisher(CameraInfo, 'depth/camera_info', SENSOR_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # reader history: 100 packets live (a deeper one measured 2.1 s of latency at
        # 15 scans/s — a busy node then works through stale packets), 500+ on replay
        history = self.node_config.events_history
        self.create_subscription(EventPacket, 'events', self._on_events, events_qos(history))
        if EcosystemEventPacket is not None and self.node_config.event_camera_topic:
            self.create_subscription(EcosystemEventPacket, self.node_config.event_camera_topic,
                                     self._on_events, events_qos(history))
        self.create_subscription(RigState, 'rig_state', self._on_rig_state,
                                 rig_state_qos())
        self.create_subscription(CameraInfo, 'camera_info', self._on_camera_info,
                                 latched_qos(1))
        self.create_subscription(Image, 'spectral/rgb', self._on_rgb, reliable_qos(1))
        self.add_on_set_parameters_callback(self._validate_parameters)
        # a context shut down before destroy_node (an rclpy.shutdown elsewhere in the
        # process; run_node destroys the node first): stop the worker then, so it does not
        # go on publishing into an invalid context
        self.context.on_shutdown(self._stop_worker)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(1.0, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name='depth_worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'ready: calibration={self.calibration.name} {self.width}x{self.height}, '
            f'time_statistic={depth_config.time_statistic}, '
            f'backend={self.stream.estimator.backend}, '
            f'event_camera_msgs={"yes" if EcosystemEventPacket is not None else "no"}')

    # --- parameters --------------------------------------------------------------------

    def _declare_parameters(self):
        d = DepthConfig()
        statistic = declare_str(self, 'time_statistic', d.time_statistic,
                                'per-pixel scan time from its ON events: '
                                f'{"/".join(TIME_STATISTICS)}')
        values = {
            'time_statistic': statistic,
            'min_depth_m': declare_float(self, 'min_depth_m', d.min_depth_m, 0.05, 10.0,
                                         'nearer points are invalid (NaN) [m]'),
            'max_depth_m': declare_float(self, 'max_depth_m', d.max_depth_m, 0.1, 50.0,
                                         'farther points are invalid (NaN) [m]'),
            'refine': declare_bool(self, 'refine', d.refine,
                                   'sub-line fit along columns (robust local line fit)'),
            'refine_half_window': declare_int(self, 'refine_half_window',
                                              d.refine_half_window, 1, 50,
                                              'rows each side in the sub-line fit [px]'),
            'refine_lateral_px': declare_int(self, 'refine_lateral_px', d.refine_lateral_px,
                                             0, 10, 'columns each side whose sub-line fits '
                                             'on the same surface are averaged (0 = off) '
                                             '[px]'),
            'refine_lateral_lines': declare_float(self, 'refine_lateral_lines',
                                                  d.refine_lateral_lines, 0.1, 10.0,
                                                  'row neighbours within this many lines '
                                                  'are averaged [lines]'),
            'outlier_filter': declare_bool(self, 'outlier_filter', d.outlier_filter,
                                           'drop pixels with too few agreeing neighbours'),
            'min_support': declare_int(self, 'min_support', d.min_support, 0, 8,
                                       '8-neighbours within refine_jump_lines a pixel needs'),
            'per_pixel_latency': declare_bool(self, 'per_pixel_latency',
                                              d.per_pixel_latency,
                                              'correct each pixel latency for its distance'),
            'layer_split': declare_bool(self, 'layer_split', d.layer_split,
                                        'second latency per block for a second depth layer'),
            'layer_surfaces': declare_bool(self, 'layer_surfaces', d.layer_surfaces,
                                           'decide the second layer\'s latency per connected '
                                           'surface (row-parity roughness)'),
            'layer_extend': declare_bool(self, 'layer_extend', d.layer_extend,
                                         'blocks next to a layer block take its latency for '
                                         'their few nearer pixels (thin twigs)'),
            'envelope': declare_bool(self, 'envelope', d.envelope,
                                     'pull pixels decoded lines too late (grazing flanks of '
                                     'dark surfaces) onto their surface\'s lower envelope'),
            'envelope_radius_px': declare_int(self, 'envelope_radius_px',
                                              d.envelope_radius_px, 1, 10,
                                              'neighbours within this many pixels set the '
                                              'lower envelope [px]'),
            'envelope_passes': declare_int(self, 'envelope_passes', d.envelope_passes, 1, 6,
                                           'Jacobi passes of the lower envelope (each after '
                                           'the first visits only what a move can change)'),
            'envelope_near': declare_bool(self, 'envelope_near', d.envelope_near,
                                          'the envelope also moves thin objects\' dark '
                                          'pixels only 1.0-1.2 lines too late'),
            'envelope_surface_gate': declare_bool(
                self, 'envelope_surface_gate', d.envelope_surface_gate,
                'the envelope\'s latency-law gate also takes the facing latency the '
                'pixel\'s same-surface neighbours show (dark edge pixels move back)'),
            'envelope_edge_screen': declare_bool(
                self, 'envelope_edge_screen', d.envelope_edge_screen,
                'the envelope visits every edge pixel a neighbour shows half a line above '
                'its surface (flank staircases one line per pixel)'),
            'latency_block_px': declare_int(self, 'latency_block_px', d.latency_block_px, 4,
                                            128, 'block size of the latency field [px]'),
            'reflectance_max': declare_float(self, 'reflectance_max', d.reflectance_max,
                                             0.001, 10.0, 'brightest surface expected, '
                                             'relative to a 99 % panel (latency floor) [1]'),
            'latency_tolerance_us': declare_float(self, 'latency_tolerance_us',
                                                  d.latency_tolerance_us, 0.0, 100.0,
                                                  'latency allowed below the floor [us]'),
            'pixel_floor': declare_bool(self, 'pixel_floor', d.pixel_floor,
                                        'a pixel whose time is a pass too late for the '
                                        'latency floor takes the line before'),
            'pixel_floor_tolerance_us': declare_float(self, 'pixel_floor_tolerance_us',
                                                      d.pixel_floor_tolerance_us, 0.0, 100.0,
                                                      'per-pixel latency allowed below the '
                                                      'floor (timing jitter) [us]'),
            'surface_support_lines': declare_float(self, 'surface_support_lines',
                                                   d.surface_support_lines, 0.0, 10.0,
                                                   'outlier filter: min_support neighbours '
                                                   "within this many lines of the pixel's "
                                                   'surface; 0 = off [lines]'),
        }
        backend = declare_str(self, 'backend', '', 'depth kernels: numba, numpy or empty '
                              '(auto)', read_only=True)
        node = NodeConfig(
            calibration=declare_str(self, 'calibration', 'portable',
                                    'rig calibration: shipped name or YAML path',
                                    read_only=True),
            frame_id=declare_str(self, 'frame_id', '', 'frame of the outputs; empty = the '
                                 "packets' frame (else the calibration's)", read_only=True),
            use_triggers=declare_bool(self, 'use_triggers', True, 'cut scans at EXT_TRIGGER '
                                      'edges (false: blanking gaps)', read_only=True),
            scan_tail_us=declare_float(self, 'scan_tail_us', NODE_TAIL_US, 50.0, 3600.0,
                                       'a scan closes this long after its active part '
                                       '(latency tail) [us]', read_only=True),
            gap_us=declare_float(self, 'gap_us', 1500.0, 200.0, 3600.0,
                                 'blanking gap that separates trigger-less scans [us]',
                                 read_only=True),
            nominal_depth_m=declare_float(self, 'nominal_depth_m', 1.0, 0.2, 10.0,
                                          'trigger-less start-up: depth assumed for the '
                                          'first lit row [m]', read_only=True),
            queue_size=declare_int(self, 'queue_size', 2, 1, 64, 'scans waiting for the '
                                   'worker; beyond, the oldest is dropped and counted',
                                   read_only=True),
            organized_cloud=declare_bool(self, 'organized_cloud', True,
                                         'depth/points as H x W (true) or dense (false)',
                                         read_only=True),
            publish_points=declare_bool(self, 'publish_points', True,
                                        'publish depth/points', read_only=True),
            decode_while_arriving=declare_bool(
                self, 'decode_while_arriving', True, 'decode the rows whose latency field '
                'is settled while the scan still arrives (less work left at its close: '
                'lower latency, more CPU per scan; false: all at the close; the same '
                'depth)', read_only=True),
            skip_when_behind=declare_bool(self, 'skip_when_behind', True,
                                          'skip a completed scan when newer data waits '
                                          '(bounded latency live); false: every scan (bag '
                                          'replay)', read_only=True),
            drop_incomplete_scans=declare_bool(self, 'drop_incomplete_scans', False,
                                               'do not publish a scan that lost packets '
                                               '(false: publish it, NaN where its events '
                                               'were; counted either way)', read_only=True),
            events_history=declare_int(self, 'events_history', 100, 1, 10000,
                                       'packets the events reader keeps while the node is '
                                       'busy [packets]: small bounds the latency live '
                                       '(older packets are lost, counted), large loses '
                                       'none on bag replay', read_only=True),
            event_camera_topic=declare_str(self, 'event_camera_topic', 'event_camera/events',
                                           'event_camera_msgs/EventPacket topic (used when '
                                           'that package is importable; empty = off)',
                                           read_only=True),
            readout_limit_mev_s=declare_float(
                self, 'readout_limit_mev_s', READOUT_LIMIT_MEV_S, 1.0, 10000.0,
                "the sensor's readout limit [Mev/s]: a 1 ms run of the stream at it means "
                "events wait in the sensor's FIFO (diagnostics readout_*, a warning)",
                read_only=True),
            backend=backend)
        try:
            config = DepthConfig(backend=backend or None, **values).validated()
        except (DepthConfigError, ValueError) as error:
            raise ValueError(f'parameter {error}') from None
        return node, config

    def _candidate_config(self, parameters):
        # on top of a change still waiting for the next scan: rclpy sets a list of
        # parameters one by one, and each change must keep the ones before it
        pending = self._pending_config
        current = pending if pending is not None else self.stream.estimator.config
        changes = {p.name: p.value for p in parameters if p.name in LIVE_PARAMETERS}
        return current.with_changes(**changes) if changes else current

    def _validate_parameters(self, parameters):
        try:
            self._candidate_config(parameters)
        except (DepthConfigError, ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters):
        if any(p.name in LIVE_PARAMETERS for p in parameters):
            self._pending_config = self._candidate_config(parameters)

    # --- input callbacks ---------------------------------------------------------------

    def _warn(self, key, text, error=False):
        """Log ``text`` at most once per THROTTLE_S for ``key``."""
        now = time.monotonic()
        if now - self._throttle.get(key, -1e9) < THROTTLE_S:
            return
        self._throttle[key] = now
        if error:
            self.get_logger().error(text)
        else:
            self.get_logger().warning(text)

    def _on_events(self, msg):
        received = time.monotonic()
        try:
            words = packet_words(msg)
        except PacketFormatError as error:
            self._loss_pending = True
            self.counters['bad_packets'] += 1
            self._warn('bad_packet', f'dropped an event packet: {error} '
                       f'({self.counters["bad_packets"]} so far)')
            return
        if msg.width and msg.height and (msg.width, msg.height) != (self.width, self.height):
            self._loss_pending = True
            self.counters['geometry_mismatch'] += 1
            self._warn('geometry', f'dropped an event packet of {msg.width}x{msg.height}: '
                       f'the calibration {self.calibration.name!r} is '
                       f'{self.width}x{self.height} ({self.counters["geometry_mismatch"]} '
                       'so far)', error=True)
            return
        self.counters['packets'] += 1
        lost = packets_lost(self._last_seq, msg.seq)
        if lost:
            self.counters['lost_packets'] += lost
            self._loss_pending = True
            # a lost TIME_HIGH would decode the next ≤ 4 ms of events 4 096 µs early
            self.decoder.resync()
        self._last_seq = int(msg.seq)
        now_ns = self.get_clock().now().nanoseconds
        jumped = self._last_clock_ns is not None and now_ns < self._last_clock_ns - CLOCK_JUMP_NS
        self._last_clock_ns = now_ns
        if jumped:
            # the decoder lives on this (executor) thread; the worker resets the scans
            self.decoder.reset()
        # decode here, not on the worker: the numba decoder releases the GIL, so packets
        # are decoded on one core while the worker computes depth on the other
        try:
            events, triggers = self.decoder.decode(words.view('u1'), msg.encoding)
        except PacketError as error:
            self._loss_pending = True
            self.counters['bad_packets'] += 1
            self._warn('bad_packet', f'dropped an event packet: {error}')
            return
        after_loss = self._loss_pending
        if events.size or triggers.size:
            # (after a loss the decoder may drop a whole packet while it resynchronises:
            # the flag then waits for the first packet whose events reach a scan)
            self._loss_pending = False
        self._watch_readout(events)
        with self._queue_ready:
            while self._intake and (len(self._intake) >= INTAKE_PACKETS
                                    or self._intake_events + events.size > INTAKE_EVENTS):
                dropped = self._intake.popleft()
                self._intake_events -= dropped[0].size
                self.counters['dropped_packets'] += 1
                if self._intake:        # the next packet now follows a loss
                    self._intake[0] = self._intake[0][:5] + (True,)
                else:
                    after_loss = True
            self._intake.append((events, triggers, msg.header, received, jumped, after_loss))
            self._intake_events += events.size
            self._queue_ready.notify()

    def _watch_readout(self, events):
        """Count busy runs of the readout (callback thread); warn when one saturates it."""
        self.readout.add(events['t'])
        runs = self.readout.saturated_runs
        if runs > self._saturated_seen:
            self._saturated_seen = runs
            self._warn('readout', f'the sensor readout ran at its limit '
                       f'({self.node_config.readout_limit_mev_s:g} Mev/s) for '
                       f'{self.readout.longest_run_us / 1e3:.1f} ms ({runs} such runs so '
                       "far): events wait in the sensor's FIFO and decode lines too far. "
                       'Raise the OFF threshold (driver set_bias bias_diff_off, e.g. 150: '
                       'a canopy scan 5.6 -> 1.0 cm RMSE) or reduce the event rate')

    def _ingest(self, events, triggers, header, received, jumped, after_loss):
        """Cut one decoded packet's events into scans (worker thread).

        ``after_loss``: packets before this one were lost — the scans it closes and the one
        it continues miss events (``Scan.incomplete``).
        """
        if jumped:
            self._reset('node time jumped back (bag loop?)')
        token = _Token(header, received, after_loss)
        wanted = self.node_config.decode_while_arriving
        early = wanted and len(self._intake) <= EARLY_BACKLOG_PACKETS
        if wanted and not early:
            self.counters['early_deferred'] += 1
        self.stream.estimator.decode_while_arriving = early
        with self._stream_lock:
            scans, reset = self.stream.push(events, triggers, token)
            if self.node_config.skip_when_behind and \
                    len(self._intake) > SKIP_BACKLOG_PACKETS and \
                    self.stream.assembler.drop_partial():
                # behind: the open scan will likely be skipped, stop its per-packet time map
                self.counters['incremental_dropped'] += 1
        if reset:
            self.counters['resets'] += 1
            self.get_logger().warning('sensor time went backwards (bag loop or replay '
                                      'restart): scan state reset')
        for scan in scans:
            self._enqueue_scan(scan, after_loss)

    def _enqueue_scan(self, scan, after_loss=False):
        if after_loss or any(t.after_loss for t in scan.tokens):
            scan.incomplete = True
        self._enqueue(scan)

    def _release_pending(self):
        """Queue the scans a newly arrived rig state settled as SCAN (worker thread)."""
        with self._stream_lock:
            scans = self.stream.release_pending()
        for scan in scans:
            self._enqueue_scan(scan)

    _last_seq = None
    _saturated_seen = 0       # saturated readout runs already warned about
    _saturated_reported = 0   # ... already reported in the diagnostics
    _loss_pending = False
    _release_wanted = False

    def _reset(self, why):
        """Drop the scan state (worker thread; the callback reset the decoder already)."""
        with self._stream_lock:
            self.stream.assembler.reset()
        self.counters['resets'] += 1
        self.get_logger().warning(f'{why}: scan state reset')

    def _on_rig_state(self, msg):
        with self._stream_lock:
            self.stream.timeline.add(int(msg.effective_time_us), int(msg.projector_mode),
                                     float(msg.power))
            waiting = self.stream.assembler.pending
        if waiting:     # closed scans waited for this state: the worker decides them now
            with self._queue_ready:
                self._release_wanted = True
                self._queue_ready.notify()

    def _on_camera_info(self, msg):
        if (msg.width, msg.height) != (self.width, self.height):
            self.counters['camera_info_mismatch'] += 1
            self._warn('camera_info', f'camera_info is {msg.width}x{msg.height}, the '
                       f'calibration {self.width}x{self.height}: using the calibration',
                       error=True)
        self._camera_info = msg

    def _on_rgb(self, msg):
        try:
            rgb = conv.image_to_numpy(msg)
        except conv.ConversionError as error:
            self.counters['bad_rgb'] += 1
            self._warn('rgb', f'ignored a spectral/rgb image: {error}')
            return
        if msg.encoding != 'rgb8' or rgb.shape[:2] != (self.height, self.width):
            self.counters['bad_rgb'] += 1
            self._warn('rgb', f'ignored a spectral/rgb image {msg.encoding} '
                       f'{msg.width}x{msg.height} (need rgb8 {self.width}x{self.height})')
            return
        self._rgb = rgb.copy()

    def _enqueue(self, scan):
        """Queue a completed scan (worker thread); beyond ``queue_size`` drop the oldest."""
        while len(self._queue) >= self.node_config.queue_size:
            self._queue.popleft()
            self.counters['dropped_scans'] += 1
        self._queue.append(scan)

    # --- worker ------------------------------------------------------------------------

    def _work(self):
        while not self._stop.is_set():
            with self._queue_ready:
                while not self._intake and not self._queue and not self._release_wanted \
                        and not self._stop.is_set():
                    self._queue_ready.wait(0.1)
                if self._stop.is_set():
                    return
                release, self._release_wanted = self._release_wanted, False
                packet = None
                if not release and self._intake and not self._queue:
                    packet = self._intake.popleft()
                    self._intake_events -= packet[0].size
            try:
                if release:
                    self._release_pending()
                    continue
                if packet is not None:
                    self._ingest(*packet)
                    continue
                if not self._queue:
                    continue
                scan = self._queue.popleft()
                if self.node_config.skip_when_behind and scan.event_count and \
                        len(self._intake) > SKIP_BACKLOG_PACKETS:
                    self.counters['dropped_scans'] += 1     # a newer scan is on its way
                    continue
                self._process(scan)
            except Exception as error:  # noqa: BLE001 - never let the worker die
                if self._stop.is_set():
                    return
                self.counters['processing_errors'] += 1
                self._warn('processing', f'{type(error).__name__}: {error}', error=True)

    def _process(self, scan):
        if self._pending_config is not None:
            config, self._pending_config = self._pending_config, None
            self.stream.estimator.reconfigure(config)
        if not scan.event_count:
            self.counters['empty_scans'] += 1
            self._warn('empty', f'scan {scan.index} has no events (projector off or '
                       'covered?)')
            return
        if scan.incomplete:
            self.counters['incomplete_scans'] += 1
            dropping = self.node_config.drop_incomplete_scans
            self._warn('incomplete', f'scan {scan.index} lost packets on the way '
                       f'({self.counters["incomplete_scans"]} such scans, '
                       f'{self.counters["lost_packets"]} packets lost so far): '
                       + ('dropped' if dropping else 'its depth has holes where they were'))
            if dropping:
                self.counters['dropped_scans'] += 1
                return
        t0 = time.perf_counter()
        if scan.origin_source == 'gap':
            with self._stream_lock:
                result = self.stream.depth(scan)
        else:
            result = self.stream.depth(scan)
        if result is None:
            self.counters['empty_scans'] += 1
            return
        if self._stop.is_set():
            return      # shut down while it was computed: the context is gone
        token = scan.tokens[-1] if scan.tokens else None
        header = self._output_header(token)
        # the image first: cloud building must not delay it
        self._image_pub.publish(conv.depth_image_msg(result.depth, header))
        self.counters['scans'] += 1
        self.process_ms.append(1e3 * (time.perf_counter() - t0))
        if token is not None:
            self.latency_ms.append(1e3 * (time.monotonic() - token.received))
        self._info_pub.publish(conv.camera_info_msg(self.calibration, header))
        # lazy: no cloud (≈ 5 MB) is built while nobody listens
        if self.node_config.publish_points and self._points_pub.get_subscription_count():
            self._points_pub.publish(conv.pointcloud_msg(
                result.depth, self.geometry.ray_x, self.geometry.ray_y, header,
                organized=self.node_config.organized_cloud, rgb=self._rgb))
        lit = result.stats['pixels_with_events']
        self.fill_rates.append(result.stats['valid'] / lit if lit else 0.0)
        if self._camera_info is None:
            self._warn('no_camera_info', 'no camera_info received yet: using the '
                       f'calibration {self.calibration.name!r} for the intrinsics')

    def _output_header(self, token):
        header = Header()
        if token is not None:
            header.stamp = token.header.stamp
            header.frame_id = self.node_config.frame_id or token.header.frame_id or \
                self.frame_id
        else:
            header.stamp = self.get_clock().now().to_msg()
            header.frame_id = self.frame_id
        return header

    # --- diagnostics and shutdown ------------------------------------------------------

    def _publish_diagnostics(self):
        now = time.monotonic()
        then, scans_then = self._rate_window
        scans = self.counters['scans']
        self._rate_window = (now, scans)
        rate = (scans - scans_then) / max(now - then, 1e-6)
        level = DiagnosticStatus.OK
        problems = ('bad_packets', 'geometry_mismatch', 'dropped_scans', 'dropped_packets',
                    'processing_errors', 'camera_info_mismatch')
        if any(self.counters[k] for k in problems):
            level = DiagnosticStatus.WARN
        saturated = self.readout.saturated_runs
        if saturated > self._saturated_reported:
            level = DiagnosticStatus.WARN      # the readout saturated since the last report
        self._saturated_reported = saturated
        values = {'scans_per_s': round(rate, 2), 'scans': scans}
        for name, series in (('processing_ms', self.process_ms),
                             ('latency_ms', self.latency_ms)):
            if series:
                ordered = sorted(series)
                values[f'{name}_median'] = round(ordered[len(ordered) // 2], 2)
                values[f'{name}_p95'] = round(ordered[int(0.95 * (len(ordered) - 1))], 2)
        if self.fill_rates:
            values['fill_rate'] = round(self.fill_rates[-1], 4)
        for key in ('packets', 'lost_packets', 'bad_packets', 'geometry_mismatch',
                    'dropped_packets', 'dropped_scans', 'empty_scans', 'resets',
                    'processing_errors', 'camera_info_mismatch', 'bad_rgb',
                    'incremental_dropped', 'early_deferred', 'incomplete_scans'):
            values[key] = self.counters[key]
        with self._stream_lock:
            values.update({f'scans_{k}': v for k, v in self.stream.assembler.counters.items()})
        values.update({f'decoder_{k}': v for k, v in self.decoder.counters().items()})
        values['camera_info'] = 'received' if self._camera_info is not None else 'missing'
        values['intake_backlog_packets'] = len(self._intake)
        values['readout_busy_ms'] = round(self.readout.busy_us / 1e3, 3)
        values['readout_longest_busy_us'] = self.readout.take_longest()
        values['readout_saturated_runs'] = saturated
        message = 'running' if scans else 'waiting for scans'
        self._diagnostics_pub.publish(diagnostic_array(self, 'depth', level, message, values))

    def _stop_worker(self):
        self._stop.set()
        with self._queue_ready:
            self._queue_ready.notify_all()

    def destroy_node(self):
        self._stop_worker()
        if self._worker.is_alive():
            self._worker.join(2.0)
        return super().destroy_node()


def main(args=None):
    """Entry point of ``ros2 run evspec_depth depth_node``."""
    return run_node(DepthNode, args, program='depth_node')
