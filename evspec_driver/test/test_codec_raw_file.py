"""RAW files and raw_info.

Header parsing, format and geometry detection, chunked vs whole reading, and raw_info on
good and bad files (exit status, one stderr line, JSON last line).
"""

import json

import numpy as np
import pytest

from evspec_driver.core.codec_errors import (CodecError, NotAPropheseeFile, TruncatedInput,
                                             UnsupportedFormat)
from evspec_driver.core.events import EVENT_DTYPE
from evspec_driver.core.evt2 import encode_evt2
from evspec_driver.core.evt3 import encode_evt3
from evspec_driver.core.prophesee_header import parse_header
from evspec_driver.core.raw_file import RawFileReader, open_event_file, read_events, read_raw
from evspec_driver.tools import raw_info

GEN41_HEADER = (b'% Date 2020-09-25 07:48:29\n% evt 3.0\n% integrator_name Prophesee\n'
                b'% plugin_name hal_plugin_gen41_evk3\n')


def scan_events(n=20000, width=1280, height=720, seed=0):
    rng = np.random.default_rng(seed)
    events = np.empty(n, dtype=EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(0, 50_000, n))
    events['x'] = rng.integers(0, width, n)
    events['y'] = rng.integers(0, height, n)
    events['p'] = rng.integers(0, 2, n)
    return events


@pytest.mark.parametrize('header, fmt, size', [
    (b'% evt 3.0\n% plugin_name hal_plugin_gen41_evk3\n', 'evt3', (1280, 720)),
    (b'% evt 2.0\n% plugin_name hal_plugin_gen3_fx3\n', 'evt2', (640, 480)),
    (b'% format EVT3;height=720;width=1280\n% end\n', 'evt3', (1280, 720)),
    (b'% format EVT2\n% geometry 640x480\n', 'evt2', (640, 480)),
    (b'% evt 3.0\n% geometry 320x320\n% plugin_name hal_plugin_gen41_evk3\n', 'evt3',
     (320, 320)),
    (b'% plugin_name hal_plugin_gen31_fx3\n', 'evt2', (640, 480)),
    (b'% evt 3.0\n', 'evt3', (None, None)),
])
def test_format_and_geometry_come_from_the_header(header, fmt, size):
    parsed = parse_header(header + b'\x00\x80', at_end_of_file=True)
    assert parsed.format == fmt
    assert (parsed.width, parsed.height) == size
    assert parsed.data_offset == len(header)


def test_header_stops_at_end_line_and_at_binary_data_starting_with_percent():
    parsed = parse_header(b'% evt 3.0\n% end\n% not header\n', at_end_of_file=True)
    assert parsed.lines == ('% evt 3.0', '% end') and parsed.data_offset == 16
    data = b'% evt 3.0\n' + b'%\x80\x01\x02\n'
    assert parse_header(data, at_end_of_file=True).data_offset == 10


@pytest.mark.parametrize('data, error', [
    (b'', NotAPropheseeFile),
    (b'hello world\n', NotAPropheseeFile),
    (b'\x00\x80\x01\x60', NotAPropheseeFile),
    (b'% evt 3.0\n% plugin_na', TruncatedInput),
    (b'% evt 2.1\n', UnsupportedFormat),
    (b'% format EVT21;height=720;width=1280\n', UnsupportedFormat),
    (b'% Date 2020\n% serial 1\n', UnsupportedFormat),
    (b'% evt 3.0\n% geometry huge\n', UnsupportedFormat),
])
def test_bad_headers_raise_typed_errors(data, error):
    with pytest.raises(error):
        parse_header(data, at_end_of_file=True)
    assert issubclass(error, CodecError) and issubclass(error, ValueError)


@pytest.mark.parametrize('fmt', ['evt3', 'evt2'])
def test_chunked_reading_equals_whole_file(tmp_path, fmt):
    events = scan_events()
    if fmt == 'evt3':
        payload, header = encode_evt3(events), GEN41_HEADER
    else:
        payload, header = encode_evt2(events), b'% evt 2.0\n% geometry 1280x720\n'
    path = tmp_path / f'{fmt}.raw'
    path.write_bytes(header + payload)
    whole = read_raw(path)
    assert whole.header.format == fmt
    assert np.array_equal(whole.events, events)
    reader = RawFileReader(path, chunk_bytes=4099)
    chunks = list(reader)
    assert len(chunks) > 5
    assert np.array_equal(np.concatenate([c[0] for c in chunks]), events)
    assert reader.stats.trailing_bytes == 0
    assert np.array_equal(read_events(path).events, events)


