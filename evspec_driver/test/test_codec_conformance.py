"""Real-file conformance of the RAW decoders.

Two recordings made by real Prophesee sensors must decode to the values in
``expected.json`` (OpenEB semantics), through raw_info and through the readers.

The recordings live outside the repository, in ``<repo>/../shared/data/prophesee`` (or
``$EVSPEC_PROPHESEE_DATA``); without them these tests skip.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from evspec_driver.core.codec_errors import BACKENDS, numba_kernels
from evspec_driver.core.raw_file import RawFileReader, read_events
from evspec_driver.tools import raw_info

AVAILABLE_BACKENDS = [name for name in BACKENDS if name == 'numpy' or numba_kernels()]
SUMMARY_KEYS = ('count', 'on', 't_first', 't_last', 'x_max', 'y_max', 'sum_x', 'sum_y',
                'sum_t_mod_1e9')


def prophesee_data_dir():
    from_env = os.environ.get('EVSPEC_PROPHESEE_DATA')
    if from_env:
        return Path(from_env)
    # test/ -> evspec_driver (package) -> repo root; the data sit beside the repository.
    return Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data' / 'prophesee'


DATA_DIR = prophesee_data_dir()
EXPECTED_PATH = DATA_DIR / 'expected.json'
pytestmark = pytest.mark.skipif(
    not EXPECTED_PATH.is_file(),
    reason=f'real Prophesee recordings not found at {DATA_DIR} (set EVSPEC_PROPHESEE_DATA)')


def expected_for(name):
    return json.loads(EXPECTED_PATH.read_text())[name]


FILES = ['evt3_sample.raw', 'evt2_sample.raw']


@pytest.mark.parametrize('name', FILES)
@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_raw_info_matches_expected(name, backend, capsys):
    expected = expected_for(name)
    status = raw_info.main([str(DATA_DIR / name), '--backend', backend])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert status == 0
    for key in SUMMARY_KEYS:
        assert report[key] == expected[key], key
    assert report['header'] == expected['header']
    assert report['first_events_t_x_y_p'] == expected['first_events_t_x_y_p']
    assert report['last_events_t_x_y_p'] == expected['last_events_t_x_y_p']
    assert report['dropped_words'] == report['unknown_types'] == report['trailing_bytes'] == 0


@pytest.mark.parametrize('name', FILES)
def test_small_chunks_give_the_same_events(name):
    whole = read_events(DATA_DIR / name).events
    reader = RawFileReader(DATA_DIR / name, chunk_bytes=1001 * 4 + 2)
    chunked = np.concatenate([events for events, _ in reader])
    assert np.array_equal(chunked, whole)
    expected = expected_for(name)
    assert whole.size == expected['count']
    assert [list(map(int, e)) for e in whole[:3]] == expected['first_events_t_x_y_p']


def test_evt3_sample_keeps_its_true_duration():
    """8.8 ms of data, not the 54 ms a decoder gets by treating a smaller TIME_LOW as a wrap."""
    events = read_events(DATA_DIR / 'evt3_sample.raw').events
    assert events['t'][-1] - events['t'][0] == 8801
    assert np.all(np.diff(events['t']) > -4096)
