"""driver_node: the camera + projector of the evspec stack.

Backends (read-only parameter ``backend``):

- ``sim`` (default): the virtual rig renders ``scene`` under the ``calibration`` rig in real
  time on the node clock; bias and projector changes take physical effect from a definite
  sensor time, announced in ``rig_state.effective_time_us``.
- ``raw``: a Prophesee RAW (EVT 3.0 passed through, EVT 2.0 transcoded) or DAT file.
- ``bag``: a rosbag2 recording of this stack's topics or of a metavision_driver camera.

Replay backends republish recorded state in step with the events and refuse bias and
projector changes (BUSY: a replay cannot change the past). Events go out as EVT 3.0
EventPackets closed every ``packet_time_us`` of sensor time or at ``max_packet_events``.

Threads: a producer reads / simulates and paces the source; a publisher drains a bounded
queue (drop-oldest, counted) into the ``events`` topic. Callbacks never block.
"""

import collections
import threading
import time
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo

from evspec_driver.conversions import (camera_info_msg, rig_state_msg, set_packet_bytes)
from evspec_driver.core.biases import BIAS_SPECS, BiasError, apply_bias
from evspec_driver.core.calibration import camera_info_fields, load_calibration
from evspec_driver.core.event_sources import (PROJECTOR_FLASH, PROJECTOR_MODE_NAMES,
                                              PROJECTOR_OFF, PROJECTOR_SCAN, BagEventSource,
                                              BagPacket, RecordingSource, RigSnapshot)
from evspec_driver.ros_utils import (declare_bool, declare_float, declare_int, declare_str,
                                     diagnostic_array, events_qos, latched_qos, rig_state_qos,
                                     run_node)
from evspec_msgs.msg import EventPacket, RigState
from evspec_msgs.srv import GetBiases, SetBias, SetProjector

BACKENDS = ('sim', 'raw', 'bag')
MODE_BY_NAME = {'off': PROJECTOR_OFF, 'scan': PROJECTOR_SCAN, 'flash': PROJECTOR_FLASH}
WAIT_FOR_SUBSCRIBERS_S = 60.0   # longest wait for wait_for_subscribers [s]
MAX_LATE_S = 0.25  # a source this far behind real time is re-anchored (counted)


@dataclass(frozen=True)
class DriverConfig:
    """The driver's parameters after validation (units in the names)."""

    backend: str
    calibration: str
    input_path: str
    event_topic: str
    scene: str
    scene_distance_m: float
    seed: int
    realtime: bool
    rate: float
    loop: bool
    restamp: bool
    start_delay_s: float
    wait_for_subscribers: int
    packet_time_us: int
    max_packet_events: int
    queue_limit: int
    frame_id: str
    projector_mode: str
    band: str


