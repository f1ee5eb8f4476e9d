"""The sample recordings of ``bags/``: present, small, self-consistent, decodable, reproducible.

Each bag's README says what these tests expect of it. Times: bag time = header stamp =
``BASE_TIME_NS`` + sensor time (packets: the end of their last microsecond).
"""

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import yaml

from evspec_driver.core.bags import BagReader, deserialize
from evspec_driver.core.biases import DEFAULT_BIASES, DENSE_SCENE_BIAS_DIFF_OFF
from evspec_driver.core.event_sources import (PROJECTOR_FLASH, PROJECTOR_OFF, PROJECTOR_SCAN,
                                              BagEventSource, BagPacket, RigSnapshot,
                                              snapshot_from_rig_state)
from evspec_driver.core.evt3 import Evt3Decoder

BAGS = Path(__file__).resolve().parents[2] / 'bags'
NAMES = ('masoala_canopy', 'lab_panels')
BUDGET_BYTES = 40_000_000
BASE_TIME_NS = 1_750_000_000 * 1_000_000_000
FRAME_ID = 'evspec_camera_optical_frame'
# the canopy is recorded with the OFF threshold raised (bags/generate_bags.py, CanopyConfig:
# Gen3.1's default backs the readout up in a dense canopy scan), the lab with the defaults
CANOPY_BIASES = dict(DEFAULT_BIASES, bias_diff_off=DENSE_SCENE_BIAS_DIFF_OFF)
OPERATING_BIASES = {'masoala_canopy': CANOPY_BIASES, 'lab_panels': DEFAULT_BIASES}
LATCHED = ('reliable', 'transient_local')
EXPECTED_TOPICS = {
    'masoala_canopy': {'/events': 'evspec_msgs/msg/EventPacket',
                       '/rig_state': 'evspec_msgs/msg/RigState',
                       '/camera_info': 'sensor_msgs/msg/CameraInfo',
                       '/projector/camera_info': 'sensor_msgs/msg/CameraInfo',
                       '/ground_truth/depth': 'sensor_msgs/msg/Image',
                       '/ground_truth/labels': 'sensor_msgs/msg/Image',
                       '/ground_truth/reflectance': 'sensor_msgs/msg/Image',
                       '/ground_truth/rgb': 'sensor_msgs/msg/Image'},
    'lab_panels': {'/events': 'evspec_msgs/msg/EventPacket',
                   '/rig_state': 'evspec_msgs/msg/RigState',
                   '/camera_info': 'sensor_msgs/msg/CameraInfo',
                   '/projector/camera_info': 'sensor_msgs/msg/CameraInfo',
                   '/ground_truth/depth': 'sensor_msgs/msg/Image',
                   '/ground_truth/labels': 'sensor_msgs/msg/Image',
                   '/ground_truth/reflectance': 'sensor_msgs/msg/Image'},
}
CANOPY_LEVELS = tuple(int(v) for v in np.round(np.linspace(1800, 975, 30)))
LAB_LEVELS = tuple(int(v) for v in np.round(np.linspace(1700, 1150, 40)))
LAB_BANDS = ('NIR650', 'NIR675', 'NIR700', 'NIR750', 'NIR800', 'NIR850')


def _mcap(name):
    return BAGS / name / f'{name}.mcap'


def _metadata(name):
    with open(BAGS / name / 'metadata.yaml') as stream:
        return yaml.safe_load(stream)['rosbag2_bagfile_information']


class _Recording:
    """Every message of a bag, deserialised once: states, packet headers, decoded events."""

    def __init__(self, name):
        self.name = name
        self.states, self.packets, self.truth, self.infos = [], [], {}, {}
        self.times = {}
        self.triggers = []
        self.event_count = 0
        self.scan_events = []
        decoder = Evt3Decoder(width=640, height=480)
        last_t = -1
        with BagReader(BAGS / name) as reader:
            self.topics = {t.name: t for t in reader.topics()}
            self.start_ns, self.end_ns = reader.start_time_ns, reader.end_time_ns
            for topic, msgtype, stamp_ns, cdr in reader.messages():
                msg = deserialize(cdr, msgtype)
                self.times.setdefault(topic, []).append(stamp_ns)
                header_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                assert header_ns == stamp_ns, (topic, header_ns, stamp_ns)
                if topic == '/rig_state':
                    assert msg.header.frame_id == FRAME_ID
                    self.states.append(snapshot_from_rig_state(msg))
                elif topic == '/events':
                    events, triggers = decoder.decode(np.asarray(msg.events).view('<u2'))
                    if events.size:
                        t = events['t']
                        assert t[0] >= last_t and np.all(np.diff(t) >= 0), \
                            f'{name}: event times go backwards in packet {msg.seq}'
                        last_t = int(t[-1])
                        assert int(events['x'].max()) < 640 and int(events['y'].max()) < 480
                        assert (stamp_ns - BASE_TIME_NS) // 1000 == \
                            max(last_t, int(triggers['t'].max()) if triggers.size else -1) + 1
                    self.event_count += int(events.size)
                    self.triggers.extend(int(t) for t in triggers['t'][triggers['p'] == 1])
                    self.packets.append((int(msg.seq), msg.header.frame_id, msg.encoding,
                                         int(msg.width), int(msg.height), int(events.size),
                                         int(events['t'][0]) if events.size else -1))
                elif topic.startswith('/ground_truth/'):
                    self.truth.setdefault(topic, []).append((stamp_ns, msg))
                else:
                    self.infos[topic] = msg
        self.decoder_stats = decoder.stats.as_dict()


