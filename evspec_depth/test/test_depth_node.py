"""depth_node in-process: driver_node's virtual rig (plane) → depth/image, points, info."""

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from evspec_depth import conversions as conv
from evspec_depth.depth_node import DepthNode
from evspec_driver.driver_node import DriverNode
from evspec_driver.ros_utils import SENSOR_QOS

PLANE_M = 0.7


def test_depth_of_the_live_virtual_plane(ros):
    ros.add(DriverNode(context=ros.context, parameter_overrides=[
        Parameter('scene', value='plane'), Parameter('scene_distance_m', value=PLANE_M)]))
    depth = ros.add(DepthNode(context=ros.context))
    client = ros.add(Node('depth_client', context=ros.context))
    got = {'image': [], 'points': [], 'info': []}
    client.create_subscription(Image, 'depth/image', got['image'].append, SENSOR_QOS)
    client.create_subscription(PointCloud2, 'depth/points', got['points'].append, SENSOR_QOS)
    client.create_subscription(CameraInfo, 'depth/camera_info', got['info'].append, SENSOR_QOS)

    def fill(message):
        return float(np.isfinite(conv.image_to_numpy(message)).mean())

    # a scan is whole unless packets were lost on the way (best-effort transport under
    # load: a seq gap), and then it is counted (the start-up burst before the first
    # trigger, joined mid-scan, is held back)
    assert ros.spin_until(lambda: len(got['image']) >= 2 and got['points'] and got['info']
                          and fill(got['image'][-1]) > 0.95, 40.0), \
        (dict(depth.counters), [round(fill(m), 3) for m in got['image']])
    for message in got['image']:
        assert fill(message) > 0.95 or depth.counters['incomplete_scans'] > 0, \
            (fill(message), dict(depth.counters))
    image = got['image'][-1]
    assert image.encoding == '32FC1' and (image.width, image.height) == (640, 480)
    assert image.header.frame_id == 'evspec_camera_optical_frame'
    z = conv.image_to_numpy(image)
    valid = np.isfinite(z)
    assert abs(float(np.median(z[valid])) - PLANE_M) < 0.003
    assert float(np.sqrt(np.mean((z[valid] - PLANE_M) ** 2))) < 0.005
    points = got['points'][-1]
    twin = [m for m in got['image'] if m.header.stamp == points.header.stamp]
    cloud = conv.pointcloud2_to_numpy(points)
    assert cloud.shape == (480, 640) and not points.is_dense
    if twin:   # the cloud of a scan holds that scan's depth as z
        np.testing.assert_array_equal(cloud['z'], conv.image_to_numpy(twin[0]))
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in got['image']}
    assert any((i.header.stamp.sec, i.header.stamp.nanosec) in stamps for i in got['info'])
    assert got['info'][-1].width == 640 and got['info'][-1].k[0] > 0
    assert depth.counters['bad_packets'] == 0 and depth.counters['scans'] >= 2


def _packet(payload, encoding='evt3', width=640, height=480, seq=0):
    from evspec_msgs.msg import EventPacket
    from evspec_driver.conversions import set_packet_bytes
    msg = EventPacket(width=width, height=height, seq=seq, encoding=encoding,
                      is_bigendian=False)
    msg.header.frame_id = 'evspec_camera_optical_frame'
    return set_packet_bytes(msg, payload)


def _replay_node(ros, client_name):
    """Start a depth node that processes every scan; return it and a client's depth images."""
    depth = ros.add(DepthNode(context=ros.context, parameter_overrides=[
        Parameter('skip_when_behind', value=False)]))
    client = ros.add(Node(client_name, context=ros.context))
    images = []
    client.create_subscription(Image, 'depth/image', images.append, SENSOR_QOS)
    assert ros.spin_until(lambda: depth.count_subscribers('depth/image') > 0, 10.0)
    return depth, images


