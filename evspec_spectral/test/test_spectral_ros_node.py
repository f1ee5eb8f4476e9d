"""spectral_node in-process: goal → feedback → cube, cancel, busy, bad goals, driver faults.

The happy path and cancel run against the real driver_node (virtual rig, ``plane`` scene);
the fault cases against a small fake driver whose services can stay silent, refuse a value
or run without events, so each failure is exactly the one under test.
"""

import itertools
import os
import threading
import time
import uuid

import numpy as np
import pytest
from rclpy.action import ActionClient
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from evspec_driver.conversions import rig_state_msg, set_packet_bytes
from evspec_driver.core.biases import DEFAULT_BIASES, BiasError, apply_bias
from evspec_driver.core.event_sources import PROJECTOR_FLASH, PROJECTOR_SCAN, RigSnapshot
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.evt3 import Evt3Encoder
from evspec_driver.ros_utils import events_qos, latched_qos
from evspec_msgs.action import SpectralSweep
from evspec_msgs.msg import EventPacket, MultispectralCube, RigState
from evspec_msgs.srv import SetBias, SetProjector
from sensor_msgs.msg import Image

FRAME_US = 16667
Result = SpectralSweep.Result
_NAMESPACES = itertools.count()


def _namespace():
    """Return a namespace of this test alone: concurrent test runs may share a domain."""
    return f'/spectral_test_{os.getpid()}_{next(_NAMESPACES)}_{uuid.uuid4().hex[:6]}'


@pytest.fixture
def mt_ros(ros):
    """Give the ``ros`` context a namespace of its own; nodes under test spin alone.

    Each node under test gets an executor and thread of its own (:func:`_alone`), as it
    would in its own process: a driver callback waiting for its simulator, or a fake's
    hanging request, then delays nobody else, and a 1 kHz packet stream is not throttled
    by the test's spin loop. The test's client stays on ``ros.executor``.
    """
    ros.namespace = _namespace()
    ros.cleanups = []
    yield ros
    for cleanup in reversed(ros.cleanups):
        cleanup()