_CACHE = {}


def recording(name):
    if name not in _CACHE:
        _CACHE[name] = _Recording(name)
    return _CACHE[name]


def image_array(msg):
    """(H, W[, C]) numpy view of a sensor_msgs/Image of this bag (32FC<n>, mono8, rgb8)."""
    if msg.encoding.startswith('32FC'):
        dtype, channels = np.dtype('<f4'), int(msg.encoding[4:])
    else:
        dtype, channels = np.dtype(np.uint8), {'mono8': 1, 'rgb8': 3}[msg.encoding]
    assert msg.step == msg.width * channels * dtype.itemsize and not msg.is_bigendian
    array = np.frombuffer(np.asarray(msg.data).tobytes(), dtype).reshape(
        msg.height, msg.width, channels)
    return array[..., 0] if channels == 1 else array


def sweeps_of(states):
    """Group rig states by sweep id (> 0): {sweep_id: [RigSnapshot, ...]} in order."""
    out = {}
    for state in states:
        if state.sweep_id:
            out.setdefault(state.sweep_id, []).append(state)
    return out


# ------------------------------------------------------------------------------ files


def test_bags_exist_and_fit_the_size_budget():
    total = sum(p.stat().st_size for p in BAGS.rglob('*')
                if p.is_file() and '__pycache__' not in p.parts)
    assert total <= BUDGET_BYTES, f'bags/ holds {total / 1e6:.1f} MB > 40 MB'
    for name in NAMES:
        files = sorted(p.name for p in (BAGS / name).iterdir())
        assert files == ['README.md', f'{name}.mcap', 'metadata.yaml'], files
    assert (BAGS / 'generate_bags.py').is_file() and (BAGS / 'README.md').is_file()


@pytest.mark.parametrize('name', NAMES)
def test_metadata_yaml_is_rosbag2_and_matches_the_mcap(name):
    from mcap.reader import make_reader
    meta = _metadata(name)
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['relative_file_paths'] == [f'{name}.mcap']
    assert meta['compression_format'] == '' and meta['compression_mode'] == ''
    assert meta['files'][0]['path'] == f'{name}.mcap'
    with open(_mcap(name), 'rb') as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
        channels = {c.id: c.topic for c in summary.channels.values()}
        counts = {channels[i]: n for i, n in summary.statistics.channel_message_counts.items()}
        seen = {}
        for _, channel, _ in reader.iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
        start, end = summary.statistics.message_start_time, summary.statistics.message_end_time
    assert seen == counts
    listed = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert {k: t['topic_metadata']['type'] for k, t in listed.items()} == EXPECTED_TOPICS[name]
    assert {k: t['message_count'] for k, t in listed.items()} == counts
    assert meta['message_count'] == sum(counts.values()) == meta['files'][0]['message_count']
    assert meta['starting_time']['nanoseconds_since_epoch'] == start == BASE_TIME_NS
    assert meta['duration']['nanoseconds'] == end - start == \
        meta['files'][0]['duration']['nanoseconds']
    for topic, entry in listed.items():
        topic_meta = entry['topic_metadata']
        assert topic_meta['serialization_format'] == 'cdr'
        assert topic_meta['type_description_hash'].startswith('RIHS01_')
        (qos,) = topic_meta['offered_qos_profiles']
        kind = ('best_effort', 'volatile') if topic == '/events' else LATCHED
        assert (qos['reliability'], qos['durability']) == kind, topic
        assert qos['history'] == 'keep_last'
        assert qos['depth'] == {'/events': 100, '/rig_state': 16}.get(topic, 1)


# ----------------------------------------------------------------------------- contents