def test_geometry_override_drops_outside_events(tmp_path):
    path = tmp_path / 'a.raw'
    path.write_bytes(GEN41_HEADER + encode_evt3(scan_events()))
    reader = open_event_file(path, width=640, height=480)
    events = np.concatenate([c[0] for c in reader])
    assert events['x'].max() < 640 and events['y'].max() < 480
    assert reader.stats.out_of_bounds == 20000 - events.size > 0


def test_reader_rejects_dat_and_bad_chunk_size(tmp_path):
    path = tmp_path / 'a.raw'
    path.write_bytes(GEN41_HEADER)
    with pytest.raises(CodecError):
        RawFileReader(path, chunk_bytes=2)
    dat = tmp_path / 'b.dat'
    dat.write_bytes(b'% Data file containing CD events\n\x0c\x08')
    with pytest.raises(UnsupportedFormat):
        RawFileReader(dat)


# -- raw_info -----------------------------------------------------------------------------------

def run_raw_info(capsys, *args):
    status = raw_info.main([str(a) for a in args])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_raw_info_prints_json_last(tmp_path, capsys):
    events = scan_events(n=1000)
    path = tmp_path / 'a.raw'
    path.write_bytes(GEN41_HEADER + encode_evt3(events))
    status, out, err = run_raw_info(capsys, path, '--chunk-mib', '0.001')
    assert status == 0 and err == ''
    report = json.loads(out.strip().splitlines()[-1])
    assert report['count'] == 1000
    assert report['on'] == int(events['p'].sum())
    assert report['t_first'] == int(events['t'][0]) and report['t_last'] == int(events['t'][-1])
    assert report['sum_x'] == int(events['x'].astype(np.int64).sum())
    assert report['sum_t_mod_1e9'] == int(events['t'].sum()) % 10**9
    assert (report['format'], report['width'], report['height']) == ('evt3', 1280, 720)
    assert report['first_events_t_x_y_p'] == [[int(v) for v in e] for e in events[:3]]
    assert report['last_events_t_x_y_p'] == [[int(v) for v in e] for e in events[-3:]]
    assert report['dropped_words'] == 0 and 'decode_s' in report


def test_raw_info_on_empty_event_stream(tmp_path, capsys):
    path = tmp_path / 'a.raw'
    path.write_bytes(GEN41_HEADER)
    status, out, _ = run_raw_info(capsys, path)
    report = json.loads(out.strip().splitlines()[-1])
    assert status == 0 and report['count'] == 0 and report['t_first'] is None


@pytest.mark.parametrize('content, words', [
    (b'', 'empty'), (b'PK\x03\x04 zip file', "no Prophesee '%' header"),
    (b'% evt 3.0\n% plug', 'ends inside its header'), (b'% evt 4.0\n', 'evt 4.0'),
])
def test_raw_info_on_bad_files_fails_with_one_clear_line(tmp_path, capsys, content, words):
    path = tmp_path / 'bad.raw'
    path.write_bytes(content)
    status, out, err = run_raw_info(capsys, path)
    assert status == 2 and out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and words in lines[0]


def test_raw_info_on_missing_file(tmp_path, capsys):
    status, _, err = run_raw_info(capsys, tmp_path / 'nope.raw')
    assert status == 2 and 'nope.raw' in err and len(err.strip().splitlines()) == 1


def test_raw_info_on_truncated_file_reports_and_exits_nonzero(tmp_path, capsys):
    path = tmp_path / 'cut.raw'
    path.write_bytes(GEN41_HEADER + encode_evt3(scan_events(n=100)) + b'\x07')
    status, out, err = run_raw_info(capsys, path)
    assert status == 1
    assert json.loads(out.strip().splitlines()[-1])['trailing_bytes'] == 1
    assert len(err.strip().splitlines()) == 1 and 'truncated' in err and str(path) in err


def test_raw_info_on_garbage_payload_counts_instead_of_crashing(tmp_path, capsys):
    path = tmp_path / 'garbage.raw'
    path.write_bytes(GEN41_HEADER + np.random.default_rng(1).bytes(100_000))
    status, out, _ = run_raw_info(capsys, path)
    report = json.loads(out.strip().splitlines()[-1])
    assert status == 0
    assert report['dropped_words'] + report['unknown_types'] + report['out_of_bounds'] > 0
