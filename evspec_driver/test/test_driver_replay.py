"""driver_node replay backends (raw, bag): streams, state, refusals, drops, bad input."""

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo

from evspec_driver.core import bags
from evspec_driver.core.events import EVENT_DTYPE
from evspec_driver.core.evt3 import Evt3Decoder, Evt3Encoder
from evspec_driver.core.raw_writer import RawWriter
from evspec_driver.driver_node import DriverNode
from evspec_driver.ros_utils import events_qos, latched_qos
from evspec_msgs.msg import EventPacket, RigState
from evspec_msgs.srv import SetBias, SetProjector

SHARED = Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data' / 'prophesee'


def synthetic_events(count=60_000, span_us=50_000, seed=3):
    rng = np.random.default_rng(seed)
    events = np.zeros(count, EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(1_000, 1_000 + span_us, count))
    events['x'] = rng.integers(0, 640, count)
    events['y'] = rng.integers(0, 480, count)
    events['p'] = rng.integers(0, 2, count)
    return events


def write_raw(path, events):
    with RawWriter(path, 640, 480) as writer:
        writer.write(Evt3Encoder(640, 480).encode(events))
    return path


def driver(ros, **params):
    overrides = [Parameter(name, value=value) for name, value in params.items()]
    return ros.add(DriverNode(context=ros.context, parameter_overrides=overrides))


def listen(ros):
    node = ros.add(Node('listener', context=ros.context))
    received = {'events': [], 'rig_state': [], 'camera_info': []}
    node.create_subscription(EventPacket, 'events', received['events'].append, events_qos(5000))
    node.create_subscription(RigState, 'rig_state', received['rig_state'].append,
                             latched_qos(16))
    node.create_subscription(CameraInfo, 'camera_info', received['camera_info'].append,
                             latched_qos(1))
    return node, received


def all_published(node, received, events):
    """Predicate: the driver published ``events`` events and every packet arrived."""
    return lambda: (node.counters['events'] == events and
                    len(received['events']) == node.counters['packets'])


def decoded(packets, width=640, height=480):
    decoder = Evt3Decoder(width, height)
    return np.concatenate([decoder.decode(bytes(p.events))[0] for p in packets])


def test_raw_backend_publishes_every_event_in_1ms_packets(ros, tmp_path):
    events = synthetic_events()
    path = write_raw(tmp_path / 'synthetic.raw', events)
    _, received = listen(ros)
    node = driver(ros, backend='raw', input_path=str(path), realtime=False)
    assert ros.spin_until(all_published(node, received, events.size), 20.0)
    packets = received['events']
    assert [p.seq for p in packets] == list(range(len(packets)))
    assert {p.encoding for p in packets} == {'evt3'} and packets[0].width == 640
    assert np.array_equal(decoded(packets), events)
    assert 45 <= len(packets) <= 52  # 50 ms of sensor time in 1 ms packets
    assert ros.spin_until(lambda: received['camera_info'] and received['rig_state'], 5.0)
    assert received['camera_info'][0].header.frame_id == 'evspec_camera_optical_frame'


def test_replay_waits_for_its_subscribers(ros, tmp_path):
    events = synthetic_events(count=5_000, span_us=5_000)
    path = write_raw(tmp_path / 'synthetic.raw', events)
    node = driver(ros, backend='raw', input_path=str(path), realtime=False,
                  wait_for_subscribers=1)
    ros.spin_until(lambda: False, 0.5)
    assert node.counters['packets'] == 0
    _, received = listen(ros)
    assert ros.spin_until(all_published(node, received, events.size), 20.0)
    assert received['events'][0].seq == 0


def test_start_delay_holds_the_replay_back_until_subscribers_connect(ros, tmp_path):
    import time
    events = synthetic_events(count=5_000, span_us=5_000)
    path = write_raw(tmp_path / 'synthetic.raw', events)
    _, received = listen(ros)
    started = time.monotonic()
    node = driver(ros, backend='raw', input_path=str(path), realtime=False, start_delay_s=1.0)
    ros.spin_until(lambda: False, 0.5)
    assert node.counters['packets'] == 0 and not received['events']
    assert ros.spin_until(all_published(node, received, events.size), 20.0)
    assert time.monotonic() - started >= 1.0


@pytest.mark.skipif(not (SHARED / 'evt2_sample.raw').exists(),
                    reason='../shared/data/prophesee not present')
def test_raw_backend_transcodes_the_real_gen3_evt2_recording(ros):
    _, received = listen(ros)
    node = driver(ros, backend='raw', input_path=str(SHARED / 'evt2_sample.raw'),
                  realtime=False)
    assert ros.spin_until(all_published(node, received, 539481), 30.0)
    events = decoded(received['events'])
    assert events.size == 539481 and int(events['p'].sum()) == 367855


