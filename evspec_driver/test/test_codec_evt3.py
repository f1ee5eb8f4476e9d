"""EVT 3.0 decoder and encoder.

Hand-built word streams with known answers, round trips, rollover, streaming over
arbitrary packet splits, encoder preconditions.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evspec_driver.core.codec_errors import (BACKENDS, CodecError, EventOutOfRangeError,
                                             UnsortedEventsError, numba_kernels)
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.evt3 import (Evt3Decoder, Evt3Encoder, decode_evt3, encode_evt3)

AVAILABLE_BACKENDS = [name for name in BACKENDS if name == 'numpy' or numba_kernels()]
FUZZ = settings(max_examples=40, deadline=None)


def word(word_type, payload):
    return (word_type << 12) | payload


def TH(value):
    return word(0x8, value)


def TL(value):
    return word(0x6, value)


def Y(row, system_bit=0):
    return word(0x0, (system_bit << 11) | row)


def X(column, polarity):
    return word(0x2, (polarity << 11) | column)


def BASE(column, polarity):
    return word(0x3, (polarity << 11) | column)


def V12(mask):
    return word(0x4, mask)


def V8(mask):
    return word(0x5, mask)


def TRIG(channel, edge):
    return word(0xA, (channel << 8) | edge)


def stream(*words):
    return np.array(words, dtype='<u2').tobytes()


def as_tuples(events):
    return [tuple(int(v) for v in e) for e in events]


def make_events(t, x, y, p):
    events = np.empty(len(t), dtype=EVENT_DTYPE)
    events['t'], events['x'], events['y'], events['p'] = t, x, y, p
    return events


def make_triggers(t, channel, edge):
    triggers = np.empty(len(t), dtype=TRIGGER_DTYPE)
    triggers['t'], triggers['id'], triggers['p'] = t, channel, edge
    return triggers


def random_events(seed, n, t_span, width=640, height=480, run_bias=0.7):
    """Sorted events with many same-time same-row runs (vector material) and repeats."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, t_span + 1, n))
    x = rng.integers(0, width, n)
    y = rng.integers(0, height, n)
    p = rng.integers(0, 2, n)
    # Turn some stretches into runs of consecutive columns with the same t, y, p.
    for start in rng.integers(0, max(n, 1), max(n // 20, 1)):
        length = int(rng.integers(2, 60))
        stop = min(n, start + length)
        if stop - start < 2 or rng.random() > run_bias:
            continue
        x0 = int(rng.integers(0, max(width - (stop - start) * 2, 1)))
        steps = rng.integers(1, 3, stop - start)
        x[start:stop] = np.minimum(x0 + np.cumsum(steps) - steps[0], width - 1)
        t[start:stop] = t[start]
        y[start:stop] = y[start]
        p[start:stop] = p[start]
    t = np.sort(t)
    return make_events(t, x, y, p)


@pytest.fixture(params=AVAILABLE_BACKENDS)
def backend(request):
    return request.param


# -- decoding hand-built streams --------------------------------------------------------------

def test_single_events_take_row_time_and_polarity(backend):
    events, triggers, stats = decode_evt3(
        stream(TH(1), TL(5), Y(10), X(3, 1), X(4, 0)), backend=backend)
    assert as_tuples(events) == [(4096 + 5, 3, 10, 1), (4096 + 5, 4, 10, 0)]
    assert triggers.size == 0
    assert stats.events == 2 and stats.dropped_words == 0


def test_vectors_expand_from_the_base_and_advance_it(backend):
    words = stream(TH(0), TL(7), Y(2), BASE(100, 1), V12(0b101), V12(0b1), V8(0x80))
    events, _, _ = decode_evt3(words, backend=backend)
    assert as_tuples(events) == [(7, 100, 2, 1), (7, 102, 2, 1), (7, 112, 2, 1),
                                 (7, 131, 2, 1)]


def test_vector_8_uses_only_eight_bits(backend):
    events, _, _ = decode_evt3(stream(TH(0), TL(0), Y(0), BASE(0, 0), V8(0xF01)),
                               backend=backend)
    assert [e[1] for e in as_tuples(events)] == [0]


def test_system_type_bit_of_addr_y_is_not_part_of_the_row(backend):
    events, _, _ = decode_evt3(stream(TH(0), TL(0), Y(5, system_bit=1), X(1, 1)),
                               backend=backend)
    assert as_tuples(events) == [(0, 1, 5, 1)]


def test_smaller_time_low_is_not_a_wrap(backend):
    events, _, stats = decode_evt3(stream(TH(2), TL(100), Y(0), X(1, 1), TL(90), X(2, 1)),
                                   backend=backend)
    assert [e[0] for e in as_tuples(events)] == [2 * 4096 + 100, 2 * 4096 + 90]
    assert stats.time_loops == 0


def test_time_high_going_back_half_the_range_is_a_rollover(backend):
    words = stream(TH(4095), TL(10), Y(0), X(1, 1), TH(0), TL(5), X(2, 1),
                   TH(4000), TL(0), X(3, 1), TH(3), TL(1), X(4, 1))
    events, _, stats = decode_evt3(words, backend=backend)
    times = [e[0] for e in as_tuples(events)]
    assert times == [4095 * 4096 + 10, (1 << 24) + 5, (1 << 24) + 4000 * 4096,
                     (2 << 24) + 3 * 4096 + 1]
    assert stats.time_loops == 2


def test_small_time_high_step_back_is_counted_not_a_rollover(backend):
    events, _, stats = decode_evt3(stream(TH(100), TL(1), Y(0), X(1, 1), TH(99), TL(2),
                                          X(2, 1)), backend=backend)
    assert [e[0] for e in as_tuples(events)] == [100 * 4096 + 1, 99 * 4096 + 2]
    assert stats.time_loops == 0 and stats.time_backwards == 1


def test_repeated_time_high_keeps_low_bits_a_new_one_clears_them(backend):
    events, _, _ = decode_evt3(stream(TH(3), TL(50), Y(0), TH(3), X(1, 1), TH(4), X(2, 1)),
                               backend=backend)
    assert [e[0] for e in as_tuples(events)] == [3 * 4096 + 50, 4 * 4096]


def test_words_before_time_base_and_row_are_dropped(backend):
    # Y(1) and X(5) precede the first TIME_HIGH: skipped, so the row is unknown until Y(2).
    words = stream(Y(1), X(5, 1), TH(1), X(6, 1), TL(0), X(7, 1), Y(2), X(8, 1))
    events, _, stats = decode_evt3(words, backend=backend)
    assert as_tuples(events) == [(4096, 8, 2, 1)]
    assert stats.dropped_words == 4


def test_vectors_before_any_base_are_dropped(backend):
    events, _, stats = decode_evt3(stream(TH(0), TL(0), Y(0), V12(0xFFF), BASE(10, 0),
                                          V12(1)), backend=backend)
    assert as_tuples(events) == [(0, 10, 0, 0)]
    assert stats.dropped_words == 1


def test_triggers_carry_channel_edge_and_current_time(backend):
    events, triggers, stats = decode_evt3(stream(TH(1), TRIG(2, 1), TL(9), TRIG(3, 1),
                                                 TRIG(15, 0)), backend=backend)
    assert events.size == 0
    assert as_tuples(triggers) == [(4105, 3, 1), (4105, 15, 0)]
    assert stats.triggers == 2 and stats.dropped_words == 1   # the one before TIME_LOW


def test_others_continued_and_unknown_words_are_skipped_and_counted(backend):
    words = stream(TH(0), TL(0), Y(0), word(0xE, 0x14), word(0xF, 1), word(0xF, 2),
                   word(0x7, 3), X(1, 1), word(0x9, 0), word(0xB, 0), word(0xC, 0), X(2, 1))
    events, _, stats = decode_evt3(words, backend=backend)
    assert [e[1] for e in as_tuples(events)] == [1, 2]
    assert stats.other_words == 4 and stats.unknown_types == 3


def test_non_cd_row_type_blocks_events_until_next_addr_y(backend):
    events, _, stats = decode_evt3(stream(TH(0), TL(0), Y(3), X(1, 1), word(0x1, 4),
                                          X(2, 1), Y(5), X(3, 1)), backend=backend)
    assert as_tuples(events) == [(0, 1, 3, 1), (0, 3, 5, 1)]
    assert stats.dropped_words == 1


def test_events_outside_the_sensor_are_dropped(backend):
    words = stream(TH(0), TL(0), Y(9), X(3, 1), X(10, 1), Y(10), X(0, 1), Y(2),
                   BASE(6, 0), V12(0b1111))
    events, _, stats = decode_evt3(words, width=8, height=10, backend=backend)
    assert as_tuples(events) == [(0, 3, 9, 1), (0, 6, 2, 0), (0, 7, 2, 0)]
    assert stats.out_of_bounds == 4


def test_vectors_running_past_the_address_range_are_out_of_bounds(backend):
    events, _, stats = decode_evt3(stream(TH(0), TL(0), Y(0), BASE(2040, 1), V12(0xFFF)),
                                   backend=backend)
    assert [e[1] for e in as_tuples(events)] == list(range(2040, 2048))
    assert stats.out_of_bounds == 4


def test_odd_byte_count_is_reported_as_trailing_bytes(backend):
    data = stream(TH(0), TL(0), Y(0), X(1, 1)) + b'\x01'
    events, _, stats = decode_evt3(data, backend=backend)
    assert events.size == 1 and stats.trailing_bytes == 1


def test_decoder_rejects_non_buffer_input():
    with pytest.raises(CodecError):
        Evt3Decoder().decode([1, 2, 3])
    with pytest.raises(CodecError):
        Evt3Decoder(width=-1)


# -- encoder ----------------------------------------------------------------------------------

def test_a_row_run_becomes_vectors_and_singles_become_addr_x():
    run = make_events([10] * 100, np.arange(200, 300), [7] * 100, [1] * 100)
    words = np.frombuffer(encode_evt3(run), dtype='<u2')
    types = words >> 12
    assert words.size < 25
    assert set(types.tolist()) >= {0x3, 0x4, 0x5} and 0x2 not in types
    single = make_events([10], [5], [7], [0])
    words = np.frombuffer(encode_evt3(single), dtype='<u2')
    assert (words >> 12).tolist() == [0x8, 0x6, 0x0, 0x2]


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 400),
       t_span=st.sampled_from([0, 30, 5000, 1 << 22, 1 << 26]), n_triggers=st.integers(0, 5))
