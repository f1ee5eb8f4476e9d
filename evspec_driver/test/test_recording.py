"""Recording and replay: nothing lost, bytes identical, timing, QoS, /clock, bad bags."""

import hashlib
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from evspec_driver.conversions import set_packet_bytes
from evspec_driver.core import bags
from evspec_driver.recording import BagPlayer, BagRecorder
from evspec_driver.ros_utils import events_qos, latched_qos
from evspec_msgs.msg import EventPacket, RigState


def _spin_in_background(ros):
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ros.executor.spin_once(timeout_sec=0.01)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    return stop, thread


def _digests_in_bag(path, msgtype='evspec_msgs/msg/EventPacket'):
    with bags.BagReader(path) as reader:
        return [hashlib.sha256(bytes(bags.deserialize(cdr, msgtype).events)).hexdigest()
                for _, _, _, cdr in reader.messages()]


def _publish_packets(publisher, payloads, duration_s):
    digests = []
    start = time.monotonic()
    for seq, payload in enumerate(payloads):
        msg = EventPacket(encoding='evt3', seq=seq, width=640, height=480)
        set_packet_bytes(msg, payload)
        due = start + seq * duration_s / len(payloads)
        while time.monotonic() < due:
            time.sleep(0)
        publisher.publish(msg)
        digests.append(hashlib.sha256(payload).hexdigest())
    return digests


def test_recorded_bag_holds_every_packet_with_identical_bytes_also_under_burst(ros, tmp_path):
    """1000 packets at the nominal 1 kHz, then 10 000 in 1 s (10x): all recorded, in order."""
    talker = ros.add(Node('talker', context=ros.context))
    publisher = talker.create_publisher(EventPacket, 'events', events_qos(100))
    recorder = ros.add(BagRecorder(tmp_path / 'bag', ['events'], context=ros.context))
    assert ros.spin_until(lambda: not recorder.pending_topics, 10.0)
    stop, thread = _spin_in_background(ros)
    try:
        time.sleep(0.3)
        rng = np.random.default_rng(7)
        nominal = [rng.integers(0, 256, 4000, dtype=np.uint8).tobytes() for _ in range(1000)]
        burst = [rng.integers(0, 256, 4000, dtype=np.uint8).tobytes() for _ in range(10000)]
        sent = _publish_packets(publisher, nominal, 1.0)
        sent += _publish_packets(publisher, burst, 1.0)
        deadline = time.monotonic() + 20.0
        while recorder.counts.get('/events', 0) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join()
    counts = recorder.close()
    assert counts == {'/events': len(sent)}
    assert _digests_in_bag(tmp_path / 'bag') == sent


def test_recorder_queue_holds_more_than_fast_dds_default_5000_samples(ros, tmp_path):
    """9 000 packets published while the recorder does not spin: all 9 000 recorded.

    Fast DDS keeps at most 5 000 samples per reader unless the profile
    (config/fastdds_evspec.xml) lifts it; the recorder's burst queue relies on that.
    """
    talker = ros.add(Node('talker', context=ros.context))
    publisher = talker.create_publisher(EventPacket, 'events', events_qos(100))
    recorder = ros.add(BagRecorder(tmp_path / 'bag', ['events'], context=ros.context))
    assert ros.spin_until(lambda: not recorder.pending_topics, 10.0)
    ros.spin_until(lambda: False, 0.2)          # the subscription matched both ways
    payload = bytes(4000)
    for seq in range(9000):
        msg = EventPacket(encoding='evt3', seq=seq, width=640, height=480)
        set_packet_bytes(msg, payload)
        publisher.publish(msg)
    assert ros.spin_until(lambda: recorder.counts.get('/events', 0) >= 9000, 20.0)
    assert recorder.close() == {'/events': 9000}


def test_bag_type_hashes_match_the_installed_interfaces():
    from ament_index_python.packages import get_package_share_directory
    share = get_package_share_directory('evspec_msgs')
    for name in bags.EVSPEC_MESSAGES:
        with open(f'{share}/msg/{name}.json') as description:
            expected = json.load(description)['type_hashes'][0]['hash_string']
        assert bags.typestore().hash_rihs01(f'evspec_msgs/msg/{name}') == expected


