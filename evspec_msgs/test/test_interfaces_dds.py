"""Every evspec interface crosses real DDS between two in-process nodes, intact."""

import time

import numpy as np
import pytest
from rclpy.action import ActionClient, ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from evspec_driver.conversions import packet_words, set_packet_bytes
from evspec_msgs.action import SpectralSweep
from evspec_msgs.msg import EventPacket, MultispectralCube, RigState
from evspec_msgs.srv import GetBiases, SetBias, SetProjector

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def field_values(msg):
    """All fields of a message as plain python values (arrays as lists) for comparison."""
    values = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, 'get_fields_and_field_types'):
            value = field_values(value)
        elif isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
            value = list(value)
        values[name] = value
    return values


def sample_event_packet():
    msg = EventPacket(height=480, width=640, seq=7, time_base=0,
                      encoding=EventPacket.ENCODING_EVT3, is_bigendian=False)
    msg.header.frame_id = 'evspec_camera_optical_frame'
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    set_packet_bytes(msg, np.arange(64, dtype='<u2'))
    return msg


def sample_rig_state():
    msg = RigState(effective_time_us=2**40 + 5, bias_names=['bias_diff_on', 'bias_fo'],
                   bias_values=[400, 1500], projector_mode=RigState.PROJECTOR_FLASH,
                   band_name='red', wavelength_nm=638.0, bandwidth_nm=2.0, power=0.75,
                   sweep_id=3, sweep_step=11, sweep_band_index=0)
    msg.header.frame_id = 'evspec_camera_optical_frame'
    return msg


def sample_cube():
    cube = np.linspace(0, 1, 2 * 3 * 4, dtype=np.float32)
    cube[5] = np.nan
    msg = MultispectralCube(height=3, width=4, band_names=['red', 'green'],
                            wavelengths_nm=[638.0, 520.0], bandwidths_nm=[2.0, 2.0],
                            reflectance=cube.tolist(), method=MultispectralCube.METHOD_ADAPTIVE,
                            sweep_bias='bias_pr', capture_duration_s=1.5, reference='panel_99')
    return msg


@pytest.mark.parametrize('msg_type, make', [
    (EventPacket, sample_event_packet),
    (RigState, sample_rig_state),
    (MultispectralCube, sample_cube),
])
def test_message_round_trip(ros, msg_type, make):
    sender = ros.add(Node('sender', context=ros.context))
    receiver = ros.add(Node('receiver', context=ros.context))
    received = []
    receiver.create_subscription(msg_type, 'topic', received.append, RELIABLE)
    publisher = sender.create_publisher(msg_type, 'topic', RELIABLE)
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0, 10.0)
    sent = make()
    publisher.publish(sent)
    assert ros.spin_until(lambda: received, 10.0), 'nothing received'
    expected, got = field_values(sent), field_values(received[0])
    if msg_type is MultispectralCube:  # NaN != NaN: compare the NaN mask separately
        assert np.array_equal(np.isnan(expected.pop('reflectance')),
                              np.isnan(np.asarray(got.pop('reflectance'))))
    assert got == expected


def test_service_error_code_comes_back_intact(ros):
    server = ros.add(Node('server', context=ros.context))
    client_node = ros.add(Node('client', context=ros.context))

    def refuse(request, response):
        response.success = False
        response.error_code = SetBias.Response.OUT_OF_RANGE
        response.applied_value = 384
        response.effective_time_us = 0
        response.message = f'{request.name} = {request.value} outside [374, 1800]'
        return response

    server.create_service(SetBias, 'set_bias', refuse)
    client = client_node.create_client(SetBias, 'set_bias')
    assert ros.spin_until(client.service_is_ready, 10.0)
    response = ros.wait_for_future(client.call_async(SetBias.Request(name='bias_diff_on',
                                                                     value=99)), 10.0)
    assert (response.success, response.error_code, response.applied_value) == \
        (False, SetBias.Response.OUT_OF_RANGE, 384)
    assert response.message == 'bias_diff_on = 99 outside [374, 1800]'


def test_get_biases_and_set_projector_services(ros):
    server = ros.add(Node('server', context=ros.context))
    client_node = ros.add(Node('client', context=ros.context))

    def biases(request, response):
        response.names, response.values = ['bias_diff', 'bias_fo'], [299, 1477]
        response.min_values, response.max_values = [299, 1250], [299, 1800]
        response.read_only, response.effective_time_us = [True, False], 123
        return response

    def projector(request, response):
        response.success = request.band_name == 'red'
        response.error_code = SetProjector.Response.OK if response.success else \
            SetProjector.Response.UNKNOWN_BAND
        response.message = '' if response.success else f'no band {request.band_name!r}'
        return response

    server.create_service(GetBiases, 'get_biases', biases)
    server.create_service(SetProjector, 'set_projector', projector)
    get_client = client_node.create_client(GetBiases, 'get_biases')
    projector_client = client_node.create_client(SetProjector, 'set_projector')
    assert ros.spin_until(lambda: get_client.service_is_ready() and
                          projector_client.service_is_ready(), 10.0)
    got = ros.wait_for_future(get_client.call_async(GetBiases.Request()), 10.0)
    assert (list(got.names), list(got.values), list(got.read_only)) == \
        (['bias_diff', 'bias_fo'], [299, 1477], [True, False])
    refused = ros.wait_for_future(projector_client.call_async(SetProjector.Request(
        mode=SetProjector.Request.MODE_FLASH, band_name='uv', power=1.0)), 10.0)
    assert (refused.success, refused.error_code, refused.message) == \
        (False, SetProjector.Response.UNKNOWN_BAND, "no band 'uv'")