def test_round_trip_is_exact_in_content_and_order(seed, n, t_span, n_triggers):
    events = random_events(seed, n, t_span)
    rng = np.random.default_rng(seed + 1)
    triggers = make_triggers(np.sort(rng.integers(0, t_span + 1, n_triggers)),
                             rng.integers(0, 16, n_triggers), rng.integers(0, 2, n_triggers))
    for backend in AVAILABLE_BACKENDS:
        data = encode_evt3(events, triggers, width=640, height=480, backend=backend)
        decoded, decoded_triggers, stats = decode_evt3(data, width=640, height=480,
                                                       backend=backend)
        assert np.array_equal(decoded, events)
        assert np.array_equal(decoded_triggers, triggers)
        assert stats.dropped_words == stats.out_of_bounds == stats.time_backwards == 0


def test_backends_write_identical_words():
    if len(AVAILABLE_BACKENDS) < 2:
        pytest.skip('numba is not installed: only the numpy encoder exists')
    events = random_events(3, 5000, 1 << 25)
    triggers = make_triggers([0, 17, 1 << 24, 1 << 25], [0, 1, 2, 3], [1, 0, 1, 0])
    assert encode_evt3(events, triggers, backend='numpy') == \
        encode_evt3(events, triggers, backend='numba')


def test_times_past_the_24_bit_clock_and_big_gaps_round_trip(backend):
    t = [3 * (1 << 24) + 5, 3 * (1 << 24) + 5, (3 << 24) + (1 << 23) + 1, (5 << 24) + 7,
         (5 << 24) + 4095, (40 << 24) + 1]
    events = make_events(t, [1, 2, 3, 4, 5, 6], [0, 0, 1, 1, 2, 2], [1, 1, 0, 0, 1, 1])
    triggers = make_triggers([(4 << 24) + 11], [1], [1])
    data = encode_evt3(events, triggers, backend=backend)
    decoded, decoded_triggers, stats = decode_evt3(data, backend=backend)
    assert np.array_equal(decoded, events)
    assert np.array_equal(decoded_triggers, triggers)
    assert stats.time_loops == 40