class DriverNode(Node):
    """Event-camera + projector driver (backends: virtual rig, RAW/DAT file, rosbag2)."""

    def __init__(self, **kwargs):
        super().__init__('evspec_driver', **kwargs)
        self.config = self._declare_parameters()
        self.calibration = load_calibration(self.config.calibration)
        self.biases = {name: self.get_parameter(name).value for name in BIAS_SPECS}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._queue = collections.deque()
        self._queue_ready = threading.Condition(self._lock)
        self.counters = collections.Counter()
        self.source_status = 'starting'
        self.source_error = ''
        self.sensor_time_us = 0
        self._seq = 0
        self._rate_window = (time.monotonic(), 0, 0)
        self.delays_ms = collections.deque(maxlen=2000)  # publish - due of the last event
        self.replay = self.config.backend != 'sim'
        self.source = self._open_source()
        self.state = self._initial_state()

        self._events_pub = self.create_publisher(EventPacket, 'events', events_qos(100))
        self._state_pub = self.create_publisher(RigState, 'rig_state', rig_state_qos())
        self._camera_info_pub = self.create_publisher(CameraInfo, 'camera_info', latched_qos(1))
        self._projector_info_pub = self.create_publisher(CameraInfo, 'projector/camera_info',
                                                         latched_qos(1))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(SetBias, 'set_bias', self._on_set_bias)
        self.create_service(GetBiases, 'get_biases', self._on_get_biases)
        self.create_service(SetProjector, 'set_projector', self._on_set_projector)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(1.0, self._publish_diagnostics)
        self._publish_camera_infos()
        self._publish_state(self.state)

        self._producer = threading.Thread(target=self._produce, name='driver_producer',
                                          daemon=True)
        self._publisher = threading.Thread(target=self._publish_loop, name='driver_publisher',
                                           daemon=True)
        self._producer.start()
        self._publisher.start()
        self.get_logger().info(
            f'ready: backend={self.config.backend} '
            f'{self.config.input_path or self.config.scene} rig={self.calibration.name}')

    # --- configuration -----------------------------------------------------------------

    def _declare_parameters(self):
        backend = declare_str(self, 'backend', 'sim',
                              f'event source, one of {"/".join(BACKENDS)}', read_only=True)
        if backend not in BACKENDS:
            raise ValueError(f'parameter backend={backend!r}: expected one of {BACKENDS}')
        config = DriverConfig(
            backend=backend,
            calibration=declare_str(self, 'calibration', 'portable',
                                    'rig calibration: shipped name (portable, lab) or YAML path',
                                    read_only=True),
            input_path=declare_str(self, 'input_path', '',
                                   'raw: RAW/DAT file; bag: rosbag2 folder', read_only=True),
            event_topic=declare_str(self, 'event_topic', '',
                                    'bag: EventPacket topic to replay; empty = the only one',
                                    read_only=True),
            scene=declare_str(self, 'scene', 'canopy', 'sim: scene name', read_only=True),
            scene_distance_m=declare_float(self, 'scene_distance_m', 0.8, 0.3, 1.5,
                                           'sim: scene distance from the camera [m]',
                                           read_only=True),
            seed=declare_int(self, 'seed', 0, 0, 2**31 - 1, 'sim: random seed', read_only=True),
            realtime=declare_bool(self, 'realtime', True,
                                  'pace replay to sensor / bag time (false = as fast as '
                                  'possible)', read_only=True),
            rate=declare_float(self, 'rate', 1.0, 0.01, 100.0, 'replay time factor',
                               read_only=True),
            loop=declare_bool(self, 'loop', False, 'replay: restart at the end',
                              read_only=True),
            restamp=declare_bool(self, 'restamp', False,
                                 'bag replay: stamp packets with the time they are published '
                                 '(a live-looking stream) instead of the recorded stamps',
                                 read_only=True),
            start_delay_s=declare_float(self, 'start_delay_s', 0.0, 0.0, 60.0,
                                        'raw / bag replay: wait this long before the first '
                                        'packet so subscribers can connect [s]',
                                        read_only=True),
            wait_for_subscribers=declare_int(self, 'wait_for_subscribers', 0, 0, 64,
                                             'raw / bag replay: start once this many '
                                             'subscribers of events are matched (at most '
                                             '60 s), then wait start_delay_s',
                                             read_only=True),
            packet_time_us=declare_int(self, 'packet_time_us', 1000, 50, 100000,
                                       'close a packet after this much sensor time [us]',
                                       read_only=True),
            max_packet_events=declare_int(self, 'max_packet_events', 200000, 1000, 5000000,
                                          'close a packet at this many events', read_only=True),
            queue_limit=declare_int(self, 'queue_limit', 2000, 10, 100000,
                                    'packets waiting to be published; beyond, the oldest is '
                                    'dropped and counted', read_only=True),
            frame_id=declare_str(self, 'frame_id', 'evspec_camera_optical_frame',
                                 'frame of the camera (REP 103 optical frame)', read_only=True),
            projector_mode=declare_str(self, 'projector_mode', 'scan',
                                       'start-up projector mode off/scan/flash (raw replay: '
                                       'the mode announced for the file)', read_only=True),
            band=declare_str(self, 'band', '', 'start-up projector band; empty = the first',
                             read_only=True),
        )
        if config.projector_mode not in MODE_BY_NAME:
            raise ValueError(f'parameter projector_mode={config.projector_mode!r}: expected '
                             f'one of {sorted(MODE_BY_NAME)}')
        if config.backend != 'sim' and not config.input_path:
            raise ValueError(f'parameter input_path is required with backend={backend}')
        for name, spec in BIAS_SPECS.items():
            declare_int(self, name, spec.default, spec.min_value, spec.max_value,
                        f'{spec.description} [Gen3.1 units]', read_only=spec.read_only)
        biases = {name: self.get_parameter(name).value for name in BIAS_SPECS}
        from evspec_driver.core.biases import rule_violations
        problems = rule_violations(biases)
        if problems:
            raise ValueError('bias parameters break the Gen3.1 rules: ' + '; '.join(problems))
        return config

    def _open_source(self):
        config = self.config
        if config.backend == 'raw':
            return RecordingSource(config.input_path, config.packet_time_us,
                                   config.max_packet_events)
        if config.backend == 'bag':
            return BagEventSource(config.input_path, config.event_topic or None,
                                  config.packet_time_us)
        from evspec_driver.core.sim_source import SimSource
        return SimSource(self.calibration, config.scene, config.scene_distance_m, config.seed,
                         config.packet_time_us, config.max_packet_events)

    def _initial_state(self):
        band = self._find_band(self.config.band) if self.config.band else \
            self.calibration.bands[0]
        mode = MODE_BY_NAME[self.config.projector_mode]
        state = RigSnapshot(effective_time_us=0, biases=dict(self.biases), projector_mode=mode,
                            band_name=band.name if mode else '',
                            wavelength_nm=band.wavelength_nm if mode else 0.0,
                            bandwidth_nm=band.bandwidth_nm if mode else 0.0,
                            power=band.power if mode else 0.0)
        if not self.replay:
            state = self.source.apply(state)
        return state

    def _find_band(self, name):
        try:
            return self.calibration.band(name)
        except KeyError as error:
            raise ValueError(str(error).strip('"')) from None

    # --- producer / publisher threads --------------------------------------------------

    def _produce(self):
        wanted = self.config.wait_for_subscribers if self.replay else 0
        deadline = time.monotonic() + WAIT_FOR_SUBSCRIBERS_S
        while wanted and not self._stop.is_set() and time.monotonic() < deadline and \
                self._events_pub.get_subscription_count() < wanted:
            time.sleep(0.05)
        if wanted and self._events_pub.get_subscription_count() < wanted:
            self.get_logger().warning(f'replay starts with '
                                      f'{self._events_pub.get_subscription_count()} of '
                                      f'{wanted} subscribers after {WAIT_FOR_SUBSCRIBERS_S:g} s')
        if self.replay and self.config.start_delay_s > 0:
            self._wait_until(time.monotonic() + self.config.start_delay_s)
        self.source_status = 'streaming'
        try:
            while not self._stop.is_set():
                wall_start = time.monotonic()
                for pace_us, item in self.source.items():
                    if self._stop.is_set():
                        return
                    due = wall_start + pace_us / 1e6 / self.config.rate
                    if self.config.realtime:
                        late_s = time.monotonic() - due
                        if late_s > MAX_LATE_S:  # cannot keep up: re-anchor, count it
                            wall_start += late_s
                            due += late_s
                            self.counters['pacing_resets'] += 1
                        self._wait_until(due)
                    self._enqueue((item, due))
                self.counters['loops'] += 1
                if not (self.replay and self.config.loop):
                    break
                self.source = self._open_source()
            self.source_status = 'finished'
        except Exception as error:  # a source failing mid-stream: report, keep what was sent
            self.source_status = 'error'
            self.source_error = f'{type(error).__name__}: {error}'
            self.get_logger().error(f'source stopped: {self.source_error}')

    def _wait_until(self, due):
        while not self._stop.is_set():
            remaining = due - time.monotonic()
            if remaining <= 0:
                return
            self._stop.wait(min(remaining, 0.05))

    def _enqueue(self, item):
        """Queue ``(item, due)``; when full, drop the oldest *packet* (never a state change)."""
        with self._queue_ready:
            if len(self._queue) >= self.config.queue_limit:
                for index, (queued, _) in enumerate(self._queue):
                    if not isinstance(queued, RigSnapshot):
                        del self._queue[index]
                        self.counters['dropped_packets'] += 1
                        break
            self._queue.append(item)
            self._queue_ready.notify()

    def _publish_loop(self):
        while not self._stop.is_set():
            with self._queue_ready:
                while not self._queue and not self._stop.is_set():
                    self._queue_ready.wait(0.1)
                if self._stop.is_set():
                    return
                item, due = self._queue.popleft()
            try:
                self._publish_item(item)
                if self.config.realtime and not isinstance(item, RigSnapshot):
                    self.delays_ms.append((time.monotonic() - due) * 1e3)
            except Exception as error:  # context shut down under us at exit
                if not self._stop.is_set():
                    self.get_logger().error(f'publish failed: {error}')
                return

    def _publish_item(self, item):
        if isinstance(item, RigSnapshot):
            self.state = item
            self._publish_state(item)
            return
        stamp = self.get_clock().now().to_msg()
        if isinstance(item, BagPacket):
            chunk = item.chunk
            if item.stamp_ns and not self.config.restamp:
                stamp.sec, stamp.nanosec = divmod(item.stamp_ns, 1_000_000_000)
        else:
            chunk = item
        msg = EventPacket(height=self.source.height or 0, width=self.source.width or 0,
                          seq=self._seq, time_base=0, encoding='evt3', is_bigendian=False)
        msg.header.stamp = stamp
        msg.header.frame_id = self.config.frame_id
        set_packet_bytes(msg, chunk.payload)
        self._events_pub.publish(msg)
        self._seq += 1
        self.counters['packets'] += 1
        self.counters['events'] += chunk.event_count
        self.counters['bytes'] += len(chunk.payload)
        if chunk.last_time_us >= 0:
            self.sensor_time_us = chunk.last_time_us

    def _publish_state(self, snapshot):
        self._state_pub.publish(rig_state_msg(snapshot, self.get_clock().now().to_msg(),
                                              self.config.frame_id))

    def _publish_camera_infos(self):
        stamp = self.get_clock().now().to_msg()
        self._camera_info_pub.publish(camera_info_msg(
            camera_info_fields(self.calibration, 'camera'), stamp, self.config.frame_id))
        self._projector_info_pub.publish(camera_info_msg(
            camera_info_fields(self.calibration, 'projector'), stamp))

    # --- biases and projector ----------------------------------------------------------

    def _replay_refusal(self, what):
        return (f'{what} refused: backend {self.config.backend!r} replays a recording and '
                'cannot change the past')

    def _validate_parameters(self, parameters):
        candidate = dict(self.biases)
        for parameter in parameters:
            if parameter.name not in BIAS_SPECS:
                continue
            if self.replay:
                return SetParametersResult(successful=False,
                                           reason=self._replay_refusal(parameter.name))
            try:
                candidate = apply_bias(candidate, parameter.name, parameter.value)
            except BiasError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters):
        changes = {p.name: int(p.value) for p in parameters if p.name in BIAS_SPECS}
        if not changes or self.replay:
            return
        self.biases.update(changes)
        self._change_state(biases=changes)

    def _change_state(self, **changes):
        """Apply a rig change through the sim source; return the new effective time [µs]."""
        self.state = self.source.apply(self.state.with_changes(**changes))
        self._publish_state(self.state)
        return self.state.effective_time_us

    def _on_set_bias(self, request, response):
        response.applied_value = int(self.biases.get(request.name, 0))
        codes = {BiasError.UNKNOWN_BIAS: SetBias.Response.UNKNOWN_BIAS,
                 BiasError.OUT_OF_RANGE: SetBias.Response.OUT_OF_RANGE,
                 BiasError.RULE_VIOLATION: SetBias.Response.RULE_VIOLATION,
                 BiasError.READ_ONLY: SetBias.Response.READ_ONLY}
        try:
            apply_bias(self.biases, request.name, request.value)
        except BiasError as error:
            response.success, response.error_code = False, codes[error.code]
            response.message = str(error)
            return response
        if self.replay:
            response.success, response.error_code = False, SetBias.Response.BUSY
            response.message = self._replay_refusal(f'set_bias {request.name}')
            return response
        result = self.set_parameters([Parameter(request.name, Parameter.Type.INTEGER,
                                                int(request.value))])[0]
        if not result.successful:
            response.success, response.error_code = False, SetBias.Response.RULE_VIOLATION
            response.message = result.reason
            return response
        response.success, response.error_code = True, SetBias.Response.OK
        response.applied_value = int(self.biases[request.name])
        response.effective_time_us = int(self.state.effective_time_us)
        response.message = (f'{request.name} = {response.applied_value} from sensor time '
                            f'{response.effective_time_us} us')
        return response

    def _on_get_biases(self, request, response):
        names = list(BIAS_SPECS)
        response.names = names
        response.values = [int(self.state.biases.get(n, self.biases[n])) for n in names]
        response.min_values = [BIAS_SPECS[n].min_value for n in names]
        response.max_values = [BIAS_SPECS[n].max_value for n in names]
        response.read_only = [bool(BIAS_SPECS[n].read_only or self.replay) for n in names]
        response.effective_time_us = int(self.state.effective_time_us)
        return response

    def _on_set_projector(self, request, response):
        response.success, response.effective_time_us = False, 0
        if self.replay:
            response.error_code = SetProjector.Response.BUSY
            response.message = self._replay_refusal('set_projector')
            return response
        mode_names = {SetProjector.Request.MODE_OFF: 'OFF', SetProjector.Request.MODE_SCAN: 'SCAN',
                      SetProjector.Request.MODE_FLASH: 'FLASH'}
        if request.mode not in mode_names or \
                mode_names[request.mode] not in self.calibration.projector_modes:
            response.error_code = SetProjector.Response.UNSUPPORTED_MODE
            response.message = (f'mode {mode_names.get(request.mode, request.mode)} not '
                                f'supported by rig {self.calibration.name!r} (supports '
                                f'{", ".join(self.calibration.projector_modes)})')
            return response
        if not 0.0 <= request.power <= 1.0:
            response.error_code = SetProjector.Response.OUT_OF_RANGE
            response.message = f'power {request.power} outside [0, 1]'
            return response
        band = self._band_for_request(request)
        if band is None:
            response.error_code = SetProjector.Response.UNKNOWN_BAND
            wanted = request.band_name or f'{request.wavelength_nm:g} nm'
            response.message = (f'rig {self.calibration.name!r} has no band {wanted!r} '
                                f'(bands: ' + ', '.join(
                                    f'{b.name} {b.wavelength_nm:g} nm'
                                    for b in self.calibration.bands) + ')')
            return response
        off = request.mode == SetProjector.Request.MODE_OFF
        response.effective_time_us = self._change_state(
            projector_mode=int(request.mode), band_name='' if off else band.name,
            wavelength_nm=0.0 if off else band.wavelength_nm,
            bandwidth_nm=0.0 if off else band.bandwidth_nm,
            power=0.0 if off else float(request.power))
        response.success, response.error_code = True, SetProjector.Response.OK
        response.message = (f'projector {mode_names[request.mode]} '
                            f'{"" if off else band.name} from sensor time '
                            f'{response.effective_time_us} us')
        return response

    def _band_for_request(self, request):
        if request.band_name:
            try:
                return self.calibration.band(request.band_name)
            except KeyError:
                return None
        if request.wavelength_nm <= 0:
            current = self.state.band_name or self.calibration.bands[0].name
            return self.calibration.band(current)
        nearest = min(self.calibration.bands,
                      key=lambda b: abs(b.wavelength_nm - request.wavelength_nm))
        tolerance = max(nearest.bandwidth_nm, 5.0)
        return nearest if abs(nearest.wavelength_nm - request.wavelength_nm) <= tolerance \
            else None

    # --- diagnostics and shutdown ------------------------------------------------------

    def _publish_diagnostics(self):
        now = time.monotonic()
        then, packets_then, events_then = self._rate_window
        span = max(now - then, 1e-6)
        packets, events = self.counters['packets'], self.counters['events']
        self._rate_window = (now, packets, events)
        with self._lock:
            backlog = len(self._queue)
        level = DiagnosticStatus.OK
        if self.source_status == 'error':
            level = DiagnosticStatus.ERROR
        elif self.counters['dropped_packets'] or backlog > self.config.queue_limit // 2:
            level = DiagnosticStatus.WARN
        values = {
            'backend': self.config.backend,
            'source': self.config.input_path or self.config.scene,
            'source_status': self.source_status, 'source_error': self.source_error,
            'event_rate_ev_s': round((events - events_then) / span),
            'packet_rate_hz': round((packets - packets_then) / span, 1),
            'published_packets': packets, 'published_events': events,
            'dropped_packets': self.counters['dropped_packets'], 'backlog_packets': backlog,
            'loops': self.counters['loops'], 'sensor_time_us': self.sensor_time_us,
            'pacing_resets': self.counters['pacing_resets'],
            'projector_mode': PROJECTOR_MODE_NAMES.get(self.state.projector_mode, '?'),
        }
        if self.delays_ms:
            delays = sorted(self.delays_ms)
            values['delay_median_ms'] = round(delays[len(delays) // 2], 2)
            values['delay_p95_ms'] = round(delays[int(len(delays) * 0.95)], 2)
        stats = getattr(self.source, 'stats', None)
        if stats is not None:
            values.update({f'decoder_{k}': v for k, v in stats.as_dict().items()})
        message = {'streaming': 'streaming', 'finished': 'source finished',
                   'starting': 'starting'}.get(self.source_status, self.source_error)
        self._diagnostics_pub.publish(diagnostic_array(self, 'backend', level, message, values))

    def destroy_node(self):
        self._stop.set()
        if hasattr(self.source, 'close'):
            self.source.close()
        with self._queue_ready:
            self._queue_ready.notify_all()
        for thread in (self._producer, self._publisher):
            if thread.is_alive():
                thread.join(2.0)
        return super().destroy_node()


def main(args=None):
    """Entry point of ``ros2 run evspec_driver driver_node``."""
    return run_node(DriverNode, args, program='driver_node')
