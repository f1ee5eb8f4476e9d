"""spectral_node: threshold-sweep multispectral imaging as a ROS 2 action server.

``mode`` (read-only parameter):

- ``live`` (default): action server ``sweep`` (evspec_msgs/SpectralSweep). A goal is run by
  a state machine that calls the driver's ``set_bias`` / ``set_projector`` services with
  ``call_async`` and continues in the response callbacks (the execute callback is a
  coroutine that only awaits the machine's end); ``events`` (decoded EVT 3.0) and
  the effective times the driver answers with are associated to steps by the core's
  :class:`~evspec_spectral.core.assembly.SweepAssembler`. Nothing blocks: waits are states,
  a 20 ms watchdog timer enforces the driver / step timeouts and reacts to cancel requests.
  Cancel, a timeout, a refused bias or a step without flashes stop the sweep at once and
  restore every bias and the projector state it changed; only a complete sweep publishes
  ``spectral/cube`` (MultispectralCube, reliable) and, when R, G and B bands are present,
  ``spectral/rgb`` (sensor_msgs/Image rgb8, colour corrected). A second goal is rejected
  while one runs.
- ``replay``: no service calls and no goals; the recorded ``rig_state`` drives the step
  association (:class:`~evspec_spectral.core.replay.ReplaySweepTracker`) and every sweep
  seen in the stream is published as a cube once the events have passed its end.

Long computations (building the cube) run in a worker thread. Diagnostics at 1 Hz.
"""

import threading
import time
from dataclasses import dataclass, replace

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.node import Node
from rclpy.task import Future

from evspec_driver.conversions import PacketFormatError, packet_words
from evspec_driver.core.calibration import load_calibration
from evspec_driver.core.event_sources import PROJECTOR_MODE_NAMES, snapshot_from_rig_state
from evspec_driver.core.packets import packets_lost
from evspec_driver.core.stream_decoder import warm_up_kernels
from evspec_driver.ros_utils import (declare_bool, declare_float, declare_int, declare_str,
                                     diagnostic_array, events_qos, reliable_qos,
                                     rig_state_qos, run_node)
from evspec_msgs.action import SpectralSweep
from evspec_msgs.msg import EventPacket, MultispectralCube, RigState
from evspec_msgs.srv import SetBias, SetProjector
from evspec_spectral.conversions import cube_msg, rgb_image_msg
from evspec_spectral.core.adaptive import AdaptiveSettings
from evspec_spectral.core.assembly import FLASH_TIMING, SweepAssembler
from evspec_spectral.core.chart import rgb_band_indices
from evspec_spectral.core.colour_correction import CalibrationFileError, ColourCalibration
from evspec_spectral.core.cube import build_cube, srgb8
from evspec_spectral.core.normalise import ReferenceError, ReferenceMap

try:  # the ROS event-camera ecosystem's packet (metavision_driver); optional
    from event_camera_msgs.msg import EventPacket as EcosystemEventPacket
except ImportError:  # pragma: no cover - depends on the installation
    EcosystemEventPacket = None
from evspec_spectral.core.program import Collect, SetBias as SetBiasAction
from evspec_spectral.core.program import SweepProgram, restore_actions
from evspec_spectral.core.replay import ReplaySweepTracker
from evspec_spectral.core.sweep import (CODES_PER_DECADE, DEFAULT_OPERATING_POINTS,
                                        SWEEPABLE_BIASES, SweepError, validate_goal)
from sensor_msgs.msg import Image

MODES = ('live', 'replay')
STAGES = ('raw', 'curve')
RESULT_CODES = {name: getattr(SpectralSweep.Result, name) for name in (
    'OK', 'INVALID_GOAL', 'DRIVER_TIMEOUT', 'BIAS_REFUSED', 'NO_EVENTS', 'CANCELED', 'BUSY',
    'INTERNAL_ERROR')}
PROJECTOR_MODES = {'OFF': SetProjector.Request.MODE_OFF, 'SCAN': SetProjector.Request.MODE_SCAN,
                   'FLASH': SetProjector.Request.MODE_FLASH}
ROLLOVER_US = 1 << 24
WATCHDOG_S = 0.02


@dataclass(frozen=True)
class SpectralConfig:
    """The node's parameters after validation (units in the names)."""

    mode: str
    calibration: str
    colour_calibration: str
    reference_file: str
    cube_stage: str
    settle_time_us: int
    driver_timeout_s: float
    step_timeout_s: float
    projector_power: float
    use_operating_point: bool
    operating_biases: str
    flash_timing: str
    adaptive_coarse_fraction: float
    adaptive_min_reflectance: float
    adaptive_batch: int
    replay_sweep_bias: str
    replay_idle_s: float
    rgb_exposure: float
    frame_id: str
    event_camera_topic: str
    events_history: int


