"""DAT: record layout, header, round trip through encode_dat, bad records, truncation."""

import numpy as np
import pytest

from evspec_driver.core.codec_errors import (CodecError, EventOutOfRangeError, TruncatedInput,
                                             UnsupportedFormat)
from evspec_driver.core.dat import DatDecoder, DatFileReader, encode_dat, read_dat
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.raw_file import open_event_file, read_events


def make_events(t, x, y, p):
    events = np.empty(len(t), dtype=EVENT_DTYPE)
    events['t'], events['x'], events['y'], events['p'] = t, x, y, p
    return events


def test_record_bit_layout_is_openeb_event2d():
    record = np.array([(123, 5 | (7 << 14) | (1 << 28))], dtype=[('t', '<u4'), ('d', '<u4')])
    events, triggers = DatDecoder().decode(record.tobytes())
    assert events.tolist() == [(123, 5, 7, 1)] and triggers.size == 0


def test_version_1_layout():
    record = np.array([(9, 300 | (200 << 9) | (1 << 17))], dtype=[('t', '<u4'), ('d', '<u4')])
    events, _ = DatDecoder(version=1).decode(record.tobytes())
    assert events.tolist() == [(9, 300, 200, 1)]


def test_file_round_trip_and_chunked_reading(tmp_path):
    rng = np.random.default_rng(4)
    n = 5000
    events = make_events(np.sort(rng.integers(0, 2**32, n)), rng.integers(0, 640, n),
                         rng.integers(0, 480, n), rng.integers(0, 2, n))
    path = tmp_path / 'cd.dat'
    path.write_bytes(encode_dat(events, width=640, height=480, date='2024-01-01 00:00:00'))
    recording = read_dat(path)
    assert np.array_equal(recording.events, events)
    assert recording.header.width == 640 and recording.header.height == 480
    assert recording.header.lines[0] == '% Data file containing CD events'
    reader = DatFileReader(path, chunk_bytes=1003)      # not a multiple of 8 on purpose
    chunks = list(reader)
    assert len(chunks) > 10
    assert np.array_equal(np.concatenate([c[0] for c in chunks]), events)
    assert np.array_equal(read_events(path).events, events)


def test_trigger_file(tmp_path):
    triggers = np.zeros(3, dtype=TRIGGER_DTYPE)
    triggers['t'] = [1, 2, 3]
    triggers['id'] = [0, 5, 63]
    triggers['p'] = [1, 0, 1]
    path = tmp_path / 'trig.dat'
    path.write_bytes(encode_dat(triggers=triggers))
    recording = read_events(path)
    assert recording.events.size == 0
    assert np.array_equal(recording.triggers, triggers)


def test_bad_polarity_and_outside_events_are_counted(tmp_path):
    good = make_events([1, 2, 3], [1, 700, 2], [1, 1, 500], [1, 0, 1])
    data = bytearray(encode_dat(good, width=640, height=480))
    data += np.array([(4, 1 | (1 << 14) | (5 << 28))], dtype='<u4, <u4').tobytes()
    path = tmp_path / 'bad.dat'
    path.write_bytes(bytes(data) + b'\x01\x02\x03')
    reader = open_event_file(path)
    events = np.concatenate([c[0] for c in reader])
    assert events.tolist() == [(1, 1, 1, 1)]
    assert reader.stats.out_of_bounds == 2
    assert reader.stats.invalid_events == 1
    assert reader.stats.trailing_bytes == 3


@pytest.mark.parametrize('tail, error', [
    (b'', TruncatedInput), (b'\x0c', TruncatedInput), (b'\x0c\x10', UnsupportedFormat),
    (b'\x07\x08', UnsupportedFormat),
])
def test_bad_type_or_size_bytes(tmp_path, tail, error):
    path = tmp_path / 'x.dat'
    path.write_bytes(b'% Data file containing CD events\n% Version 2\n' + tail)
    with pytest.raises(error):
        open_event_file(path)


def test_encoder_checks_ranges():
    with pytest.raises(EventOutOfRangeError):
        encode_dat(make_events([-1], [0], [0], [0]))
    with pytest.raises(CodecError):
        encode_dat()