def _alone(ros, node):
    """Spin ``node`` in its own SingleThreadedExecutor thread until the test ends."""
    executor = SingleThreadedExecutor(context=ros.context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()

    def stop():
        executor.shutdown(timeout_sec=1.0)
        thread.join(2.0)
        node.destroy_node()

    ros.cleanups.append(stop)
    return node


class Client:
    """Action client + cube / rgb subscribers on a node of the test."""

    def __init__(self, ros):
        self.ros = ros
        self.node = ros.add(Node('spectral_test_client', context=ros.context,
                                 namespace=ros.namespace))
        self.action = ActionClient(self.node, SpectralSweep, 'sweep')
        self.cubes, self.images, self.feedback = [], [], []
        self.node.create_subscription(MultispectralCube, 'spectral/cube', self.cubes.append, 5)
        self.node.create_subscription(Image, 'spectral/rgb', self.images.append, 5)
        assert ros.spin_until(self.action.server_is_ready, 10.0), 'no sweep action server'

    def send(self, **fields):
        goal = SpectralSweep.Goal(**{**dict(bands=[], sweep_bias='bias_pr', start=1800,
                                            stop=975, steps=2, flashes_per_step=1,
                                            method=0), **fields})
        future = self.action.send_goal_async(
            goal, feedback_callback=lambda msg: self.feedback.append(msg.feedback))
        return self.ros.wait_for_future(future, 5.0)

    def run(self, timeout_s=30.0, **fields):
        handle = self.send(**fields)
        assert handle.accepted
        return self.ros.wait_for_future(handle.get_result_async(), timeout_s).result


class FakeDriver(Node):
    """driver_node's services and topics with scripted faults and a 60 Hz flash stream.

    ``silent``: (name, value) set_bias requests never answered; ``refuse``: (name, value)
    answered RULE_VIOLATION; ``busy``: every set_bias answered BUSY; ``stream``: publish a
    flash (trigger + ON events of 16 pixels) every 16.667 ms of its sensor clock.
    """

    def __init__(self, context, namespace, silent=(), refuse=(), busy=False, stream=True):
        super().__init__('fake_driver', context=context, namespace=namespace)
        self.silent, self.refuse, self.busy, self.stream = set(silent), set(refuse), busy, stream
        self.biases = dict(DEFAULT_BIASES)
        self.mode, self.band, self.power = PROJECTOR_SCAN, 'R', 1.0
        self.requests = []
        self.frame = 0
        self._never = []
        self.state_pub = self.create_publisher(RigState, 'rig_state', latched_qos(16))
        self.events_pub = self.create_publisher(EventPacket, 'events', events_qos(100))
        group = ReentrantCallbackGroup()     # a hanging request must not block the others
        self.create_service(SetBias, 'set_bias', self._set_bias, callback_group=group)
        self.create_service(SetProjector, 'set_projector', self._set_projector,
                            callback_group=group)
        self.create_timer(FRAME_US * 1e-6, self._tick)
        self._publish_state()

    def _effective(self):
        return (self.frame + 1) * FRAME_US

    def _publish_state(self):
        snapshot = RigSnapshot(effective_time_us=self._effective(), biases=dict(self.biases),
                               projector_mode=self.mode, band_name=self.band,
                               power=self.power)
        self.state_pub.publish(rig_state_msg(snapshot, self.get_clock().now().to_msg(),
                                             'evspec_camera_optical_frame'))

    async def _set_bias(self, request, response):
        self.requests.append(('set_bias', request.name, request.value))
        if (request.name, request.value) in self.silent:
            never = Future()
            self._never.append(never)
            await never                      # the driver hangs on this request
        if self.busy:
            response.success, response.error_code = False, SetBias.Response.BUSY
            response.message = 'a replay cannot change the past'
            return response
        if (request.name, request.value) in self.refuse:
            response.success, response.error_code = False, SetBias.Response.RULE_VIOLATION
            response.message = f'{request.name}={request.value} breaks a scripted rule'
            return response
        try:
            self.biases = apply_bias(self.biases, request.name, request.value)
        except BiasError as error:
            response.success, response.message = False, str(error)
            response.error_code = SetBias.Response.OUT_OF_RANGE
            return response
        response.success, response.error_code = True, SetBias.Response.OK
        response.applied_value = request.value
        response.effective_time_us = self._effective()
        self._publish_state()
        return response

    def _set_projector(self, request, response):
        self.requests.append(('set_projector', request.mode, request.band_name))
        self.mode, self.power = int(request.mode), float(request.power)
        self.band = request.band_name or self.band
        response.success, response.error_code = True, SetProjector.Response.OK
        response.effective_time_us = self._effective()
        self._publish_state()
        return response

    def _tick(self):
        t0 = self.frame * FRAME_US
        self.frame += 1
        if not self.stream:
            return
        triggers = np.zeros(1 if self.mode == PROJECTOR_FLASH else 0, TRIGGER_DTYPE)
        triggers['t'], triggers['p'] = t0, 1
        events = np.zeros(16, EVENT_DTYPE)
        events['t'], events['x'], events['y'], events['p'] = t0 + 1000, np.arange(16), 5, 1
        msg = EventPacket(height=480, width=640, encoding='evt3', seq=self.frame)
        msg.header.frame_id = 'evspec_camera_optical_frame'
        # a fresh encoder per packet: every packet restates time and row (self-contained)
        set_packet_bytes(msg, Evt3Encoder(width=640, height=480).encode(events, triggers))
        self.events_pub.publish(msg)

    def destroy_node(self):
        for never in self._never:
            never.set_result(None)
        return super().destroy_node()


def _spectral(ros, **params):
    from evspec_spectral.spectral_node import SpectralNode
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return _alone(ros, SpectralNode(context=ros.context, namespace=ros.namespace,
                                    parameter_overrides=overrides))


def _restored(fake):
    return fake.biases == DEFAULT_BIASES and fake.mode == PROJECTOR_SCAN


# --- against the real driver (virtual rig) -----------------------------------------------

@pytest.fixture
def live(mt_ros):
    from evspec_driver.driver_node import DriverNode
    ros = mt_ros
    driver = _alone(ros, DriverNode(
        context=ros.context, namespace=ros.namespace,
        parameter_overrides=[Parameter('scene', value='plane'),
                             Parameter('scene_distance_m', value=0.6)]))
    # the virtual rig may lag real time on loaded cores, and driver_node's set_bias waits
    # for the frame being simulated: generous timeouts here (the faults have their own tests)
    spectral = _spectral(ros, driver_timeout_s=10.0, step_timeout_s=15.0)
    client = Client(ros)
    assert ros.spin_until(lambda: spectral.rig_state is not None, 5.0)
    return driver, spectral, client


def test_sweep_gives_feedback_cube_and_rgb_and_restores_the_rig(live):
    driver, spectral, client = live
    result = client.run(steps=2, flashes_per_step=1)
    assert result.error_code == Result.OK, result.message
    assert [(f.band_index, f.step) for f in client.feedback] == \
        [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert client.feedback[-1].fraction_done == pytest.approx(1.0)
    assert client.ros.spin_until(lambda: client.cubes and client.images, 5.0)
    cube, image = client.cubes[-1], client.images[-1]
    assert list(cube.band_names) == ['R', 'G', 'B'] and (cube.height, cube.width) == (480, 640)
    assert cube.sweep_bias == 'bias_pr' and cube.method == 0 and cube.reference == 'band_max'
    values = np.frombuffer(cube.reflectance, np.float32).reshape(3, 480, 640)
    assert np.isfinite(values).mean() > 0.9 and cube.capture_duration_s > 0
    assert spectral.counters['lost_packets'] == 0
    assert (image.encoding, image.width, image.height) == ('rgb8', 640, 480)
    assert result.cube_stamp == cube.header.stamp
    assert driver.biases == DEFAULT_BIASES and driver.state.projector_mode == PROJECTOR_SCAN


# --- against the fake driver ---------------------------------------------------------------

def _fake_setup(ros, **fake_kw):
    fake = _alone(ros, FakeDriver(ros.context, ros.namespace, **fake_kw))
    spectral = _spectral(ros, driver_timeout_s=1.0, step_timeout_s=1.0)
    client = Client(ros)
    assert ros.spin_until(lambda: spectral.rig_state is not None, 5.0)
    return fake, spectral, client


@pytest.mark.parametrize('fields, words', [
    (dict(bands=['R', 'UV']), "unknown band(s) 'UV'"),
    (dict(sweep_bias='bias_refr'), "sweep_bias 'bias_refr' is not sweepable"),
    (dict(start=2000), 'start = 2000 outside the bias_pr range [975, 1800]'),
    (dict(steps=0), 'steps is 0'),
])
def test_bad_goals_abort_with_invalid_goal_and_touch_nothing(mt_ros, fields, words):
    fake, _, client = _fake_setup(mt_ros)
    result = client.run(**fields)
    assert result.error_code == Result.INVALID_GOAL and words in result.message
    assert fake.requests == []


def test_a_silent_driver_times_out_and_the_rig_is_restored(mt_ros):
    fake, _, client = _fake_setup(mt_ros, silent={('bias_pr', 1800)})
    result = client.run()
    assert result.error_code == Result.DRIVER_TIMEOUT
    assert 'did not answer set_bias bias_pr=1800 within 1.0 s' in result.message
    assert 'rig restored' in result.message and _restored(fake)
    assert ('set_bias', 'bias_pr', 1250) in fake.requests      # the touched bias, reset


def test_a_bias_refused_mid_sweep_aborts_and_restores(mt_ros):
    fake, _, client = _fake_setup(mt_ros, refuse={('bias_pr', 975)})
    result = client.run(steps=2)
    assert result.error_code == Result.BIAS_REFUSED
    assert 'set_bias bias_pr=975 refused: bias_pr=975 breaks a scripted rule' in result.message
    assert len(client.feedback) == 1 and _restored(fake)


def test_a_busy_driver_gives_busy(mt_ros):
    fake, _, client = _fake_setup(mt_ros, busy=True)
    result = client.run()
    assert result.error_code == Result.BUSY and 'cannot change the past' in result.message


def test_missing_events_give_no_events_and_restore(mt_ros):
    fake, _, client = _fake_setup(mt_ros, stream=False)
    result = client.run()
    assert result.error_code == Result.NO_EVENTS
    assert "band 'R' step 0 (bias_pr = 1800): 0 of 1 flashes in 1.0 s" in result.message
    assert _restored(fake) and not client.cubes


def test_fake_stream_sweep_completes(mt_ros):
    fake, spectral, client = _fake_setup(mt_ros)
    result = client.run(bands=['G'], steps=3, flashes_per_step=2)
    assert result.error_code == Result.OK, result.message
    assert client.ros.spin_until(lambda: client.cubes, 5.0)
    cube = client.cubes[-1]
    assert list(cube.band_names) == ['G'] and not client.images   # no RGB from one band
    values = np.frombuffer(cube.reflectance, np.float32).reshape(480, 640)
    assert np.isfinite(values[5, :16]).all() and np.isnan(values[0, 0])
    assert _restored(fake)


def test_second_goal_is_rejected_and_cancel_stops_at_once_and_restores(mt_ros):
    # against the fake: the real driver's services block on its simulator (other nodes of
    # this process then wait for executor threads), which is not the latency under test
    fake, spectral, client = _fake_setup(mt_ros)
    handle = client.send(steps=20, flashes_per_step=1)
    assert handle.accepted
    assert client.ros.spin_until(lambda: client.feedback, 10.0), 'no feedback'
    assert not client.send(steps=2).accepted                     # busy: rejected
    t0 = time.monotonic()
    cancel = client.ros.wait_for_future(handle.cancel_goal_async(), 5.0)
    latency = time.monotonic() - t0
    assert len(cancel.goals_canceling) == 1
    assert latency < 0.1, f'cancel took {latency:.3f} s'
    assert spectral.run is None or spectral.run.phase in ('restoring', 'finished')
    steps_sent = len(fake.requests)
    result = client.ros.wait_for_future(handle.get_result_async(), 10.0)
    assert result.result.error_code == Result.CANCELED and 'restored' in result.result.message
    assert all(r[0] == 'set_projector' or r[2] in (384, 1477, 1250)
               for r in fake.requests[steps_sent:])                # only restores after it
    client.ros.spin_for(0.3)
    assert not client.cubes and _restored(fake)                  # no cube for a partial sweep