def test_bad_input_is_counted_and_dropped(ros, plane_frames):
    from diagnostic_msgs.msg import DiagnosticArray

    from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
    from evspec_driver.core.evt3 import Evt3Encoder
    from evspec_driver.core.packets import EventPacketizer
    from evspec_driver.ros_utils import events_qos
    from evspec_msgs.msg import EventPacket
    frames, _ = plane_frames
    depth = ros.add(DepthNode(context=ros.context))
    client = ros.add(Node('bad_input_client', context=ros.context))
    pub = client.create_publisher(EventPacket, 'events', events_qos(100))
    images, diagnostics = [], []
    client.create_subscription(Image, 'depth/image', images.append, SENSOR_QOS)
    client.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    good = [c.payload for f in frames for c in packetizer.feed(f.events, f.triggers)]
    good += [c.payload for c in packetizer.flush()]
    outside = np.zeros(3, EVENT_DTYPE)
    outside['t'], outside['x'], outside['y'], outside['p'] = 6000, [700, 1000, 5], 10, 1
    seq = iter(range(10_000))

    def send(payloads, **kw):
        for p in payloads:
            pub.publish(_packet(p, seq=next(seq), **kw))
            ros.spin_for(0.005)

    send([b'\x00\x00'], encoding='evt4')                       # unknown encoding
    send([good[0][:3]])                                          # truncated word
    send([good[0]], width=1280, height=720)                      # calibration mismatch
    send([Evt3Encoder(2048, 2048).encode(outside)])              # outside the sensor
    send(good)                                                   # two scans of a plane
    trig = np.zeros(2, TRIGGER_DTYPE)
    trig['t'], trig['p'] = [5000 + 2 * 16667, 5000 + 3 * 16667], 1
    send([Evt3Encoder(640, 480).encode(np.zeros(0, EVENT_DTYPE), trig)])  # an empty scan
    assert ros.spin_until(lambda: len(images) >= 2, 20.0), dict(depth.counters)
    send(good)                                                   # time goes back: bag loop
    assert ros.spin_until(lambda: len(images) >= 3 and depth.counters['resets'] >= 1, 20.0)
    assert ros.spin_until(lambda: depth.counters['empty_scans'] >= 1, 5.0)
    c = depth.counters
    assert c['bad_packets'] == 2 and c['geometry_mismatch'] == 1, dict(c)
    assert depth.decoder.counters()['out_of_bounds'] == 2
    assert c['processing_errors'] == 0 and depth._worker.is_alive()
    z = conv.image_to_numpy(images[-1])
    assert abs(float(np.nanmedian(z)) - 0.7) < 0.005
    assert ros.spin_until(lambda: any(
        {kv.key: kv.value for kv in d.status[0].values}.get('camera_info') == 'missing'
        for d in diagnostics if d.status and 'evspec_depth' in d.status[0].name), 5.0)


def test_a_bad_parameter_is_refused_with_its_range(ros):
    depth = ros.add(DepthNode(context=ros.context))
    result = depth.set_parameters([Parameter('time_statistic', value='median')])[0]
    assert not result.successful and 'time_statistic' in result.reason
    result = depth.set_parameters([Parameter('refine_half_window', value=8)])[0]
    assert result.successful
    # the envelope is a live parameter: the next scan runs without it
    assert depth.stream.estimator.config.envelope
    result = depth.set_parameters([Parameter('envelope', value=False)])[0]
    assert result.successful and depth._pending_config.envelope is False
    # the fit across the row: a live parameter with its range
    assert depth.get_parameter('refine_lateral_px').value == 3
    result = depth.set_parameters([Parameter('refine_lateral_px', value=11)])[0]
    assert not result.successful and 'refine_lateral_px' in result.reason
    result = depth.set_parameters([Parameter('refine_lateral_px', value=0),
                                   Parameter('refine_lateral_lines', value=1.0)])
    assert all(r.successful for r in result)
    assert depth._pending_config.refine_lateral_px == 0
    assert depth._pending_config.refine_lateral_lines == 1.0
    # every change waiting for the next scan is kept (rclpy sets a list one by one)
    assert depth._pending_config.envelope is False
    import pytest
    with pytest.raises(ValueError, match='min_depth_m'):
        DepthNode(context=ros.context, parameter_overrides=[
            Parameter('min_depth_m', value=2.0), Parameter('max_depth_m', value=1.0)])