@pytest.mark.parametrize('name', NAMES)
def test_every_message_deserialises_and_events_decode_cleanly(name):
    rec = recording(name)
    assert set(rec.topics) == set(EXPECTED_TOPICS[name])
    for topic, info in rec.topics.items():
        assert len(rec.times[topic]) == info.count
    stats = rec.decoder_stats
    for key in ('dropped_words', 'out_of_bounds', 'invalid_events', 'time_backwards',
                'trailing_bytes', 'unknown_types'):
        assert stats.get(key, 0) == 0, (key, stats)
    seqs = [p[0] for p in rec.packets]
    assert seqs == list(range(len(seqs)))                         # no packet lost
    assert {p[1:5] for p in rec.packets} == {(FRAME_ID, 'evt3', 640, 480)}
    assert all(np.diff(rec.times['/events']) >= 0)
    assert rec.times['/camera_info'] == [BASE_TIME_NS]
    assert rec.infos['/camera_info'].header.frame_id == FRAME_ID
    assert rec.infos['/projector/camera_info'].header.frame_id == \
        'evspec_projector_optical_frame'
    assert (rec.infos['/camera_info'].width, rec.infos['/camera_info'].height) == (640, 480)
    times = [s.effective_time_us for s in rec.states]
    assert times == sorted(times) and times[0] == 0
    assert rec.states[0].biases == OPERATING_BIASES[name]


def test_canopy_scans_come_with_triggers_and_events():
    rec = recording('masoala_canopy')
    scans = [s for s in rec.states if s.projector_mode == PROJECTOR_SCAN]
    assert scans[0].effective_time_us == 0 and scans[0].band_name == ''   # white scan
    sweep_start = next(s.effective_time_us for s in rec.states if s.sweep_id == 1)
    sweep_end = scans[-1].effective_time_us
    before = [t for t in rec.triggers if t < sweep_start]
    after = [t for t in rec.triggers if t >= sweep_end]
    assert len(before) == 6 and len(after) == 1                  # 6 scans, then 1 after
    assert np.allclose(np.diff(before), 16667, atol=1)           # one trigger per frame
    first_events = [p for p in rec.packets if p[6] >= 0 and p[6] < sweep_start]
    assert sum(p[5] for p in first_events) > 6 * 250_000         # ~1 event per lit pixel
    assert len(rec.triggers) == 6 + 180 + 1                      # + one per flash


def test_canopy_rig_state_describes_the_rgb_sweep():
    rec = recording('masoala_canopy')
    (states,) = sweeps_of(rec.states).values()
    steps = [s for s in states if s.sweep_step >= 0]
    assert [(s.band_name, s.sweep_band_index) for s in steps] == \
        [(b, i) for i, b in enumerate('RGB') for _ in CANOPY_LEVELS]
    assert [s.biases['bias_pr'] for s in steps] == list(CANOPY_LEVELS) * 3
    assert [s.sweep_step for s in steps] == list(range(30)) * 3
    assert all(s.projector_mode == PROJECTOR_FLASH and s.biases['bias_fo'] == 1800 and
               s.biases['bias_diff_on'] == 1800 for s in steps)
    wavelengths = {s.band_name: s.wavelength_nm for s in steps}
    assert wavelengths == {'R': 638.0, 'G': 520.0, 'B': 450.0}
    # two flashes (triggers) per step, none straddling a change
    edges = [s.effective_time_us for s in steps] + [states[-1].effective_time_us]
    per_step = np.histogram(rec.triggers, bins=np.array(edges) - 0.5)[0]
    assert set(per_step.tolist()) == {2}
    final = rec.states[-1]
    assert final.projector_mode == PROJECTOR_SCAN and final.biases == CANOPY_BIASES


def test_lab_rig_state_describes_twenty_windowed_nir_sweeps():
    rec = recording('lab_panels')
    sweeps = sweeps_of(rec.states)
    assert sorted(sweeps) == list(range(1, 21))
    for sweep_id, states in sweeps.items():
        steps = [s for s in states if s.sweep_step >= 0]
        assert [s.band_name for s in steps] == [b for b in LAB_BANDS for _ in LAB_LEVELS]
        assert [s.biases['bias_pr'] for s in steps] == list(LAB_LEVELS) * 6
        assert all(s.biases['bias_diff_on'] == 1000 and s.biases['bias_diff_off'] == 0 and
                   s.biases['bias_refr'] == 1300 for s in steps)
        edges = [s.effective_time_us for s in steps] + [states[-1].effective_time_us]
        assert set(np.histogram(rec.triggers, bins=np.array(edges) - 0.5)[0].tolist()) == {1}
        assert states[-1].projector_mode == PROJECTOR_OFF and states[-1].biases == DEFAULT_BIASES
    assert len(rec.triggers) == 20 * 6 * 40
    assert rec.states[-1].effective_time_us > 1 << 24           # past one EVT 3.0 rollover