def _sweep_server(node, steps_done, cancel_seen):
    def execute(goal_handle):
        goal = goal_handle.request
        for step in range(goal.steps):
            if goal_handle.is_cancel_requested:
                cancel_seen.append(step)
                goal_handle.canceled()
                return SpectralSweep.Result(error_code=SpectralSweep.Result.CANCELED,
                                            message=f'cancelled at step {step}')
            feedback = SpectralSweep.Feedback(band_index=0, step=step,
                                              fraction_done=(step + 1) / goal.steps,
                                              elapsed_s=0.01 * step)
            goal_handle.publish_feedback(feedback)
            steps_done.append(step)
            time.sleep(0.02)
        goal_handle.succeed()
        result = SpectralSweep.Result(error_code=SpectralSweep.Result.OK, message='done')
        result.cube_stamp.sec = 42
        return result

    return ActionServer(node, SpectralSweep, 'sweep', execute_callback=execute,
                        goal_callback=lambda goal: GoalResponse.ACCEPT,
                        cancel_callback=lambda handle: CancelResponse.ACCEPT,
                        callback_group=ReentrantCallbackGroup())


def _sweep_goal(steps):
    return SpectralSweep.Goal(bands=['red', 'green', 'blue'], sweep_bias='bias_diff_on',
                              start=400, stop=1200, steps=steps, flashes_per_step=3,
                              method=SpectralSweep.Goal.METHOD_THRESHOLD)


def test_action_goal_feedback_result(ros):
    from rclpy.executors import MultiThreadedExecutor
    server_node = ros.add(Node('server', context=ros.context))
    client_node = ros.add(Node('client', context=ros.context))
    ros.executor = MultiThreadedExecutor(num_threads=2, context=ros.context)
    ros.executor.add_node(server_node)
    ros.executor.add_node(client_node)
    steps_done, cancel_seen, feedback = [], [], []
    server = _sweep_server(server_node, steps_done, cancel_seen)
    client = ActionClient(client_node, SpectralSweep, 'sweep')
    assert ros.spin_until(client.server_is_ready, 10.0)
    goal_handle = ros.wait_for_future(client.send_goal_async(
        _sweep_goal(5), feedback_callback=lambda msg: feedback.append(msg.feedback)), 10.0)
    assert goal_handle.accepted
    result = ros.wait_for_future(goal_handle.get_result_async(), 10.0).result
    assert (result.error_code, result.message, result.cube_stamp.sec) == \
        (SpectralSweep.Result.OK, 'done', 42)
    assert ros.spin_until(lambda: len(feedback) == 5, 5.0)
    assert [f.step for f in feedback] == [0, 1, 2, 3, 4]
    assert feedback[-1].fraction_done == pytest.approx(1.0)
    server.destroy()
    client.destroy()


def test_action_cancel_is_accepted(ros):
    from rclpy.executors import MultiThreadedExecutor
    server_node = ros.add(Node('server', context=ros.context))
    client_node = ros.add(Node('client', context=ros.context))
    ros.executor = MultiThreadedExecutor(num_threads=2, context=ros.context)
    ros.executor.add_node(server_node)
    ros.executor.add_node(client_node)
    steps_done, cancel_seen = [], []
    server = _sweep_server(server_node, steps_done, cancel_seen)
    client = ActionClient(client_node, SpectralSweep, 'sweep')
    assert ros.spin_until(client.server_is_ready, 10.0)
    goal_handle = ros.wait_for_future(client.send_goal_async(_sweep_goal(500)), 10.0)
    assert ros.spin_until(lambda: len(steps_done) >= 2, 10.0)
    cancel = ros.wait_for_future(goal_handle.cancel_goal_async(), 10.0)
    assert len(cancel.goals_canceling) == 1
    result = ros.wait_for_future(goal_handle.get_result_async(), 10.0).result
    assert result.error_code == SpectralSweep.Result.CANCELED
    assert cancel_seen and len(steps_done) < 500
    server.destroy()
    client.destroy()


def test_ten_megabyte_event_packet_crosses_a_topic_and_is_viewed_without_copy(ros):
    from evspec_driver.ros_utils import events_qos
    sender = ros.add(Node('sender', context=ros.context))
    receiver = ros.add(Node('receiver', context=ros.context))
    received = []
    # Keep-last 1 best effort, as the real events stream (large samples need no history).
    receiver.create_subscription(EventPacket, 'events', received.append, events_qos(1))
    publisher = sender.create_publisher(EventPacket, 'events', events_qos(1))
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0, 10.0)
    words = np.random.default_rng(0).integers(0, 2**16, size=5_500_000, dtype=np.uint16)
    msg = EventPacket(height=480, width=640, seq=1, encoding='evt3')
    set_packet_bytes(msg, words)
    assert len(msg.events) == words.nbytes >= 10 * 2**20
    deadline = time.monotonic() + 20.0
    while not received and time.monotonic() < deadline:  # best effort: resend until it lands
        publisher.publish(msg)
        ros.spin_until(lambda: received, 2.0)
    assert received, 'the 11 MB packet never arrived'
    got = received[0]
    view = packet_words(got)
    assert np.array_equal(view, words)
    got.events[0] = 0xAB  # a write through the message shows in the view: no copy was made
    got.events[1] = 0x00
    assert view[0] == 0x00AB and np.shares_memory(view, np.frombuffer(got.events, np.uint8))