def parse_biases(text):
    """Parse ``'bias_fo=1800, bias_diff_on=1800'`` → dict; ValueError names the bad item."""
    out = {}
    for item in filter(None, (part.strip() for part in str(text).split(','))):
        name, sep, value = item.partition('=')
        if not sep:
            raise ValueError(f'operating_biases item {item!r} is not name=value')
        try:
            out[name.strip()] = int(value)
        except ValueError:
            raise ValueError(f'operating_biases item {item!r}: value is not an integer') \
                from None
    return out


class SpectralNode(Node):
    """Orchestrates band-by-band bias sweeps and publishes multispectral cubes."""

    def __init__(self, **kwargs):
        super().__init__('evspec_spectral', **kwargs)
        self.config = self._declare_parameters()
        self.calibration = load_calibration(self.config.calibration)
        self.colour_calibration, self.reference = self._load_colour_calibration()
        self.width, self.height = self.calibration.camera.width, self.calibration.camera.height
        from evspec_spectral.core.rig_runner import flash_period_us
        self.flash_period_us = flash_period_us(self.calibration, self.calibration.bands[0].name)
        self._lock = threading.RLock()
        self.rig_state = None
        self.run = None
        self._goal_reserved = False
        self.frame_id = self.config.frame_id
        self.counters = {'packets': 0, 'events': 0, 'bad_packets': 0, 'skipped_packets': 0,
                         'lost_packets': 0,
                         'sweeps_ok': 0, 'sweeps_failed': 0, 'cubes': 0, 'replay_sweeps': 0,
                         'replay_failed': 0}
        self.last_result = ''
        self.last_packet_time = None
        self._decoder = None
        self._time_offset_us = None
        self._last_decoded_us = None
        self._last_seq = None
        self._last_packet_stamp = None   # header stamp of the latest event packet
        # the decoder is made on the first packet: load its kernels now, not then
        warm_up_kernels()

        self._cube_pub = self.create_publisher(MultispectralCube, 'spectral/cube',
                                               reliable_qos(2))
        self._rgb_pub = self.create_publisher(Image, 'spectral/rgb', reliable_qos(2))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # deep queue: a cube being built or a slow turn must not cost packets (each lost
        # packet spoils a flash); 500 packets of 1 ms → half a second of stream
        history = self.config.events_history
        self.create_subscription(EventPacket, 'events', self._on_events, events_qos(history))
        if EcosystemEventPacket is not None and self.config.event_camera_topic:
            self.create_subscription(EcosystemEventPacket, self.config.event_camera_topic,
                                     self._on_events, events_qos(history))
        self.create_subscription(RigState, 'rig_state', self._on_rig_state,
                                 rig_state_qos())
        self.tracker = None
        if self.config.mode == 'replay':
            self.tracker = ReplaySweepTracker(self.width, self.height, self.flash_period_us,
                                              self.config.settle_time_us,
                                              self.config.replay_sweep_bias or None)
        self.set_bias_client = self.create_client(SetBias, 'set_bias')
        self.set_projector_client = self.create_client(SetProjector, 'set_projector')
        self._action_server = ActionServer(
            self, SpectralSweep, 'sweep', execute_callback=self._execute,
            goal_callback=self._on_goal, cancel_callback=self._on_cancel)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(WATCHDOG_S, self._watchdog)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f'ready: mode={self.config.mode} rig={self.calibration.name} '
            f'colour_calibration={self.config.colour_calibration or "none"} '
            f'reference={"panel_99" if self.reference else "none"}')

    # --- configuration -----------------------------------------------------------------

    def _declare_parameters(self):
        mode = declare_str(self, 'mode', 'live', 'live: action server driving the driver; '
                           'replay: assemble cubes from recorded rig_state + events',
                           read_only=True)
        if mode not in MODES:
            raise ValueError(f'parameter mode={mode!r}: expected one of {MODES}')
        config = SpectralConfig(
            mode=mode,
            calibration=declare_str(self, 'calibration', 'portable',
                                    'rig calibration: shipped name (portable, lab) or YAML path',
                                    read_only=True),
            colour_calibration=declare_str(
                self, 'colour_calibration', '',
                'colour calibration YAML (white balance + curve + flat-field reference); '
                'empty = none', read_only=True),
            reference_file=declare_str(self, 'reference_file', '',
                                       '99 % panel flat field (.npz); empty = the one the '
                                       'colour calibration names', read_only=True),
            cube_stage=declare_str(self, 'cube_stage', 'curve',
                                   'correction applied to published cubes: raw or curve',
                                   read_only=True),
            settle_time_us=declare_int(self, 'settle_time_us', 0, 0, 100000,
                                       'flashes starting sooner than this after a bias '
                                       'change are discarded [us]'),
            driver_timeout_s=declare_float(self, 'driver_timeout_s', 2.0, 0.05, 60.0,
                                           'a driver service call slower than this aborts '
                                           'the sweep [s]'),
            step_timeout_s=declare_float(self, 'step_timeout_s', 3.0, 0.1, 60.0,
                                         'a step whose flashes do not arrive in this time '
                                         'aborts the sweep with NO_EVENTS [s]'),
            projector_power=declare_float(self, 'projector_power', 1.0, 0.0, 1.0,
                                          'projector power during flashes [0..1]'),
            use_operating_point=declare_bool(self, 'use_operating_point', True,
                                             'hold the operating biases of the swept bias '
                                             'during a sweep (restored afterwards)'),
            operating_biases=declare_str(self, 'operating_biases', '',
                                         'override the operating point: "name=value, ..."; '
                                         'empty = calibration file, else built-in table'),
            flash_timing=declare_str(self, 'flash_timing', 'trigger',
                                     'trigger: flashes start at EXT_TRIGGER edges; period: '
                                     'at effective time + k * flash period', read_only=True),
            adaptive_coarse_fraction=declare_float(
                self, 'adaptive_coarse_fraction', 1.0, 0.1, 1.0,
                'adaptive sweep: share of the step budget on uniform coarse levels'),
            adaptive_min_reflectance=declare_float(
                self, 'adaptive_min_reflectance', 0.02, 0.001, 0.5,
                'adaptive sweep: darkest reflectance its range must reach'),
            adaptive_batch=declare_int(self, 'adaptive_batch', 1, 1, 16,
                                       'adaptive sweep: refinement levels chosen per round'),
            replay_sweep_bias=declare_str(self, 'replay_sweep_bias', '',
                                          'replay: swept bias; empty = infer from rig_state',
                                          read_only=True),
            replay_idle_s=declare_float(self, 'replay_idle_s', 1.0, 0.1, 60.0,
                                        'replay: finish a sweep when no packet came for '
                                        'this long [s]'),
            rgb_exposure=declare_float(self, 'rgb_exposure', 1.0, 0.1, 10.0,
                                       'gain applied before sRGB encoding of spectral/rgb'),
            frame_id=declare_str(self, 'frame_id', 'evspec_camera_optical_frame',
                                 'frame of the outputs until an event packet names one',
                                 read_only=True),
            event_camera_topic=declare_str(self, 'event_camera_topic', 'event_camera/events',
                                           'event_camera_msgs/EventPacket topic (used when '
                                           'that package is importable); empty = off',
                                           read_only=True),
            events_history=declare_int(self, 'events_history', 500, 1, 10000,
                                       'packets the events reader keeps while the node is '
                                       'busy [packets]; older ones are lost (counted, their '
                                       'flashes not used): 2000 on a loaded bag replay',
                                       read_only=True),
        )
        self._check_config(config)
        return config

    @staticmethod
    def _check_config(config):
        if config.cube_stage not in STAGES:
            raise ValueError(f'parameter cube_stage={config.cube_stage!r}: expected one of '
                             f'{STAGES}')
        if config.flash_timing not in FLASH_TIMING:
            raise ValueError(f'parameter flash_timing={config.flash_timing!r}: expected one '
                             f'of {FLASH_TIMING}')
        if config.replay_sweep_bias and config.replay_sweep_bias not in SWEEPABLE_BIASES:
            raise ValueError(f'parameter replay_sweep_bias={config.replay_sweep_bias!r}: '
                             f'expected empty or one of {SWEEPABLE_BIASES}')
        parse_biases(config.operating_biases)

    def _validate_parameters(self, parameters):
        updates = {p.name: p.value for p in parameters if hasattr(self.config, p.name)}
        try:
            self._check_config(replace(self.config, **updates))
        except (TypeError, ValueError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters):
        updates = {p.name: p.value for p in parameters if hasattr(self.config, p.name)}
        if updates:
            self.config = replace(self.config, **updates)   # used from the next goal on

    def _load_colour_calibration(self):
        colour, reference = None, None
        if self.config.colour_calibration:
            try:
                colour = ColourCalibration.load(self.config.colour_calibration)
            except CalibrationFileError as error:
                raise ValueError(f'parameter colour_calibration: {error}') from None
        path = self.config.reference_file or (colour.reference_path() if colour else None)
        if path:
            try:
                reference = ReferenceMap.load(path)
            except ReferenceError as error:
                raise ValueError(f'reference file: {error}') from None
            if reference.level.shape[1:] != (self.calibration.camera.height,
                                             self.calibration.camera.width):
                raise ValueError(f'reference file {str(path)!r} is '
                                 f'{reference.level.shape[2]}x{reference.level.shape[1]}, '
                                 f'camera of rig {self.calibration.name!r} is '
                                 f'{self.calibration.camera.width}x'
                                 f'{self.calibration.camera.height}')
        if colour is not None and colour.rig and colour.rig != self.calibration.name:
            self.get_logger().warning(f'colour calibration was fitted on rig {colour.rig!r}, '
                                      f'this node runs rig {self.calibration.name!r}')
        return colour, reference

    def operating_point(self, sweep_bias):
        """Biases held while ``sweep_bias`` is swept (parameter > calibration > table)."""
        if not self.config.use_operating_point:
            return {}
        explicit = parse_biases(self.config.operating_biases)
        if explicit:
            return explicit
        colour = self.colour_calibration
        if colour is not None and colour.sweep_bias == sweep_bias and colour.operating_biases:
            return dict(colour.operating_biases)
        return dict(DEFAULT_OPERATING_POINTS.get((self.calibration.name, sweep_bias), {}))

    def codes_per_decade(self):
        """Bias-law constants (calibration file overrides the nominal ones)."""
        values = dict(CODES_PER_DECADE)
        if self.colour_calibration is not None:
            values.update(self.colour_calibration.bias_codes_per_decade)
        return values

    # --- inputs ------------------------------------------------------------------------

    def _on_rig_state(self, msg):
        snapshot = snapshot_from_rig_state(msg)
        with self._lock:
            self.rig_state = snapshot
            if msg.header.frame_id:
                self.frame_id = msg.header.frame_id
            if self.tracker is not None:
                previous = self.tracker.last_state_us
                self.tracker.on_state(snapshot)
                if previous is not None and self.tracker.last_state_us < previous:
                    self._reset_decoder()      # bag loop: the stream starts again

    def _reset_decoder(self):
        self._decoder = None
        self._time_offset_us = None
        self._last_decoded_us = None

    def _decode(self, msg):
        """Decode a packet → (events, triggers), or None (counted, logged throttled)."""
        from evspec_driver.core.evt2 import Evt2Decoder
        from evspec_driver.core.evt3 import Evt3Decoder
        try:
            words = packet_words(msg)
        except PacketFormatError as error:
            self.counters['bad_packets'] += 1
            self.get_logger().warning(f'dropping packet: {error}', throttle_duration_sec=5.0)
            return None
        kind = msg.encoding
        if self._decoder is None or self._decoder[0] != kind:
            decoder = Evt3Decoder(width=self.width, height=self.height) if kind == 'evt3' \
                else Evt2Decoder(width=self.width, height=self.height)
            self._decoder = (kind, decoder)
        try:
            return self._decoder[1].decode(words)
        except Exception as error:   # decoders count bad words; never kill the node
            self.counters['bad_packets'] += 1
            self.get_logger().warning(f'cannot decode packet: {error}',
                                      throttle_duration_sec=5.0)
            self._decoder = None
            return None

    def _on_events(self, msg):
        with self._lock:
            self.last_packet_time = time.monotonic()
            lost = packets_lost(self._last_seq, msg.seq)
            gap = lost > 0
            if gap:
                self.counters['lost_packets'] += lost
                if self._decoder is not None:
                    # a lost TIME_HIGH would put the next ≤ 4 ms of events 4 096 µs early
                    self._decoder[1].resync()
                self.get_logger().warning(
                    f'{lost} event packets lost ({self.counters["lost_packets"]} so far: '
                    'the node fell behind the stream; on bag replay a lower driver rate '
                    'helps): the flashes they touched are not used',
                    throttle_duration_sec=5.0)
            self._last_seq = int(msg.seq)
            self._last_packet_stamp = msg.header.stamp
            if msg.header.frame_id:
                self.frame_id = msg.header.frame_id
            run = self.run
            if self.tracker is None and (run is None or not run.wants_events):
                self.counters['skipped_packets'] += 1
                return
            decoded = self._decode(msg)
            if decoded is None:
                return
            events, triggers = decoded
            self.counters['packets'] += 1
            self.counters['events'] += int(events.size)
            try:
                if self.tracker is not None:
                    self.tracker.add(events, triggers, gap)
                    return
                events, triggers = self._unwrap(events, triggers, run.reference_time_us)
                if events is not None:
                    run.on_events(events, triggers, self._last_decoded_us, gap)
            except Exception as error:   # a bug here must stop the sweep, not the node
                self.get_logger().error(f'event assembly failed: {error!r}',
                                        throttle_duration_sec=5.0)
                if run is not None:
                    run.abort('INTERNAL_ERROR', f'event assembly failed: '
                              f'{type(error).__name__}: {error}')

    def _unwrap(self, events, triggers, reference_us):
        """Put a live run's decoder times (counted from the run's start) on the driver clock.

        A decoder started mid-stream does not know how many 2^24 µs rollovers passed; the
        first effective time the driver answered fixes them. Events before it are dropped.
        """
        decoder = self._decoder[1]
        last = decoder.last_time_us
        if self._time_offset_us is None:
            if reference_us is None or last is None:
                return None, None
            loops = round((reference_us - last) / ROLLOVER_US)
            self._time_offset_us = int(loops) * ROLLOVER_US
        offset = self._time_offset_us
        if offset:
            events = events.copy()
            events['t'] += offset
            triggers = triggers.copy()
            triggers['t'] += offset
        self._last_decoded_us = None if last is None else last + offset
        return events, triggers

    # --- action server -----------------------------------------------------------------

    def _on_goal(self, goal_request):
        with self._lock:
            if self.config.mode != 'live':
                self.get_logger().warning('goal rejected: mode is replay (no driver calls)')
                return GoalResponse.REJECT
            if self.run is not None or self._goal_reserved:
                self.get_logger().warning('goal rejected: a sweep is running')
                return GoalResponse.REJECT
            self._goal_reserved = True
            return GoalResponse.ACCEPT

    def _on_cancel(self, goal_handle):
        with self._lock:
            run = self.run
            if run is not None and run.goal_handle.goal_id == goal_handle.goal_id:
                run.abort('CANCELED', 'cancelled by the client')
        return CancelResponse.ACCEPT

    async def _execute(self, goal_handle):
        """Start the sweep's state machine and await its end (a coroutine: nothing blocks).

        The state machine advances in service-response, event and timer callbacks; this
        coroutine only waits for the future it resolves and sets the goal's final state.
        """
        with self._lock:
            self._goal_reserved = False
            run = SweepRun(self, goal_handle)
            self.run = run
            self._reset_decoder()
            run.start()
        result = await run.done
        if result.error_code == SpectralSweep.Result.OK:
            goal_handle.succeed()
        elif goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return result

    def run_finished(self, run, result):
        """Record a finished run and resolve the future its goal awaits (any thread)."""
        with self._lock:
            if self.run is run:
                self.run = None
                self._reset_decoder()
            name = next(k for k, v in RESULT_CODES.items() if v == result.error_code)
            self.last_result = f'{name}: {result.message}'
            self.counters['sweeps_ok' if name == 'OK' else 'sweeps_failed'] += 1
            log = self.get_logger().info if name == 'OK' else self.get_logger().warning
            log(f'sweep finished: {self.last_result}')
        run.done.set_result(result)

    # --- timers ------------------------------------------------------------------------

    def _watchdog(self):
        with self._lock:
            if self.run is not None:
                self.run.check(time.monotonic())
            if self.tracker is not None:
                idle = self.last_packet_time is not None and \
                    time.monotonic() - self.last_packet_time > self.config.replay_idle_s
                for sweep in self.tracker.ready(force=idle):
                    self._finish_replay(sweep)

    def _finish_replay(self, sweep):
        try:
            goal, merged = sweep.goal()
        except SweepError as error:
            self.counters['replay_failed'] += 1
            self.get_logger().warning(f'replayed sweep skipped: {error}')
            return
        band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in self.calibration.bands}
        band_info.update(sweep.band_info)
        self.counters['replay_sweeps'] += 1
        damaged = int(merged.counters.get('flashes_damaged', 0))
        log = self.get_logger().warning if damaged else self.get_logger().info
        log(f'replayed sweep: {len(goal.bands)} bands, {goal.sweep_bias} '
            f'{goal.method_name}, {merged.flash_count()} flashes'
            + (f' ({damaged} more were hit by lost packets and not used: fewer flashes per step, '
               'noisier bands)' if damaged else ''))
        # stamped with the recording's time (the last packet's header), like depth/image,
        # so that consumers pair the cube with depth images of the same recording
        self.build_and_publish(merged, goal, band_info, lambda stamp, error: None,
                               stamp=self._last_packet_stamp)

    def build_and_publish(self, assembler, goal, band_info, done, stamp=None):
        """Build the cube in a worker thread, publish it, then call ``done(stamp, error)``.

        ``stamp``: header stamp of the outputs (default: the node clock when built).
        """
        reference = self.reference
        colour = self.colour_calibration
        stage = self.config.cube_stage
        exposure = self.config.rgb_exposure
        frame_id = self.frame_id
        cpd = self.codes_per_decade()

        def work():
            try:
                cube = build_cube(assembler, goal, band_info, reference, colour, stage, cpd)
                out_stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
                self._cube_pub.publish(cube_msg(cube, out_stamp, frame_id))
                picks = rgb_band_indices(cube.wavelengths_nm)
                if picks is not None:
                    self._rgb_pub.publish(rgb_image_msg(srgb8(cube, picks, exposure), out_stamp,
                                                        frame_id))
                self.counters['cubes'] += 1
                done(out_stamp, None)
            except SweepError as error:
                done(None, error)
            except Exception as error:  # report, never kill the node
                self.get_logger().error(f'building the cube failed: {error!r}')
                done(None, SweepError(SweepError.INTERNAL_ERROR, f'building the cube failed: '
                                      f'{type(error).__name__}: {error}'))

        threading.Thread(target=work, name='spectral_cube', daemon=True).start()

    def _publish_diagnostics(self):
        with self._lock:
            run = self.run
            level = DiagnosticStatus.OK
            if self.counters['bad_packets'] or self.last_result.split(':')[0] not in \
                    ('', 'OK', 'CANCELED'):
                level = DiagnosticStatus.WARN
            if run is not None:
                message = (f'sweeping: band {run.program.band_index if run.program else 0}, '
                           f'step {run.program.step if run.program else 0}, '
                           f'{100 * run.fraction_done:.0f} %')
            elif self.config.mode == 'replay':
                message = 'replay: assembling recorded sweeps'
            else:
                message = 'idle'
            values = dict(self.counters, mode=self.config.mode, rig=self.calibration.name,
                          last_result=self.last_result,
                          colour_calibration=self.config.colour_calibration or 'none',
                          reference='panel_99' if self.reference else 'none')
        self._diagnostics_pub.publish(diagnostic_array(self, 'sweep', level, message, values))

    def destroy_node(self):
        with self._lock:
            if self.run is not None:   # no executor left to restore with: say so
                try:
                    self.run._finish('CANCELED', 'node shutting down; rig not restored')
                except Exception:    # the action server may already be gone
                    pass
        self._action_server.destroy()
        return super().destroy_node()


