"""raw_to_bag / bag_to_raw / rig_sim --bag: round trips, independent MCAP readers, bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evspec_driver.core.bags import BagReader, deserialize
from evspec_driver.core.events import EVENT_DTYPE
from evspec_driver.core.evt3 import Evt3Encoder
from evspec_driver.core.raw_file import read_events
from evspec_driver.core.raw_writer import RawWriter
from evspec_driver.tools.raw_to_bag import bag_to_raw, raw_to_bag

SHARED = Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data' / 'prophesee'


def _synthetic_raw(path, count=40_000, span_us=30_000):
    rng = np.random.default_rng(11)
    events = np.zeros(count, EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(500, 500 + span_us, count))
    events['x'], events['y'] = rng.integers(0, 640, count), rng.integers(0, 480, count)
    events['p'] = rng.integers(0, 2, count)
    with RawWriter(path, 640, 480) as writer:
        writer.write(Evt3Encoder(640, 480).encode(events))
    return events


def test_raw_to_bag_and_back_is_exact(tmp_path):
    events = _synthetic_raw(tmp_path / 'in.raw')
    summary = raw_to_bag(tmp_path / 'in.raw', tmp_path / 'bag', packet_us=1000)
    assert summary['events'] == events.size and 28 <= summary['packets'] <= 32
    with BagReader(tmp_path / 'bag') as reader:
        stamps = [ns for _, _, ns, _ in reader.messages()]
        first = deserialize(next(reader.messages())[3], 'evspec_msgs/msg/EventPacket')
    assert stamps == sorted(stamps)
    # the first packet starts at its first time word: the TIME_HIGH before the first event
    assert stamps[0] <= int(events['t'][0]) * 1000 < stamps[0] + 4096 * 1000
    assert first.header.stamp.sec * 10**9 + first.header.stamp.nanosec == stamps[0]
    bag_to_raw(tmp_path / 'bag', tmp_path / 'out.raw')
    assert np.array_equal(read_events(tmp_path / 'out.raw').events, events)


@pytest.mark.skipif(not (SHARED / 'evt2_sample.raw').exists(),
                    reason='../shared/data/prophesee not present')
def test_real_evt2_recording_converts_to_an_evt3_bag_without_loss(tmp_path):
    summary = raw_to_bag(SHARED / 'evt2_sample.raw', tmp_path / 'bag')
    assert summary['events'] == 539481 and summary['format'] == 'evt2'
    bag_to_raw(tmp_path / 'bag', tmp_path / 'out.raw')
    original = read_events(SHARED / 'evt2_sample.raw').events
    again = read_events(tmp_path / 'out.raw').events
    order = np.argsort(original['t'], kind='stable')
    assert np.array_equal(again, original[order])


def test_bags_open_with_the_independent_mcap_ros2_reader(tmp_path):
    """The mcap library decodes our messages from the schemas embedded in the file alone."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    _synthetic_raw(tmp_path / 'in.raw', count=5000)
    raw_to_bag(tmp_path / 'in.raw', tmp_path / 'bag')
    mcap_file = next((tmp_path / 'bag').glob('*.mcap'))
    with mcap_file.open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = [(schema.name, message.encoding)
                   for schema, _, _, message in reader.iter_decoded_messages()]
    assert decoded and {name for name, _ in decoded} == {'evspec_msgs/msg/EventPacket'}
    assert {encoding for _, encoding in decoded} == {'evt3'}


def test_rig_sim_bag_describes_its_projector_schedule(tmp_path):
    result = subprocess.run([sys.executable, '-m', 'evspec_driver.tools.rig_sim', '--scene',
                             'plane', '--frames', '4', '--roi', '0,0,160,120', '--out',
                             str(tmp_path / 'sim'), '--bag', str(tmp_path / 'bag'), '--at',
                             '2:mode=FLASH,band=G', '--no-progress'],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    with BagReader(tmp_path / 'bag') as reader:
        topics = {t.name: t.count for t in reader.topics()}
        states = [deserialize(cdr, t) for _, t, _, cdr in reader.messages(['/rig_state'])]
    assert topics['/camera_info'] == 1 and topics['/projector/camera_info'] == 1
    assert [(s.projector_mode, s.band_name) for s in states] == [(1, ''), (2, 'G')]
    assert states[1].effective_time_us == 2 * 16667
    assert summary['bag'] == str(tmp_path / 'bag')


@pytest.mark.parametrize('tool, make_args, expected', [
    ('main_raw_to_bag', lambda d: [str(d / 'missing.raw'), str(d / 'b')], 'missing.raw'),
    ('main_raw_to_bag', lambda d: [str(d / 'garbage.raw'), str(d / 'b')], 'garbage.raw'),
    ('main_raw_to_bag', lambda d: [str(d / 'ok.raw'), str(d / 'exists')], 'already exists'),
    ('main_bag_to_raw', lambda d: [str(d / 'nobag'), str(d / 'o.raw')], 'nobag'),
])
def test_conversion_tools_fail_with_one_clear_line(tool, make_args, expected, tmp_path, capsys):
    from evspec_driver.tools import raw_to_bag as tools
    (tmp_path / 'garbage.raw').write_bytes(b'\x13\x37' * 100)
    _synthetic_raw(tmp_path / 'ok.raw', count=100)
    (tmp_path / 'exists').mkdir()
    assert getattr(tools, tool)(make_args(tmp_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0]