def test_encoder_state_carries_across_packets(backend):
    events = random_events(11, 3000, 1 << 25)
    encoder = Evt3Encoder(width=640, height=480, backend=backend)
    cuts = [0, 1, 700, 701, 2200, 3000]
    data = b''.join(encoder.encode(events[a:b]) for a, b in zip(cuts[:-1], cuts[1:]))
    decoded, _, _ = decode_evt3(data, width=640, height=480, backend=backend)
    assert np.array_equal(decoded, events)


def test_unsorted_input_raises_a_typed_error():
    events = make_events([5, 4], [0, 1], [0, 0], [1, 1])
    with pytest.raises(UnsortedEventsError, match=r't\[1\]=4'):
        encode_evt3(events)
    encoder = Evt3Encoder()
    encoder.encode(make_events([10], [0], [0], [1]))
    with pytest.raises(UnsortedEventsError, match='across calls'):
        encoder.encode(make_events([9], [0], [0], [1]))
    with pytest.raises(UnsortedEventsError):
        encode_evt3(make_events([], [], [], []), make_triggers([3, 2], [0, 0], [1, 1]))


@pytest.mark.parametrize('bad', [
    dict(x=[640], width=640), dict(y=[480], height=480), dict(p=[2]), dict(t=[-1]),
    dict(x=[2048]),
])
def test_unrepresentable_events_raise_a_typed_error(bad):
    fields = dict(t=[0], x=[0], y=[0], p=[0])
    fields.update({k: v for k, v in bad.items() if k in fields})
    events = make_events(**fields)
    with pytest.raises(EventOutOfRangeError):
        encode_evt3(events, width=bad.get('width'), height=bad.get('height'))