class _Pending:
    """A driver service call in flight: its future, deadline and action."""

    def __init__(self, future, deadline, action, restoring):
        self.future = future
        self.deadline = deadline
        self.action = action
        self.restoring = restoring
        self.retry_at = None


class SweepRun:
    """One goal's state machine (module docstring). Every method runs under the node lock."""

    def __init__(self, node, goal_handle):
        self.node = node
        self.goal_handle = goal_handle
        self.request = goal_handle.request
        self.config = node.config
        self.result = None
        self.done = Future()
        self.started = time.monotonic()
        self.phase = 'waiting_state'
        self.deadline = self.started + self.config.driver_timeout_s
        self.goal = self.program = self.assembler = self._actions = None
        self.pending = None
        self.collect = None
        self.error = None
        self.reference_time_us = None
        self.initial_biases = {}
        self.initial_projector = None
        self.current_biases = {}
        self.touched = set()
        self.restore_queue = []
        self.restore_problems = []

    @property
    def wants_events(self):
        """Return True while decoded events matter (the sweep's steps are running)."""
        return self.phase in ('changing', 'collecting')

    @property
    def fraction_done(self):
        """Share of the steps completed."""
        return self.program.fraction_done if self.program is not None else 0.0

    # --- start ---------------------------------------------------------------------------

    def start(self):
        """Validate the goal against the rig state in force and send the first change."""
        state = self.node.rig_state
        if state is None:
            return               # the watchdog waits for a latched rig_state until deadline
        request = self.request
        node = self.node
        try:
            self.goal = validate_goal(list(request.bands), request.sweep_bias, request.start,
                                      request.stop, request.steps, request.flashes_per_step,
                                      request.method, node.calibration.band_names,
                                      state.biases, node.operating_point(request.sweep_bias))
        except SweepError as error:
            self._finish(error.code, str(error))
            return
        if self.goal.method != 0 and node.reference is not None and \
                node.reference.sweep_bias != self.goal.sweep_bias:
            node.get_logger().warning(f'reference was captured sweeping '
                                      f'{node.reference.sweep_bias}, goal sweeps '
                                      f'{self.goal.sweep_bias}: cube scaled per band instead')
        self.initial_biases = dict(state.biases)
        self.current_biases = dict(state.biases)
        mode = PROJECTOR_MODE_NAMES.get(state.projector_mode, 'OFF')
        self.initial_projector = (mode, state.band_name or None, float(state.power))
        self.assembler = SweepAssembler(node.width, node.height, node.flash_period_us,
                                        self.config.settle_time_us,
                                        count_events=self.goal.method == 1,
                                        flash_timing=self.config.flash_timing)
        settings = AdaptiveSettings(coarse_fraction=self.config.adaptive_coarse_fraction,
                                    min_reflectance=self.config.adaptive_min_reflectance,
                                    batch=self.config.adaptive_batch)
        self.program = SweepProgram(self.goal, self.assembler, state.biases, node.reference,
                                    settings, self.config.projector_power,
                                    node.codes_per_decade())
        self._actions = self.program.actions()
        self.phase = 'changing'
        node.get_logger().info(
            f'sweep: {self.goal.method_name} {self.goal.sweep_bias} '
            f'{self.goal.start}->{self.goal.stop}, {self.goal.steps_per_band} steps x '
            f'{self.goal.flashes_per_step} flashes, bands {", ".join(self.goal.bands)}, '
            f'operating {self.goal.operating_biases or "none"}')
        self._advance()

    # --- the sweep -----------------------------------------------------------------------

    def _advance(self):
        if self.phase != 'changing':
            return
        try:
            action = next(self._actions)
        except StopIteration:
            self._begin_restore(None)
            return
        except SweepError as error:
            self.abort(error.code, str(error))
            return
        except Exception as error:   # a bug must not leave the rig swept
            self.abort('INTERNAL_ERROR', f'{type(error).__name__}: {error}')
            return
        if isinstance(action, Collect):
            self.phase = 'collecting'
            self.collect = (action, time.monotonic() + self.config.step_timeout_s)
            self._check_collect()
            return
        self._send(action, restoring=False)

    def _send(self, action, restoring):
        """Call the driver for ``action``; before its service is matched, wait (watchdog).

        A request sent before discovery has matched the service can be lost, so the call
        waits until ``service_is_ready()``; an answer lost the same way (the reply path is
        matched separately) is covered by sending the same request once more after a
        quarter of ``driver_timeout_s`` — the first answer wins. Both are idempotent (same
        value), and a flash the rig takes at the new level before the answer that counts
        lands in a step that already has its flashes, so it is discarded.
        """
        pending = _Pending(None, time.monotonic() + self.config.driver_timeout_s, action,
                           restoring)
        self.pending = pending
        self._call(pending)

    def _call(self, pending):
        node, action = self.node, pending.action
        client = node.set_bias_client if isinstance(action, SetBiasAction) \
            else node.set_projector_client
        if not client.service_is_ready():
            return                       # the watchdog retries until the deadline
        if isinstance(action, SetBiasAction):
            request = SetBias.Request(name=action.name, value=int(action.value))
            self.touched.add(action.name)
            self.current_biases[action.name] = int(action.value)
        else:
            request = SetProjector.Request(mode=PROJECTOR_MODES[action.mode],
                                           band_name=action.band or '', wavelength_nm=0.0,
                                           power=float(action.power))
        future = client.call_async(request)
        if pending.future is None:
            pending.retry_at = time.monotonic() + min(0.5, 0.25 * self.config.driver_timeout_s)
        pending.future = future
        future.add_done_callback(lambda f, p=pending: self._on_response(p, f))

    def _on_response(self, pending, future):
        with self.node._lock:
            if self.pending is not pending:
                return       # answered after a timeout, a cancel or an earlier reply
            self.pending = None
            try:
                response = future.result()
            except Exception as error:
                response = None
                problem = f'{type(error).__name__}: {error}'
            action = pending.action
            if response is not None and response.success:
                effective = int(response.effective_time_us)
                if self.reference_time_us is None:
                    self.reference_time_us = effective
                try:
                    self.assembler.set_segment(effective, None if pending.restoring
                                               else action.key, self.goal.flashes_per_step)
                except ValueError as error:      # the driver's clock went backwards
                    response = None
                    problem = f'{_describe(action)}: {error}'
            elif response is not None:
                problem = f'{_describe(action)} refused: {response.message}'
            if pending.restoring:
                if response is None or not response.success:
                    self.restore_problems.append(problem)
                self._restore_next()
                return
            if response is None or not response.success:
                busy = response is not None and response.error_code == \
                    (SetBias.Response.BUSY if isinstance(action, SetBiasAction)
                     else SetProjector.Response.BUSY)
                code = 'BUSY' if busy else \
                    ('BIAS_REFUSED' if isinstance(action, SetBiasAction) else 'INTERNAL_ERROR')
                self.abort(code, problem)
                return
            self._advance()

    def on_events(self, events, triggers, sensor_time_us, gap=False):
        """Take decoded events (driver clock) while the sweep runs; ``gap``: packets lost."""
        if self.assembler is None:
            return
        if gap:
            self.assembler.mark_gap()
        self.assembler.add(events, triggers)
        if sensor_time_us is not None:
            self.assembler.flush(sensor_time_us)
        if self.phase == 'collecting':
            self._check_collect()

    def _check_collect(self):
        action, _ = self.collect
        if self.assembler.flashes(action.key) < action.flashes:
            return
        self.collect = None
        self.phase = 'changing'
        feedback = SpectralSweep.Feedback(
            band_index=int(action.band_index), step=int(action.step),
            fraction_done=float(min(1.0, (self.program.steps_done + 1) /
                                    max(self.goal.total_steps, 1))),
            elapsed_s=float(time.monotonic() - self.started))
        self.goal_handle.publish_feedback(feedback)
        self._advance()

    def check(self, now):
        """Watchdog: waiting for state, driver timeouts, step timeouts, cancel requests."""
        if self.phase == 'finished':
            return
        if self.phase == 'waiting_state':
            if self.node.rig_state is not None:
                self.start()
            elif now > self.deadline:
                self._finish('DRIVER_TIMEOUT', 'no rig_state from the driver within '
                             f'{self.config.driver_timeout_s} s (is driver_node running?)')
            return
        if self.goal_handle.is_cancel_requested and self.phase != 'restoring':
            self.abort('CANCELED', 'cancelled by the client')
            return
        pending = self.pending
        if pending is not None and pending.future is None and now <= pending.deadline:
            self._call(pending)
            return
        if pending is not None and pending.retry_at is not None and now >= pending.retry_at \
                and now <= pending.deadline:
            pending.retry_at = None
            self._call(pending)              # same request once more (lost reply)
            return
        if pending is not None and now > pending.deadline:
            self.pending = None
            problem = (f'driver did not answer {_describe(pending.action)} within '
                       f'{self.config.driver_timeout_s} s'
                       + ('' if pending.future is not None else ' (service not available)'))
            if pending.restoring:
                self.restore_problems.append(problem)
                self._restore_next()
            else:
                self.abort('DRIVER_TIMEOUT', problem)
            return
        if self.phase == 'collecting' and self.collect is not None and now > self.collect[1]:
            action = self.collect[0]
            counters = self.assembler.counters
            self.abort('NO_EVENTS',
                       f'band {self.goal.bands[action.band_index]!r} step {action.step} '
                       f'({self.goal.sweep_bias} = {action.key[1]}): '
                       f'{self.assembler.flashes(action.key)} of {action.flashes} flashes in '
                       f'{self.config.step_timeout_s} s (events seen {counters["events"]}, '
                       f'triggers {counters["triggers"]})')

    # --- ending --------------------------------------------------------------------------

    def abort(self, code, message):
        """Stop the sweep now (no further step) and restore the rig; result ``code``."""
        if self.phase in ('restoring', 'building', 'finished'):
            return
        if self.phase == 'waiting_state' or self.goal is None:
            self._finish(code, message)
            return
        self.pending = None
        self.collect = None
        self._begin_restore((code, message))

    def _begin_restore(self, error):
        self.error = error
        self.phase = 'restoring'
        targets = {name: self.initial_biases[name] for name in self.touched
                   if name in self.initial_biases}
        mode, band, power = self.initial_projector
        self.restore_queue = restore_actions(targets, dict(self.current_biases),
                                             (mode, band, power))
        # a bias whose request was in flight may or may not have been applied: set them all
        queued = {a.name for a in self.restore_queue if isinstance(a, SetBiasAction)}
        extra = [SetBiasAction(n, v) for n, v in sorted(targets.items()) if n not in queued]
        self.restore_queue = extra + self.restore_queue
        self._restore_next()

    def _restore_next(self):
        if self.phase != 'restoring':
            return
        if self.restore_queue:
            self._send(self.restore_queue.pop(0), restoring=True)
            return
        suffix = ''
        if self.restore_problems:
            suffix = '; rig restore incomplete: ' + '; '.join(self.restore_problems)
        if self.error is not None:
            code, message = self.error
            self._finish(code, message + (suffix or '; rig restored'))
            return
        self.phase = 'building'
        band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm)
                     for b in self.node.calibration.bands}
        goal, assembler = self.goal, self.assembler
        summary = (f'{len(goal.bands)} band(s), {assembler.flash_count()} flashes, '
                   f'{assembler.capture_span_us() * 1e-6:.2f} s sensor time{suffix}')

        def done(stamp, error):
            with self.node._lock:
                if error is not None:
                    self._finish(error.code, str(error) + suffix)
                else:
                    self._finish('OK', f'cube published: {summary}', stamp)

        self.node.build_and_publish(assembler, goal, band_info, done)

    def _finish(self, code, message, stamp=None):
        if self.phase == 'finished':
            return
        self.phase = 'finished'
        self.result = SpectralSweep.Result(error_code=RESULT_CODES[code], message=message,
                                           cube_stamp=stamp if stamp is not None else Time())
        self.node.run_finished(self, self.result)


def _describe(action):
    if isinstance(action, SetBiasAction):
        return f'set_bias {action.name}={action.value}'
    return f'set_projector {action.mode} {action.band or ""}'.rstrip()


def main(args=None):
    """Entry point of ``ros2 run evspec_spectral spectral_node``."""
    return run_node(SpectralNode, args, program='spectral_node')


__all__ = ['SpectralNode', 'SweepRun', 'parse_biases', 'main']