def test_a_stalled_worker_bounds_the_intake_and_counts_the_drops(ros, plane_frames,
                                                                 monkeypatch):
    # packets are decoded in the callback; with nobody consuming them the queue keeps at
    # most INTAKE_EVENTS decoded events and counts every packet it had to drop
    from evspec_depth import depth_node as module
    from evspec_driver.core.packets import EventPacketizer
    frames, _ = plane_frames
    depth = ros.add(DepthNode(context=ros.context))
    depth._stop.set()
    depth._worker.join(5.0)
    assert not depth._worker.is_alive()
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    payloads = [c.payload for c in packetizer.feed(frames[0].events, frames[0].triggers)]
    monkeypatch.setattr(module, 'INTAKE_EVENTS', 30_000)
    for seq, payload in enumerate(payloads):
        depth._on_events(_packet(payload, seq=seq))
    sizes = [packet[0].size for packet in depth._intake]
    assert depth._intake_events == sum(sizes) <= 30_000
    assert depth.counters['dropped_packets'] == len(payloads) - len(sizes) > 0
    assert depth.counters['packets'] == len(payloads) and depth.counters['bad_packets'] == 0


def test_a_scan_that_lost_packets_is_flagged_and_optionally_dropped(ros, plane_frames):
    from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
    from evspec_driver.core.evt3 import Evt3Encoder
    from evspec_driver.core.packets import EventPacketizer
    frames, _ = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    first = [c.payload for c in packetizer.feed(frames[0].events, frames[0].triggers)]
    rest = [c.payload for c in packetizer.feed(frames[1].events, frames[1].triggers)]
    rest += [c.payload for c in packetizer.flush()]
    trig = np.zeros(1, TRIGGER_DTYPE)       # the next frame's trigger closes the second scan
    trig['t'], trig['p'] = 5000 + 2 * 16667, 1
    closing = Evt3Encoder(640, 480).encode(np.zeros(0, EVENT_DTYPE), trig)
    payloads = first + rest + [closing]
    withheld = len(first) // 2               # a packet in the middle of the first scan
    for drop in (False, True):
        depth = ros.add(DepthNode(context=ros.context, parameter_overrides=[
            Parameter('drop_incomplete_scans', value=drop),
            Parameter('skip_when_behind', value=False)]))
        for seq, payload in enumerate(payloads):
            if seq != withheld:
                depth._on_events(_packet(payload, seq=seq))
        c = depth.counters
        assert ros.spin_until(lambda: c['scans'] + c['dropped_scans'] >= 2, 20.0), dict(c)
        ros.spin_for(0.2)
        assert c['lost_packets'] == 1 and c['incomplete_scans'] == 1, dict(c)
        assert c['processing_errors'] == 0
        if drop:
            assert c['scans'] == 1 and c['dropped_scans'] == 1, dict(c)
        else:
            assert c['scans'] == 2 and c['dropped_scans'] == 0, dict(c)


