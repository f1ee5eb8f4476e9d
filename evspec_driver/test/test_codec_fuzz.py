"""Fuzzing of the decoders and the header parser.

Random bytes and mutated valid streams must never raise anything but the typed CodecError
family, never hang, always account for every word; numpy and numba backends must agree
exactly on any input.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evspec_driver.core.codec_errors import BACKENDS, CodecError, numba_kernels
from evspec_driver.core.dat import DatDecoder
from evspec_driver.core.events import EVENT_DTYPE
from evspec_driver.core.evt2 import Evt2Decoder, encode_evt2
from evspec_driver.core.evt3 import Evt3Decoder, encode_evt3
from evspec_driver.core.prophesee_header import parse_header

AVAILABLE_BACKENDS = [name for name in BACKENDS if name == 'numpy' or numba_kernels()]
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def valid_stream(encoder, seed, n=300):
    rng = np.random.default_rng(seed)
    events = np.empty(n, dtype=EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(0, 1 << 26, n))
    events['x'] = rng.integers(0, 640, n)
    events['y'] = rng.integers(0, 480, n)
    events['p'] = rng.integers(0, 2, n)
    events['t'][n // 2:n // 2 + 40] = events['t'][n // 2]
    events['y'][n // 2:n // 2 + 40] = 7
    events['p'][n // 2:n // 2 + 40] = 1
    events['x'][n // 2:n // 2 + 40] = np.arange(100, 140)
    return encoder(events)


def mutate(data, seed, flips, cut):
    rng = np.random.default_rng(seed)
    buffer = bytearray(data)
    for position in rng.integers(0, max(len(buffer), 1), flips):
        if buffer:
            buffer[position] = int(rng.integers(0, 256))
    if cut and buffer:
        del buffer[int(rng.integers(0, len(buffer))):]
    return bytes(buffer)


def decode_all(decoder, data, cut_every):
    events, triggers = [], []
    for start in range(0, len(data), cut_every):
        e, t = decoder.decode(data[start:start + cut_every])
        events.append(e)
        triggers.append(t)
    decoder.finish()
    events = np.concatenate(events) if events else np.empty(0, EVENT_DTYPE)
    triggers = np.concatenate(triggers) if triggers else np.empty(0)
    return events, triggers


def check_decoder_on(make_decoder, data, word_bytes, cut_every):
    results = []
    for backend in AVAILABLE_BACKENDS:
        decoder = make_decoder(backend)
        events, triggers = decode_all(decoder, data, cut_every)
        stats = decoder.stats
        assert stats.words == len(data) // word_bytes
        assert stats.trailing_bytes == len(data) % word_bytes
        assert stats.events == events.size and stats.triggers == triggers.size
        if events.size:
            assert events['x'].max() < 640 and events['y'].max() < 480
            assert events['p'].max() <= 1
        results.append((events, triggers, stats))
    for events, triggers, stats in results[1:]:
        assert np.array_equal(events, results[0][0])
        assert np.array_equal(triggers, results[0][1])
        assert stats == results[0][2]


@FUZZ
@given(data=st.binary(max_size=3000), cut_every=st.integers(1, 4000))
def test_evt3_random_bytes(data, cut_every):
    check_decoder_on(lambda b: Evt3Decoder(640, 480, backend=b), data, 2, cut_every)


@FUZZ
@given(seed=st.integers(0, 10**6), flips=st.integers(0, 40), cut=st.booleans(),
       cut_every=st.integers(1, 5000))
def test_evt3_mutated_valid_stream(seed, flips, cut, cut_every):
    data = mutate(valid_stream(encode_evt3, seed), seed, flips, cut)
    check_decoder_on(lambda b: Evt3Decoder(640, 480, backend=b), data, 2, cut_every)


@FUZZ
@given(data=st.binary(max_size=3000), cut_every=st.integers(1, 4000))
def test_evt2_random_bytes(data, cut_every):
    check_decoder_on(lambda b: Evt2Decoder(640, 480, backend=b), data, 4, cut_every)


@FUZZ
@given(seed=st.integers(0, 10**6), flips=st.integers(0, 40), cut=st.booleans(),
       cut_every=st.integers(1, 5000))
def test_evt2_mutated_valid_stream(seed, flips, cut, cut_every):
    data = mutate(valid_stream(encode_evt2, seed), seed, flips, cut)
    check_decoder_on(lambda b: Evt2Decoder(640, 480, backend=b), data, 4, cut_every)


@FUZZ
@given(data=st.binary(max_size=2000), cut_every=st.integers(1, 3000),
       event_type=st.sampled_from([0x00, 0x0C, 0x0E]), version=st.sampled_from([1, 2]))
def test_dat_random_bytes(data, cut_every, event_type, version):
    decoder = DatDecoder(event_type=event_type, version=version, width=640, height=480)
    events, _ = decode_all(decoder, data, cut_every)
    assert decoder.stats.words == len(data) // 8
    assert decoder.stats.trailing_bytes == len(data) % 8
    if events.size:
        assert events['x'].max() < 640 and events['p'].max() <= 1


@FUZZ
@given(data=st.binary(max_size=400), at_end=st.booleans())
def test_header_parser_random_bytes(data, at_end):
    for candidate in (data, b'%' + data, b'% evt 3.0\n' + data, b'% Data file containing CD'
                      b' events\n' + data):
        try:
            header = parse_header(candidate, at_end_of_file=at_end)
        except CodecError:
            continue
        assert 0 < header.data_offset <= len(candidate)
        assert header.format in ('evt3', 'evt2', 'dat')


@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_long_garbage_stream_finishes_quickly(backend):
    data = np.random.default_rng(0).bytes(4 << 20)
    decoder = Evt3Decoder(640, 480, backend=backend)
    decoder.decode(data)
    assert decoder.stats.words == 2 << 20
