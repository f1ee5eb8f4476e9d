"""EVT 2.0 decoder.

Hand-built words with known answers, rollover, round trip through the small encoder,
streaming over arbitrary packet splits.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evspec_driver.core.codec_errors import (BACKENDS, EventOutOfRangeError,
                                             UnsortedEventsError, numba_kernels)
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.evt2 import Evt2Decoder, decode_evt2, encode_evt2

AVAILABLE_BACKENDS = [name for name in BACKENDS if name == 'numpy' or numba_kernels()]


def CD(polarity, t_low, x, y):
    return (polarity << 28) | (t_low << 22) | (x << 11) | y


def TH(value):
    return (0x8 << 28) | value


def TRIG(t_low, channel, edge):
    return (0xA << 28) | (t_low << 22) | (channel << 8) | edge


def stream(*words):
    return np.array(words, dtype='<u4').tobytes()


def as_tuples(array):
    return [tuple(int(v) for v in e) for e in array]


@pytest.fixture(params=AVAILABLE_BACKENDS)
def backend(request):
    return request.param


def test_cd_time_is_time_high_plus_six_bit_low(backend):
    events, _, stats = decode_evt2(stream(TH(10), CD(1, 5, 300, 200), CD(0, 63, 0, 479)),
                                   backend=backend)
    assert as_tuples(events) == [(645, 300, 200, 1), (703, 0, 479, 0)]
    assert stats.events == 2


def test_cd_before_the_first_time_high_is_dropped(backend):
    events, _, stats = decode_evt2(stream(CD(1, 0, 1, 1), CD(0, 0, 2, 2), TH(1),
                                          CD(1, 1, 3, 3)), backend=backend)
    assert as_tuples(events) == [(65, 3, 3, 1)]
    assert stats.dropped_words == 2


def test_triggers_have_five_bit_channel(backend):
    _, triggers, _ = decode_evt2(stream(TH(2), TRIG(3, 31, 1), TRIG(4, 0, 0)), backend=backend)
    assert as_tuples(triggers) == [(131, 31, 1), (132, 0, 0)]


def test_time_high_wrap_adds_two_to_the_34_us(backend):
    top = (1 << 28) - 1
    events, _, stats = decode_evt2(stream(TH(top), CD(1, 0, 0, 0), TH(0), CD(1, 1, 0, 0),
                                          TH(5), TH(4), CD(0, 0, 1, 1)), backend=backend)
    assert [e[0] for e in as_tuples(events)] == [top << 6, (1 << 34) + 1, (1 << 34) + 256]
    assert stats.time_loops == 1 and stats.time_backwards == 1


def test_skipped_and_unknown_words_are_counted(backend):
    events, _, stats = decode_evt2(stream(TH(0), 0xE << 28, 0xF << 28, 0xD << 28, 0x3 << 28,
                                          0xB << 28, CD(1, 0, 1, 1)), backend=backend)
    assert events.size == 1 and stats.other_words == 3 and stats.unknown_types == 2


def test_events_outside_the_sensor_are_dropped(backend):
    events, _, stats = decode_evt2(stream(TH(0), CD(1, 0, 640, 0), CD(1, 0, 0, 480),
                                          CD(1, 0, 639, 479)), width=640, height=480,
                                   backend=backend)
    assert as_tuples(events) == [(0, 639, 479, 1)]
    assert stats.out_of_bounds == 2


def test_partial_last_word_is_trailing(backend):
    _, _, stats = decode_evt2(stream(TH(0), CD(1, 0, 1, 1)) + b'\x00\x01\x02', backend=backend)
    assert stats.trailing_bytes == 3


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 300),
       cuts=st.lists(st.integers(0, 10**6), max_size=20))
def test_round_trip_and_any_packet_split(seed, n, cuts):
    rng = np.random.default_rng(seed)
    events = np.empty(n, dtype=EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(0, 1 << 30, n))
    events['x'] = rng.integers(0, 2048, n)
    events['y'] = rng.integers(0, 2048, n)
    events['p'] = rng.integers(0, 2, n)
    triggers = np.zeros(3, dtype=TRIGGER_DTYPE)
    triggers['t'] = np.sort(rng.integers(0, 1 << 30, 3))
    triggers['id'] = [0, 7, 31]
    data = encode_evt2(events, triggers)
    cuts = sorted({c % (len(data) + 1) for c in cuts})
    for backend in AVAILABLE_BACKENDS:
        decoded, decoded_triggers, stats = decode_evt2(data, backend=backend)
        assert np.array_equal(decoded, events)
        assert np.array_equal(decoded_triggers, triggers)
        decoder = Evt2Decoder(backend=backend)
        parts = [decoder.decode(data[a:b]) for a, b in zip([0] + cuts, cuts + [len(data)])]
        decoder.finish()
        assert np.array_equal(np.concatenate([p[0] for p in parts]), events)
        assert decoder.stats == stats


def test_encoder_rejects_unsorted_and_unrepresentable_input():
    events = np.zeros(2, dtype=EVENT_DTYPE)
    events['t'] = [5, 4]
    with pytest.raises(UnsortedEventsError):
        encode_evt2(events)
    events['t'] = [0, 1 << 34]
    with pytest.raises(EventOutOfRangeError):
        encode_evt2(events)