def test_replay_refuses_bias_and_projector_changes(ros, tmp_path):
    path = write_raw(tmp_path / 'synthetic.raw', synthetic_events(1000))
    node = driver(ros, backend='raw', input_path=str(path))
    client_node = ros.add(Node('client', context=ros.context))
    set_bias = client_node.create_client(SetBias, 'set_bias')
    set_projector = client_node.create_client(SetProjector, 'set_projector')
    assert ros.spin_until(lambda: set_bias.service_is_ready() and
                          set_projector.service_is_ready(), 10.0)
    answer = ros.wait_for_future(set_bias.call_async(SetBias.Request(name='bias_fo',
                                                                     value=1500)))
    assert (answer.success, answer.error_code) == (False, SetBias.Response.BUSY)
    assert 'cannot change the past' in answer.message
    answer = ros.wait_for_future(set_bias.call_async(SetBias.Request(name='bias_nope',
                                                                     value=1)))
    assert answer.error_code == SetBias.Response.UNKNOWN_BIAS
    answer = ros.wait_for_future(set_projector.call_async(SetProjector.Request(
        mode=SetProjector.Request.MODE_FLASH, band_name='red', power=1.0)))
    assert (answer.success, answer.error_code) == (False, SetProjector.Response.BUSY)
    result = node.set_parameters([Parameter('bias_fo', value=1500)])[0]
    assert not result.successful and 'cannot change the past' in result.reason


class SlowPublishingDriver(DriverNode):
    """A driver whose publisher is slower than its source: the queue must overflow."""

    def _publish_item(self, item):
        import time
        time.sleep(0.005)
        super()._publish_item(item)


def test_overload_drops_oldest_packets_and_counts_every_one(ros, tmp_path):
    path = write_raw(tmp_path / 'synthetic.raw', synthetic_events(60_000, 300_000))
    node = ros.add(SlowPublishingDriver(context=ros.context, parameter_overrides=[
        Parameter('backend', value='raw'), Parameter('input_path', value=str(path)),
        Parameter('realtime', value=False), Parameter('queue_limit', value=10)]))
    assert ros.spin_until(lambda: node.source_status == 'finished' and not node._queue, 30.0)
    ros.spin_for(0.2)
    produced = sum(1 for _ in node._open_source().items())
    assert node.counters['dropped_packets'] > 0
    assert node.counters['packets'] + node.counters['dropped_packets'] == produced


def _bag_with_states(path, events, msgtype=bags.EVSPEC_EVENT_PACKET, with_states=True):
    store = bags.typestore()
    packet_type = store.types[msgtype]
    header = store.types['std_msgs/msg/Header']
    stamp = store.types['builtin_interfaces/msg/Time']
    state_type = store.types['evspec_msgs/msg/RigState']
    encoder = Evt3Encoder(640, 480)
    start_ns = 10**9
    with bags.BagWriter(path) as writer:
        writer.add_topic('/cam/events', msgtype)
        if with_states:
            writer.add_topic('/rig_state', 'evspec_msgs/msg/RigState',
                             bags.QosProfile('reliable', 'transient_local', 'keep_last', 16))
        for index, start in enumerate(range(0, events.size, 5000)):
            t_ns = start_ns + index * 5_000_000
            if with_states and index in (0, 3):
                state = state_type(header=header(stamp=stamp(sec=1, nanosec=0), frame_id='c'),
                                   effective_time_us=int(events['t'][start]),
                                   bias_names=['bias_diff_on'],
                                   bias_values=np.array([400 + index], np.int32),
                                   projector_mode=2, band_name='green', wavelength_nm=520.0,
                                   bandwidth_nm=2.0, power=1.0, sweep_id=9, sweep_step=index,
                                   sweep_band_index=0)
                writer.write_message('/rig_state', t_ns - 1, state)
            words = np.frombuffer(encoder.encode(events[start:start + 5000]), np.uint8)
            writer.write_message('/cam/events', t_ns, packet_type(
                header=header(stamp=stamp(sec=1, nanosec=index), frame_id='cam'), height=480,
                width=640, seq=index, time_base=0, encoding='evt3', is_bigendian=False,
                events=words))
    return path


@pytest.mark.parametrize('msgtype', [bags.EVSPEC_EVENT_PACKET, bags.ECOSYSTEM_EVENT_PACKET])
def test_bag_backend_replays_packets_and_recorded_states_in_step(ros, tmp_path, msgtype):
    events = synthetic_events(30_000)
    path = _bag_with_states(tmp_path / 'bag', events, msgtype)
    _, received = listen(ros)
    node = driver(ros, backend='bag', input_path=str(path), rate=4.0)
    assert ros.spin_until(lambda: all_published(node, received, events.size)() and
                          len(received['rig_state']) >= 3, 20.0)
    assert np.array_equal(decoded(received['events']), events)
    recorded = [s for s in received['rig_state'] if s.sweep_id == 9]
    assert [s.sweep_step for s in recorded] == [0, 3]
    assert recorded[1].bias_values[0] == 403 and recorded[1].band_name == 'green'
    assert received['events'][2].header.stamp.nanosec == 2  # the recorded stamp