def test_a_lost_time_high_mistimes_nothing_in_the_published_depth(ros, plane_frames):
    # EVT 3.0 packets carry no time base of their own: without the decoder's resync the
    # ≤ 4 ms after a lost packet holding a TIME_HIGH decode 4 096 µs early — 227 lines
    from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
    from evspec_driver.core.evt3 import Evt3Encoder
    from evspec_driver.core.packets import EventPacketizer
    frames, truth = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    payloads = [c.payload for f in frames for c in packetizer.feed(f.events, f.triggers)]
    payloads += [c.payload for c in packetizer.flush()]
    trig = np.zeros(1, TRIGGER_DTYPE)
    trig['t'], trig['p'] = 5000 + 2 * 16667, 1
    payloads.append(Evt3Encoder(640, 480).encode(np.zeros(0, EVENT_DTYPE), trig))
    words = [np.frombuffer(p, '<u2') for p in payloads]
    holds_high = [i for i, w in enumerate(words[:len(words) // 2])
                  if i > 2 and np.any(w >> 12 == 0x8) and np.any(w >> 12 == 0x4)]
    withheld = holds_high[len(holds_high) // 2]
    depth, images = _replay_node(ros, 'resync_client')
    for seq, payload in enumerate(payloads):
        if seq != withheld:
            depth._on_events(_packet(payload, seq=seq))
    assert ros.spin_until(lambda: len(images) >= 2, 20.0), dict(depth.counters)
    c = depth.counters
    assert c['lost_packets'] == 1 and c['incomplete_scans'] == 1, dict(c)
    counters = depth.decoder.counters()
    assert counters['resyncs'] == 1 and counters['dropped_words'] > 0
    z = conv.image_to_numpy(images[0])        # the scan that lost the packet
    valid = np.isfinite(z)
    whole = np.isfinite(conv.image_to_numpy(images[1]))
    # a band of rows missing (the lost ms and up to 4 ms after), the rest there
    assert 0.4 < valid.sum() / whole.sum() < 0.97
    assert np.all(np.abs(z[valid] - 0.7) < 0.02)


def test_a_node_joining_a_running_stream_waits_for_its_first_trigger(ros, plane_frames):
    # the packets before the first trigger hold the end of a scan whose origin the node
    # could only guess (from a nominal depth): that burst is held back, counted, and the
    # first depth published is the next, triggered scan's
    from evspec_driver.core.packets import EventPacketizer
    frames, _ = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    payloads = [c.payload for f in frames for c in packetizer.feed(f.events, f.triggers)]
    depth, images = _replay_node(ros, 'join_client')
    start = 3                                # packets 0-2 went out before it subscribed
    for seq, payload in enumerate(payloads[start:], start):
        depth._on_events(_packet(payload, seq=seq))
    assert ros.spin_until(lambda: images, 20.0), dict(depth.counters)
    assert depth.stream.assembler.counters['startup_bursts_skipped'] == 1
    c = depth.counters
    assert c['scans'] == 1 and c['incomplete_scans'] == 0 and c['lost_packets'] == 0, dict(c)
    z = conv.image_to_numpy(images[0])
    assert abs(float(np.nanmedian(z)) - 0.7) < 0.005


def test_a_scan_state_that_arrives_after_the_scan_still_gets_it_published(ros, plane_frames):
    # the rig_state ending a sweep (reliable) can be overtaken by the scan's packets (best
    # effort): the closed scan waits for it instead of being dropped as a flash
    from evspec_driver.core.packets import EventPacketizer
    from evspec_msgs.msg import RigState
    frames, _ = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    payloads = [c.payload for f in frames for c in packetizer.feed(f.events, f.triggers)]
    payloads += [c.payload for c in packetizer.flush()]
    depth = ros.add(DepthNode(context=ros.context, parameter_overrides=[
        Parameter('skip_when_behind', value=False)]))

    def state(t_us, mode):
        depth._on_rig_state(RigState(effective_time_us=t_us, projector_mode=mode, power=1.0))

    state(0, 2)                              # the sweep's last flash (FLASH = 2)
    for seq, payload in enumerate(payloads):
        depth._on_events(_packet(payload, seq=seq))
    assembler = depth.stream.assembler
    assert ros.spin_until(lambda: assembler.pending >= 1, 20.0), dict(depth.counters)
    assert depth.counters['scans'] == 0
    state(int(frames[0].triggers['t'][0]), 1)    # SCAN from the first trigger on, at last
    assert ros.spin_until(lambda: depth.counters['scans'] >= 1, 20.0), dict(depth.counters)
    assert assembler.counters['not_scan'] == 0


def test_a_saturated_readout_is_reported_in_the_diagnostics(ros, monkeypatch):
    """2 ms of the stream at 50 Mev/s: one saturated run, a warning, WARN diagnostics."""
    from diagnostic_msgs.msg import DiagnosticStatus

    from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
    from evspec_driver.core.evt3 import Evt3Encoder
    from evspec_driver.core.packets import EventPacketizer
    depth = ros.add(DepthNode(context=ros.context))
    depth._stop.set()                  # the worker is not needed: the callback counts
    depth._worker.join(5.0)
    n = 50 * 2000
    events = np.zeros(n, EVENT_DTYPE)
    events['t'] = 10_000 + np.arange(n) // 50
    events['x'] = np.arange(n) % 640
    events['y'] = (np.arange(n) // 640) % 480
    events['p'] = 1
    warnings = []
    monkeypatch.setattr(depth, '_warn', lambda key, text, **kw: warnings.append((key, text)))
    published = []
    monkeypatch.setattr(depth._diagnostics_pub, 'publish', published.append)
    depth._publish_diagnostics()
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    chunks = list(packetizer.feed(events, np.zeros(0, TRIGGER_DTYPE)))
    chunks += list(packetizer.flush())
    tail = np.zeros(1, EVENT_DTYPE)
    tail['t'] = 20_000
    payloads = [c.payload for c in chunks] + [Evt3Encoder(640, 480).encode(tail)]
    for seq, payload in enumerate(payloads):
        depth._on_events(_packet(payload, seq=seq))
    assert depth.readout.saturated_runs == 1 and depth.readout.busy_us == 2000
    assert [key for key, _ in warnings] == ['readout'] and 'bias_diff_off' in warnings[0][1]
    depth._publish_diagnostics()
    status = published[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values['readout_saturated_runs'] == '1' and values['readout_longest_busy_us'] == '2000'
    assert status.level == DiagnosticStatus.WARN
    assert published[0].status[0].level == DiagnosticStatus.OK


@pytest.mark.parametrize('mode', ['in_time', 'behind', 'off'])
def test_rows_decoded_while_a_scan_arrives_wait_while_packets_queue(ros, plane_frames,
                                                                    mode):
    """The early rows run only while at most EARLY_BACKLOG_PACKETS packets wait.

    Packets ingested one by one as they come (``in_time``) decode the scan's settled rows
    early; ingested six packets behind (``behind``: the per-packet map is kept, up to
    SKIP_BACKLOG_PACKETS) they defer it (counted in ``early_deferred``) until the queue
    drains; ``decode_while_arriving`` false: never.
    """
    from evspec_depth import depth_node as module
    from evspec_driver.core.packets import EventPacketizer
    frames, _ = plane_frames
    depth = ros.add(DepthNode(context=ros.context, parameter_overrides=[
        Parameter('decode_while_arriving', value=mode != 'off')]))
    depth._stop.set()
    depth._worker.join(5.0)
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    payloads = []
    for frame in frames:
        payloads += [c.payload for c in packetizer.feed(frame.events, frame.triggers)]

    def ingest_one():
        packet = depth._intake.popleft()
        depth._intake_events -= packet[0].size
        depth._ingest(*packet)

    lag = 6 if mode == 'behind' else 0
    assert module.EARLY_BACKLOG_PACKETS < lag < module.SKIP_BACKLOG_PACKETS or not lag
    for seq, payload in enumerate(payloads):
        depth._on_events(_packet(payload, seq=seq))
        while len(depth._intake) > lag:
            ingest_one()
    while depth._intake:
        ingest_one()
    scan = depth._queue[0]
    assert scan.partial is not None
    if mode == 'in_time':
        assert depth.counters['early_deferred'] == 0
        assert scan.partial.early is not None and scan.partial.early.rows > 100
    elif mode == 'behind':
        assert depth.counters['early_deferred'] > len(payloads) // 2
        assert scan.partial.early is None       # its packets all came with 6 waiting
    else:
        assert depth.counters['early_deferred'] == 0 and scan.partial.early is None
    assert depth.node_config.decode_while_arriving is (mode != 'off')


def test_the_worker_stops_when_the_context_shuts_down(ros_domain_id):
    """A context shut down before destroy_node (rclpy.shutdown elsewhere): the worker stops."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(ros_domain_id))
    depth = DepthNode(context=context)
    try:
        assert depth._worker.is_alive()
        context.try_shutdown()
        depth._worker.join(5.0)
        assert depth._stop.is_set() and not depth._worker.is_alive()
    finally:
        depth.destroy_node()