def test_bad_triggers_and_plain_arrays_raise_typed_errors():
    with pytest.raises(EventOutOfRangeError):
        encode_evt3(None, make_triggers([0], [16], [1]))
    with pytest.raises(CodecError):
        encode_evt3(np.arange(3))
    float_times = np.zeros(2, dtype=[('t', 'f8'), ('x', 'u2'), ('y', 'u2'), ('p', 'u1')])
    with pytest.raises(CodecError, match='integer'):
        encode_evt3(float_times)
    with pytest.raises(CodecError):
        Evt3Encoder(width=4096)


# -- streaming ----------------------------------------------------------------------------------

def _stream_with_noise(seed):
    events = random_events(seed, 600, 1 << 25)
    rng = np.random.default_rng(seed)
    triggers = make_triggers(np.sort(rng.integers(0, 1 << 25, 4)), [1, 2, 3, 4], [1, 0, 1, 0])
    words = np.frombuffer(encode_evt3(events, triggers), dtype='<u2').copy()
    # Sprinkle OTHERS + CONTINUED words (they must not disturb the state machine).
    at = np.sort(rng.integers(0, words.size, 10))
    noise = np.array([word(0xE, 0x16), word(0xF, 5), word(0xF, 6), word(0x7, 1)], dtype='<u2')
    parts = np.split(words, at)
    return np.concatenate([np.concatenate((part, noise)) for part in parts]).tobytes()


@FUZZ
@given(seed=st.integers(0, 1000), cuts=st.lists(st.integers(0, 10**6), max_size=25))
def test_any_packet_split_gives_the_same_output(seed, cuts):
    data = _stream_with_noise(seed)
    cuts = sorted({c % (len(data) + 1) for c in cuts})
    for backend in AVAILABLE_BACKENDS:
        whole = Evt3Decoder(width=640, height=480, backend=backend)
        expected = whole.decode(data)
        whole.finish()
        pieces = Evt3Decoder(width=640, height=480, backend=backend)
        outputs = [pieces.decode(data[a:b]) for a, b in zip([0] + cuts, cuts + [len(data)])]
        pieces.finish()
        assert np.array_equal(np.concatenate([o[0] for o in outputs]), expected[0])
        assert np.array_equal(np.concatenate([o[1] for o in outputs]), expected[1])
        assert pieces.stats == whole.stats