def test_bag_backend_restamp_stamps_packets_when_published(ros, tmp_path):
    events = synthetic_events(30_000)
    path = _bag_with_states(tmp_path / 'bag', events)
    _, received = listen(ros)
    before_ns = time.time_ns()      # the node's clock: system time (no use_sim_time)
    node = driver(ros, backend='bag', input_path=str(path), rate=4.0, restamp=True)
    assert ros.spin_until(all_published(node, received, events.size), 20.0)
    after_ns = time.time_ns()
    assert np.array_equal(decoded(received['events']), events)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in received['events']]
    assert stamps == sorted(stamps)
    assert before_ns <= stamps[0] and stamps[-1] <= after_ns     # not the recorded 1 s + i ns


@pytest.mark.parametrize('params, expected', [
    ({'backend': 'raw', 'input_path': '{tmp}/missing.raw'}, 'missing.raw: no such file'),
    ({'backend': 'raw', 'input_path': '{tmp}/corrupt.raw'}, 'corrupt.raw'),
    ({'backend': 'bag', 'input_path': '{tmp}/nobag'}, 'nobag'),
    ({'backend': 'bag', 'input_path': '{tmp}/noevents'}, 'no EventPacket topic'),
    ({'backend': 'usb'}, "backend='usb'"),
    ({'calibration': '{tmp}/broken.yaml'}, 'broken.yaml'),
])
def test_bad_input_exits_with_one_clear_line(params, expected, tmp_path, ros_env):
    (tmp_path / 'corrupt.raw').write_bytes(b'\x00\x01garbage without a header' * 10)
    (tmp_path / 'nobag').mkdir()
    (tmp_path / 'broken.yaml').write_text('camera: {width: 640}\n')
    store = bags.typestore()
    with bags.BagWriter(tmp_path / 'noevents') as writer:
        writer.add_topic('/chatter', 'std_msgs/msg/String')
        writer.write_message('/chatter', 1, store.types['std_msgs/msg/String'](data='hi'))
    from ament_index_python.packages import get_package_prefix
    executable = Path(get_package_prefix('evspec_driver')) / 'lib/evspec_driver/driver_node'
    args = [str(executable), '--ros-args']
    for name, value in params.items():
        args += ['-p', f'{name}:={str(value).format(tmp=tmp_path)}']
    result = subprocess.run(args, env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('driver_node: ') and expected in lines[0], \
        result.stderr


SAMPLE_BAG = Path(__file__).resolve().parents[2] / 'bags' / 'masoala_canopy'


@pytest.mark.skipif(not (SAMPLE_BAG / 'metadata.yaml').exists(),
                    reason='bags/masoala_canopy not generated (python bags/generate_bags.py)')
@pytest.mark.parametrize('streaming_s', [1.0, 4.0])
def test_ctrl_c_mid_replay_stops_the_driver_and_its_subscriber_at_once(streaming_s, tmp_path,
                                                                       ros_env):
    # one SIGINT to both while packets flow: each tears down while the other leaves (the
    # CI run after session 20 saw a driver_node not exit after a demo); both exit 0 and the
    # recording holds what came before
    import signal
    from ament_index_python.packages import get_package_prefix
    lib = Path(get_package_prefix('evspec_driver')) / 'lib' / 'evspec_driver'
    logs = {name: open(tmp_path / f'{name}.log', 'wb') for name in ('recorder', 'driver')}
    recorder = subprocess.Popen([str(lib / 'bag_record'), '--out', str(tmp_path / 'rec'),
                                 '--topics', 'events', 'rig_state'], env=ros_env,
                                stdout=logs['recorder'], stderr=subprocess.STDOUT)
    driver_process = subprocess.Popen(
        [str(lib / 'driver_node'), '--ros-args', '-p', 'backend:=bag',
         '-p', f'input_path:={SAMPLE_BAG}', '-p', 'wait_for_subscribers:=1'],
        env=ros_env, stdout=logs['driver'], stderr=subprocess.STDOUT)
    try:
        time.sleep(2.0 + streaming_s)      # start-up, discovery, then packets flowing
        for process in (driver_process, recorder):
            process.send_signal(signal.SIGINT)
        codes = [process.wait(timeout=20) for process in (driver_process, recorder)]
    finally:
        for process in (driver_process, recorder):
            if process.poll() is None:
                process.kill()
                process.wait()
        for log in logs.values():
            log.close()
    output = {name: (tmp_path / f'{name}.log').read_text(errors='replace')[-2000:]
              for name in logs}
    assert codes == [0, 0], output
    with bags.BagReader(tmp_path / 'rec') as reader:
        counts = {info.name: info.count for info in reader.topics()}
    assert counts.get('/events', 0) > 0, (counts, output)