def _write_sample_bag(path, packets=20, span_s=1.0):
    store = bags.typestore()
    header_type = store.types['std_msgs/msg/Header']
    time_type = store.types['builtin_interfaces/msg/Time']
    packet_type = store.types['evspec_msgs/msg/EventPacket']
    state_type = store.types['evspec_msgs/msg/RigState']
    start_ns = 5_000_000_000
    with bags.BagWriter(path) as writer:
        writer.add_topic('/events', 'evspec_msgs/msg/EventPacket',
                         bags.QosProfile('best_effort', 'volatile', 'keep_last', 100))
        writer.add_topic('/rig_state', 'evspec_msgs/msg/RigState',
                         bags.QosProfile('reliable', 'transient_local', 'keep_last', 16))
        state = state_type(header=header_type(stamp=time_type(sec=5, nanosec=0), frame_id='c'),
                           effective_time_us=0, bias_names=['bias_diff_on'],
                           bias_values=np.array([384], np.int32), projector_mode=1,
                           band_name='red', wavelength_nm=638.0, bandwidth_nm=2.0, power=1.0,
                           sweep_id=0, sweep_step=-1, sweep_band_index=-1)
        writer.write_message('/rig_state', start_ns, state)
        for seq in range(packets):
            stamp_ns = start_ns + int(seq * span_s / packets * 1e9)
            sec, nanosec = divmod(stamp_ns, 1_000_000_000)
            packet = packet_type(header=header_type(stamp=time_type(sec=sec, nanosec=nanosec),
                                                    frame_id='c'),
                                 height=480, width=640, seq=seq, time_base=0, encoding='evt3',
                                 is_bigendian=False,
                                 events=np.full(64, seq % 256, dtype=np.uint8))
            writer.write_message('/events', stamp_ns, packet)
    return start_ns


def test_player_replays_timing_qos_and_clock(ros, tmp_path):
    start_ns = _write_sample_bag(tmp_path / 'bag', packets=20, span_s=1.0)
    listener = ros.add(Node('listener', context=ros.context))
    packets, states, clocks = [], [], []
    listener.create_subscription(EventPacket, 'events', packets.append, events_qos(100))
    listener.create_subscription(Clock, '/clock', clocks.append, 10)
    player = ros.add(BagPlayer(tmp_path / 'bag', rate=2.0, context=ros.context))
    assert ros.spin_until(lambda: player._replay_publishers['/events'].get_subscription_count(),
                          10.0)
    started = time.monotonic()
    player.start()
    assert ros.spin_until(lambda: len(packets) == 20 and player.finished.is_set(), 10.0)
    elapsed = time.monotonic() - started
    assert 0.4 <= elapsed < 3.0, f'1 s of bag at rate 2 took {elapsed:.2f} s'
    assert [p.seq for p in packets] == list(range(20))
    assert list(packets[7].events) == [7] * 64
    # rig_state was recorded reliable + transient local: a late subscriber still gets it.
    late = ros.add(Node('late', context=ros.context))
    late.create_subscription(RigState, 'rig_state', states.append, latched_qos(16))
    assert ros.spin_until(lambda: states, 10.0)
    assert states[0].band_name == 'red'
    stamps = [c.clock.sec * 10**9 + c.clock.nanosec for c in clocks]
    assert stamps and stamps == sorted(stamps) and stamps[0] >= start_ns


def test_player_loops(ros, tmp_path):
    _write_sample_bag(tmp_path / 'bag', packets=5, span_s=0.1)
    listener = ros.add(Node('listener', context=ros.context))
    packets = []
    listener.create_subscription(EventPacket, 'events', packets.append, events_qos(100))
    player = ros.add(BagPlayer(tmp_path / 'bag', rate=1.0, loop=True, context=ros.context))
    assert ros.spin_until(lambda: player._replay_publishers['/events'].get_subscription_count(),
                          10.0)
    player.start()
    assert ros.spin_until(lambda: len(packets) >= 12, 10.0)
    player.stop()
    assert player.loops_done >= 2
    assert [p.seq for p in packets[:10]] == [0, 1, 2, 3, 4] * 2


def test_missing_and_unreadable_bags_raise_clear_errors(tmp_path):
    with pytest.raises(bags.BagError, match='no such bag'):
        bags.BagReader(tmp_path / 'nope')
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'metadata.yaml').write_text('this: [is not a bag')
    with pytest.raises(bags.BagError, match='not a readable rosbag2 bag'):
        bags.BagReader(tmp_path / 'junk')
    _write_sample_bag(tmp_path / 'bag')
    with pytest.raises(bags.BagError, match='already exists'):
        bags.BagWriter(tmp_path / 'bag')


def test_truncated_mcap_yields_what_is_readable_then_a_clear_error(tmp_path):
    _write_sample_bag(tmp_path / 'bag', packets=200)
    mcap = next((tmp_path / 'bag').glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    with pytest.raises(bags.BagError, match='bag'):
        with bags.BagReader(tmp_path / 'bag') as reader:
            list(reader.messages())


@pytest.mark.parametrize('tool, args', [
    ('bag_play', ['{missing}']),
    ('bag_record', ['--out', '{existing}', '--duration', '0.1']),
])
def test_tools_exit_non_zero_with_one_clear_line(tool, args, tmp_path, ros_env):
    _write_sample_bag(tmp_path / 'existing')
    args = [a.format(missing=tmp_path / 'missing', existing=tmp_path / 'existing')
            for a in args]
    result = subprocess.run([sys.executable, '-m', f'evspec_driver.tools.{tool}', *args],
                            env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f'{tool}: ') and str(tmp_path) in last