def test_split_inside_a_word_between_base_and_vectors_and_after_time_high(backend):
    data = stream(TH(1), TL(2), Y(3), BASE(10, 1), V12(0b11), V8(1), TH(1), X(4, 0))
    decoder = Evt3Decoder(backend=backend)
    outputs = [decoder.decode(data[:1]), decoder.decode(data[1:7]),
               decoder.decode(data[7:9]), decoder.decode(data[9:13]), decoder.decode(data[13:])]
    events = np.concatenate([o[0] for o in outputs])
    assert as_tuples(events) == [(4098, 10, 3, 1), (4098, 11, 3, 1), (4098, 22, 3, 1),
                                 (4098, 4, 3, 0)]
    assert decoder.finish() == 0
    assert decoder.last_time_us == 4098


def test_reset_forgets_state_and_counters(backend):
    decoder = Evt3Decoder(backend=backend)
    decoder.decode(stream(TH(1), TL(2), Y(3), X(4, 1)))
    decoder.reset()
    events, _ = decoder.decode(stream(X(4, 1)))
    assert events.size == 0 and decoder.stats.dropped_words == 1


def test_output_bounds_count_every_event_and_trigger_word():
    """The branch-free bounds kernel: one event per ADDR_X, one per vector bit, per trigger."""
    kernels = numba_kernels()
    if kernels is None:
        pytest.skip('numba is not installed')
    every_word = np.arange(65536, dtype=np.uint16)
    word_type = every_word.astype(np.int64) >> 12
    bits = np.array([bin(int(w) & (0xFFF if t == 0x4 else 0xFF)).count('1')
                     for w, t in zip(every_word, word_type)])
    events = np.count_nonzero(word_type == 0x2) + int(bits[(word_type == 0x4)
                                                           | (word_type == 0x5)].sum())
    assert tuple(kernels.evt3_output_bounds(every_word)) == (
        events, np.count_nonzero(word_type == 0xA))
    assert tuple(kernels.evt3_output_bounds(every_word[:0])) == (0, 0)
    vectors = np.array([word(0x4, 0xFFF), word(0x5, 0xFFF), word(0x2, 5), word(0xA, 1)],
                       np.uint16)
    assert tuple(kernels.evt3_output_bounds(vectors)) == (12 + 8 + 1, 1)


CODEC_WARM_UP_PROBE = """
import json, numpy as np
from evspec_driver.core.codec_errors import numba_kernels
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.evt2 import Evt2Decoder, encode_evt2
from evspec_driver.core.evt3 import Evt3Decoder, encode_evt3
kernels = numba_kernels()
kernels.warm_up()
dispatchers = {'evt3_output_bounds': kernels.evt3_output_bounds,
               'evt3_decode': kernels.evt3_decode, 'evt2_decode': kernels.evt2_decode}
before = {n: len(d.signatures) for n, d in dispatchers.items()}
rng = np.random.default_rng(3)
events = np.zeros(500, EVENT_DTYPE)
events['t'] = np.sort(rng.integers(0, 20_000, events.size))
events['x'] = rng.integers(0, 640, events.size)
events['y'] = rng.integers(0, 480, events.size)
events['p'] = rng.integers(0, 2, events.size)
for n_triggers in (0, 1, 3):
    triggers = np.zeros(n_triggers, TRIGGER_DTYPE)
    triggers['t'] = np.sort(rng.integers(0, 20_000, n_triggers))
    for payload in (encode_evt3(events, triggers), encode_evt3(events[:1], triggers)):
        for words in (payload, bytes(payload)):     # writable array, read-only bytes
            Evt3Decoder(640, 480, backend='numba').decode(words)
    payload = encode_evt2(events, triggers)
    for words in (payload, bytes(payload)):
        Evt2Decoder(640, 480, backend='numba').decode(words)
print(json.dumps(sorted(n for n, d in dispatchers.items()
                        if len(d.signatures) != before[n])))
"""


def test_warm_up_compiles_the_versions_real_packets_use():
    """No packet compiles a kernel version of its own after ``warm_up`` (a fresh process).

    numba compiles per argument type (read-only or writable words, strided or contiguous
    record fields); with a cold cache a version first needed on a live packet holds the
    GIL for seconds in the subscriber's callback, and the packets meanwhile are lost.
    """
    import json
    import subprocess
    import sys
    if not numba_kernels():
        pytest.skip('numba is not installed: the numpy decoders compile nothing')
    run = subprocess.run([sys.executable, '-c', CODEC_WARM_UP_PROBE], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == []
