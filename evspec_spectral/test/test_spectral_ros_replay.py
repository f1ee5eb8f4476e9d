"""Replay: a recorded sweep (rig_state + EVT 3.0 events, no service calls) becomes a cube."""

import uuid

import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter

from evspec_driver.conversions import rig_state_msg, set_packet_bytes
from evspec_driver.core import calibration as cal
from evspec_driver.core import scenes
from evspec_driver.core.event_sources import PROJECTOR_FLASH, PROJECTOR_SCAN, RigSnapshot
from evspec_driver.core.virtual_rig import VirtualRig
from evspec_driver.ros_utils import events_qos, rig_state_qos
from evspec_msgs.msg import EventPacket, MultispectralCube, RigState
from evspec_spectral.core import evaluation, program, rig_runner
from evspec_spectral.core.assembly import SweepAssembler
from evspec_spectral.core.replay import ReplaySweepTracker

ROI = (300, 220, 40, 30)
MODES = {'OFF': 0, 'SCAN': PROJECTOR_SCAN, 'FLASH': PROJECTOR_FLASH}


def record_sweep(steps=4, flashes=1):
    """Run a bias_pr sweep on the virtual rig as the driver would: [(snapshot, [frames])]."""
    calib = cal.load_calibration('portable')
    rig = VirtualRig(scenes.make_scene('plane', distance_m=0.6), calib, seed=4, roi=ROI)
    goal = evaluation.make_goal(calib, 'bias_pr', steps, flashes, 0, rig.biases)
    asm = SweepAssembler(rig.width, rig.height, 16667)
    prog = program.SweepProgram(goal, asm, rig.biases)
    segments = []

    def change(action):
        rig_runner._apply(rig, action, None)
        state = rig._state_at(rig.time_us + 1)
        biases, projector = state
        snapshot = RigSnapshot(effective_time_us=rig.time_us, biases=dict(biases),
                               projector_mode=MODES[projector.mode],
                               band_name=projector.band or '', power=float(projector.power))
        segments.append((snapshot, []))

    for action in prog.actions():
        if isinstance(action, program.Collect):
            segments[-1][1].extend(rig.frame() for _ in range(action.flashes))
        else:
            change(action)
    change(program.SetProjector('SCAN', None, 1.0))
    segments[-1][1].extend(rig.frame() for _ in range(2))
    return goal, segments


def test_tracker_rebuilds_the_goal_from_states_alone():
    goal, segments = record_sweep()
    tracker = ReplaySweepTracker(640, 480, 16667)
    for snapshot, frames in segments:
        tracker.on_state(snapshot)
        for frame in frames:
            tracker.add(frame.events, frame.triggers)
    done = tracker.ready()
    assert len(done) == 1
    replayed, merged = done[0].goal()
    assert replayed.bands == ('R', 'G', 'B') and replayed.sweep_bias == 'bias_pr'
    assert sorted(replayed.levels) == sorted(goal.levels)
    assert all(s.flashes == 1 for s in merged.steps.values())


def _replay(ros, segments, states_first=False, lose=()):
    """Play ``segments`` to a replay-mode spectral node; return (node, cubes received).

    ``states_first``: publish every rig state before the node spins once, as when a loaded
    node falls behind the player (the states wait in the DDS history). ``lose``: the
    ``seq`` of packets not sent (lost on the way).
    """
    from evspec_spectral.spectral_node import SpectralNode
    namespace = f'/spectral_replay_{uuid.uuid4().hex[:8]}'     # domains may be shared
    spectral = ros.add(SpectralNode(context=ros.context, namespace=namespace,
                                    parameter_overrides=[Parameter('mode', value='replay'),
                                                         Parameter('replay_idle_s', value=5.0)]))
    player = ros.add(Node('replay_player', context=ros.context, namespace=namespace))
    states = player.create_publisher(RigState, 'rig_state', rig_state_qos())
    packets = player.create_publisher(EventPacket, 'events', events_qos(100))
    cubes = []
    player.create_subscription(MultispectralCube, 'spectral/cube', cubes.append, 5)
    assert ros.spin_until(lambda: packets.get_subscription_count() > 0 and
                          states.get_subscription_count() > 0, 5.0)
    stamp = player.get_clock().now().to_msg()
    if states_first:
        for snapshot, _ in segments:
            states.publish(rig_state_msg(snapshot, stamp, 'evspec_camera_optical_frame'))
    seq = 0
    for snapshot, frames in segments:
        if not states_first:
            states.publish(rig_state_msg(snapshot, stamp, 'evspec_camera_optical_frame'))
        ros.spin_for(0.01)
        for frame in frames:
            msg = EventPacket(height=480, width=640, seq=seq, encoding='evt3')
            msg.header.frame_id = 'evspec_camera_optical_frame'
            set_packet_bytes(msg, frame.evt3)
            if seq not in lose:
                packets.publish(msg)
            seq += 1
            ros.spin_for(0.01)
    assert ros.spin_until(lambda: cubes, 10.0), spectral.counters
    return spectral, cubes


def test_replay_mode_publishes_a_cube_without_calling_the_driver(ros):
    goal, segments = record_sweep()
    spectral, cubes = _replay(ros, segments)
    cube = cubes[-1]
    assert list(cube.band_names) == ['R', 'G', 'B'] and cube.sweep_bias == 'bias_pr'
    values = np.frombuffer(cube.reflectance, np.float32).reshape(3, 480, 640)
    x0, y0, w, h = ROI
    assert np.isfinite(values[:, y0 + 2:y0 + h - 2, x0 + 2:x0 + w - 2]).mean() > 0.9
    assert np.isnan(values[:, 0, 0]).all()                       # outside the ROI: none
    assert spectral.counters['replay_sweeps'] == 1 and spectral.counters['sweeps_ok'] == 0


def test_replay_keeps_every_rig_state_when_the_node_falls_behind(ros):
    # 8 steps x 3 bands: ~30 rig states queue up before the node spins; a history of 16
    # kept only the last ones (the final SCAN state among them) and the sweep lost bands
    goal, segments = record_sweep(steps=8)
    assert len(segments) > 16
    spectral, cubes = _replay(ros, segments, states_first=True)
    cube = cubes[-1]
    assert list(cube.band_names) == ['R', 'G', 'B'], spectral.counters
    assert spectral.counters['replay_sweeps'] == 1


def test_replay_after_lost_packets_resyncs_and_uses_only_intact_flashes(ros):
    goal, segments = record_sweep(steps=4, flashes=2)
    flash_packets = [i for i, frames in enumerate(
        [f for _, frames in segments for f in frames])][2:-2]
    lost = flash_packets[len(flash_packets) // 2]
    spectral, cubes = _replay(ros, segments, lose={lost})
    assert spectral.counters['lost_packets'] == 1
    assert spectral._decoder[1].stats.resyncs == 1
    values = np.frombuffer(cubes[-1].reflectance, np.float32).reshape(3, 480, 640)
    x0, y0, w, h = ROI
    # the step that lost a flash still has its other one: every band complete
    assert np.isfinite(values[:, y0 + 2:y0 + h - 2, x0 + 2:x0 + w - 2]).mean() > 0.9