def test_ground_truth_images():
    rec = recording('masoala_canopy')
    (_, depth_msg), = rec.truth['/ground_truth/depth']
    depth = image_array(depth_msg)
    labels = image_array(rec.truth['/ground_truth/labels'][0][1])
    reflectance = image_array(rec.truth['/ground_truth/reflectance'][0][1])
    rgb = image_array(rec.truth['/ground_truth/rgb'][0][1])
    assert depth.shape == labels.shape == (480, 640) and reflectance.shape == (480, 640, 3)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert 0.5 < float(np.nanmedian(depth[labels > 0])) < 1.5
    fractions = np.bincount(labels.ravel(), minlength=3) / labels.size
    assert set(np.unique(labels)) <= {0, 1, 2}
    assert 0.25 <= fractions[0] <= 0.55 and 0.35 <= fractions[1] <= 0.60 and \
        0.05 <= fractions[2] <= 0.15                          # DESIGN §5 canopy ranges
    leaf = reflectance[labels == 1]
    assert np.median(leaf[:, 1]) > 2 * np.median(leaf[:, 0])   # leaves: green > red
    lab = recording('lab_panels')
    stamps = [t for t, _ in lab.truth['/ground_truth/reflectance']]
    assert len(stamps) == 3 and stamps[0] == BASE_TIME_NS     # flat field, chart, panels
    flat = image_array(lab.truth['/ground_truth/reflectance'][0][1])
    assert flat.shape == (480, 640, 6) and np.allclose(flat[240, 320], 0.99)


# ------------------------------------------------------------------------------ readers


def test_driver_readers_replay_the_compressed_bags(tmp_path):
    from evspec_driver.tools.raw_to_bag import bag_to_raw
    source = BagEventSource(BAGS / 'lab_panels')
    kinds = {BagPacket: 0, RigSnapshot: 0}
    for _, item in source.items():
        kinds[type(item)] += 1
    source.close()
    rec = recording('lab_panels')
    assert kinds == {BagPacket: len(rec.packets), RigSnapshot: len(rec.states)}
    summary = bag_to_raw(BAGS / 'lab_panels', tmp_path / 'lab.raw')
    assert summary['events'] == rec.event_count and summary['bad_packets'] == 0


# ------------------------------------------------------------------------------ generator


def _generator():
    spec = importlib.util.spec_from_file_location('generate_bags', BAGS / 'generate_bags.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _stream_summary(bag):
    """Per topic: message count; rig_state / ground truth exactly; events in total."""
    from evspec_driver.core.packets import evt3_event_count
    out = {'events': 0, 'exact': {}}
    with BagReader(bag) as reader:
        out['counts'] = {t.name: t.count for t in reader.topics()}
        for topic, msgtype, timestamp, cdr in reader.messages():
            if topic == '/events':
                msg = deserialize(cdr, msgtype)
                out['events'] += evt3_event_count(np.asarray(msg.events).view('<u2'))[0]
            elif topic in ('/rig_state', '/ground_truth/labels', '/camera_info'):
                out['exact'].setdefault(topic, []).append((timestamp, bytes(cdr)))
    return out


def test_generator_reproduces_the_canopy_bag(tmp_path):
    """Byte for byte on the machines the bag was made on; message for message elsewhere.

    Another CPU may round Open3D's ray casting or a numba kernel differently in the last
    bit, moving a handful of events: then the rig states, labels and camera info must be
    identical and the event count within 0.1 %.
    """
    info = _generator().generate('masoala_canopy', tmp_path)
    made, committed = tmp_path / 'masoala_canopy', BAGS / 'masoala_canopy'
    assert info['counts'] == {t: i.count for t, i in recording('masoala_canopy').topics.items()}
    same = all(hashlib.sha256((made / f).read_bytes()).digest() ==
               hashlib.sha256((committed / f).read_bytes()).digest()
               for f in ('masoala_canopy.mcap', 'metadata.yaml'))
    if same:
        return
    ours, theirs = _stream_summary(made), _stream_summary(committed)
    assert ours['counts'] == theirs['counts']
    assert ours['exact'] == theirs['exact'], 'rig_state / labels / camera_info differ'
    assert abs(ours['events'] - theirs['events']) <= 1e-3 * theirs['events']


def test_generator_script_is_lint_clean():
    from evspec_driver.testing import flake8_errors, pep257_errors
    assert flake8_errors(BAGS) == []
    assert pep257_errors(BAGS) == 0


def test_qos_override_file_gives_rig_state_the_driver_history():
    import yaml
    from evspec_driver.ros_utils import RIG_STATE_DEPTH
    with open(BAGS / 'qos_overrides.yaml') as stream:
        overrides = yaml.safe_load(stream)
    assert overrides == {'/rig_state': {'reliability': 'reliable',
                                        'durability': 'transient_local',
                                        'history': 'keep_last', 'depth': RIG_STATE_DEPTH}}
