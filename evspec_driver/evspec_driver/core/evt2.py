"""Prophesee EVT 2.0: a streaming decoder (numpy, optional numba) and a small encoder.

EVT 2.0 is a stream of 32-bit little-endian words; bits 31..28 give the word type.

=====  ============= ====================================================================
type   name          payload
=====  ============= ====================================================================
0x0    CD_OFF        bits 27..22 time low [us], bits 21..11 x, bits 10..0 y; polarity 0
0x1    CD_ON         same layout; polarity 1
0x8    EVT_TIME_HIGH bits 27..0 = time bits 33..6 [us]
0xA    EXT_TRIGGER   bits 27..22 time low [us], bits 12..8 channel id, bit 0 edge
0xD    IMU_EVT       skipped (with its CONTINUED words)
0xE    OTHERS        skipped
0xF    CONTINUED     skipped
=====  ============= ====================================================================

Decoding semantics (OpenEB's EVT 2.0 decoder): an event's time is the last TIME_HIGH << 6
plus its own 6-bit time low. Words before the first TIME_HIGH carry no usable time and are
dropped (``stats.dropped_words``). A TIME_HIGH that goes backwards by at least the 34-bit
range minus 10 ms is a rollover: 2**34 us is added from there on (``stats.time_loops``).
Events outside the sensor (``x >= width`` / ``y >= height`` when given, else beyond the
11-bit address range) are dropped (``stats.out_of_bounds``). Output order is word order.
"""

import numpy as np

from .codec_errors import EventOutOfRangeError, numba_kernels
from .events import EVENT_DTYPE, TRIGGER_DTYPE
from .evt3 import _check_sorted_times, _field, _add_counters, _trimmed
from .stream_decoder import StreamDecoder

WORD_DTYPE = np.dtype('<u4')

TYPE_CD_OFF = 0x0
TYPE_CD_ON = 0x1
TYPE_TIME_HIGH = 0x8
TYPE_EXT_TRIGGER = 0xA
TYPE_IMU = 0xD
TYPE_OTHERS = 0xE
TYPE_CONTINUED = 0xF

ADDRESS_LIMIT = 2048                       # 11-bit x / y [pixels]
TIME_LOW_BITS = 6
MAX_TIME_HIGH_US = ((1 << 28) - 1) << TIME_LOW_BITS
TIME_LOOP_US = MAX_TIME_HIGH_US + (1 << TIME_LOW_BITS)    # 2**34 us
LOOP_THRESHOLD_US = 10_000


class Evt2Decoder(StreamDecoder):
    """Stateful EVT 2.0 decoder: feed packets in order (split anywhere), get events out.

    Arguments and the shared packet handling: :class:`~.stream_decoder.StreamDecoder`.
    """

    WORD_DTYPE = WORD_DTYPE
    ADDRESS_LIMIT = ADDRESS_LIMIT

    def _reset_state(self):
        super()._reset_state()
        self._started = False
        self._synced = False     # the time base is current (False before a TIME_HIGH)
        self._base_us = 0        # last TIME_HIGH << 6, rollover-extended [us]
        self._shift_us = 0       # rollovers so far * 2**34 [us]

    def _resync_state(self):
        # the next TIME_HIGH (≤ 64 µs away) sets the base again; rollovers still counted
        self._synced = False

    def _decode_words_numba(self, words):
        kernels = numba_kernels()
        state = np.array([self._started, self._base_us, self._shift_us, self._synced],
                         dtype=np.int64)
        counters = np.zeros(kernels.COUNTER_SIZE, dtype=np.int64)
        events = kernels.record_buffer(words.size, EVENT_DTYPE)
        # Triggers are rare: bound them with a cheap count instead of allocating n records.
        max_triggers = int(np.count_nonzero((words >> 28) == TYPE_EXT_TRIGGER))
        triggers = kernels.record_buffer(max_triggers, TRIGGER_DTYPE)
        n_events, n_triggers = kernels.evt2_decode(
            kernels.kernel_words(words), state, counters, self._x_limit(), self._y_limit(),
            MAX_TIME_HIGH_US, LOOP_THRESHOLD_US, TIME_LOOP_US, events['t'], events['x'],
            events['y'], events['p'], triggers['t'], triggers['id'], triggers['p'])
        self._started = bool(state[0])
        self._base_us = int(state[1])
        self._shift_us = int(state[2])
        self._synced = bool(state[3])
        _add_counters(self.stats, counters, kernels, words.size, n_events, n_triggers)
        return _trimmed(events, n_events), _trimmed(triggers, n_triggers)

    def _decode_words(self, words):
        stats = self.stats
        stats.words += words.size
        word_type = words >> 28
        if not self._synced:
            is_high = word_type == TYPE_TIME_HIGH
            if not is_high.any():
                stats.dropped_words += words.size
                return np.empty(0, EVENT_DTYPE), np.empty(0, TRIGGER_DTYPE)
            first = int(np.argmax(is_high))
            stats.dropped_words += first
            words, word_type = words[first:], word_type[first:]

        high_pos = np.flatnonzero(word_type == TYPE_TIME_HIGH)
        high_raw = (words[high_pos] & 0x0FFFFFFF).astype(np.int64) << TIME_LOW_BITS
        previous_raw = np.empty_like(high_raw)
        if high_raw.size:
            previous_raw[0] = (self._base_us - self._shift_us) if self._started else high_raw[0]
            previous_raw[1:] = high_raw[:-1]
        drop = previous_raw - high_raw
        loop = drop >= MAX_TIME_HIGH_US - LOOP_THRESHOLD_US
        stats.time_loops += int(np.count_nonzero(loop))
        stats.time_backwards += int(np.count_nonzero((drop > 0) & ~loop))
        shift = self._shift_us + np.cumsum(loop) * TIME_LOOP_US
        base = high_raw + shift
        # Time base of every word: the incoming one until the block's first TIME_HIGH.
        bases = np.empty(base.size + 1, dtype=np.int64)
        bases[0] = self._base_us
        bases[1:] = base
        segment_length = np.diff(np.concatenate(([0], high_pos, [words.size])))
        base_of_word = np.repeat(bases, segment_length)
        self._started = self._synced = True
        if base.size:
            self._base_us = int(base[-1])
            self._shift_us = int(shift[-1])

        is_cd = word_type <= TYPE_CD_ON
        is_trigger = word_type == TYPE_EXT_TRIGGER
        skipped = words.size - high_pos.size - int(np.count_nonzero(is_cd)) \
            - int(np.count_nonzero(is_trigger))
        if skipped:
            counts = np.bincount(word_type, minlength=16)
            other = int(counts[TYPE_IMU] + counts[TYPE_OTHERS] + counts[TYPE_CONTINUED])
            stats.other_words += other
            stats.unknown_types += skipped - other

        cd_pos = np.flatnonzero(is_cd)
        cd_words = words[cd_pos]
        x = (cd_words >> 11) & 0x7FF
        y = cd_words & 0x7FF
        t = base_of_word[cd_pos] + ((cd_words >> 22) & 0x3F)
        p = cd_words >> 28
        outside = (x >= self._x_limit()) | (y >= self._y_limit())
        if outside.any():
            inside = ~outside
            stats.out_of_bounds += int(np.count_nonzero(outside))
            x, y, t, p = x[inside], y[inside], t[inside], p[inside]
        events = np.empty(x.size, dtype=EVENT_DTYPE)
        events['t'] = t
        events['x'] = x
        events['y'] = y
        events['p'] = p
        stats.events += events.size

        trig_pos = np.flatnonzero(is_trigger)
        trig_words = words[trig_pos]
        triggers = np.empty(trig_pos.size, dtype=TRIGGER_DTYPE)
        triggers['t'] = base_of_word[trig_pos] + ((trig_words >> 22) & 0x3F)
        triggers['id'] = (trig_words >> 8) & 0x1F
        triggers['p'] = trig_words & 1
        stats.triggers += triggers.size
        return events, triggers


def decode_evt2(data, width=None, height=None, backend=None):
    """Decode a complete EVT 2.0 word stream; returns ``(events, triggers, stats)``."""
    decoder = Evt2Decoder(width=width, height=height, backend=backend)
    events, triggers = decoder.decode(data)
    decoder.finish()
    return events, triggers, decoder.stats


def encode_evt2(events, triggers=None):
    """Encode time-sorted events (+ triggers) as EVT 2.0 bytes (for tests and tools).

    events:   structured array with t [us], x, y [pixels], p (1 = ON), sorted by t.
    triggers: optional structured array with t [us], id (0..31), p, sorted by t; merged after
              the events of the same time.
    Times must lie in [0, 2**34) us (one TIME_HIGH range); a TIME_HIGH word is written each
    time t >> 6 changes. Raises :class:`UnsortedEventsError` / :class:`EventOutOfRangeError`.
    """
    if events is None:
        events = np.empty(0, EVENT_DTYPE)
    if triggers is None:
        triggers = np.empty(0, TRIGGER_DTYPE)
    t = np.asarray(_field(events, 't', 'events'), dtype=np.int64)
    x = np.asarray(_field(events, 'x', 'events')).astype(np.int64)
    y = np.asarray(_field(events, 'y', 'events')).astype(np.int64)
    p = np.asarray(_field(events, 'p', 'events')).astype(np.int64)
    trig_t = np.asarray(_field(triggers, 't', 'triggers'), dtype=np.int64)
    trig_id = np.asarray(_field(triggers, 'id', 'triggers')).astype(np.int64)
    trig_p = np.asarray(_field(triggers, 'p', 'triggers')).astype(np.int64)
    _check_sorted_times(t, None, 'events')
    _check_sorted_times(trig_t, None, 'triggers')
    for values, limit, what in ((t, TIME_LOOP_US, 'events t [us]'), (x, ADDRESS_LIMIT, 'events x'),
                                (y, ADDRESS_LIMIT, 'events y'), (p, 2, 'events p'),
                                (trig_t, TIME_LOOP_US, 'triggers t [us]'),
                                (trig_id, 32, 'triggers id'), (trig_p, 2, 'triggers p')):
        bad = (values < 0) | (values >= limit)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise EventOutOfRangeError(f'{what} must be in [0, {limit}); element {i} is '
                                       f'{int(values[i])}')
    n, m = t.size, trig_t.size
    slot_event = np.arange(n) + np.searchsorted(trig_t, t, side='left')
    slot_trigger = np.arange(m) + np.searchsorted(t, trig_t, side='right')
    item_t = np.empty(n + m, dtype=np.int64)
    item_t[slot_event] = t
    item_t[slot_trigger] = trig_t
    item_word = np.empty(n + m, dtype=np.int64)
    item_word[slot_event] = (p << 28) | ((t & 0x3F) << 22) | (x << 11) | y
    item_word[slot_trigger] = ((TYPE_EXT_TRIGGER << 28) | ((trig_t & 0x3F) << 22)
                               | (trig_id << 8) | trig_p)
    high = item_t >> TIME_LOW_BITS
    new_high = np.ones(n + m, dtype=bool)
    new_high[1:] = high[1:] != high[:-1]
    out = np.empty(n + m + int(np.count_nonzero(new_high)), dtype=WORD_DTYPE)
    position = np.arange(n + m) + np.cumsum(new_high)
    out[position] = item_word
    out[position[new_high] - 1] = (TYPE_TIME_HIGH << 28) | high[new_high]
    return out.tobytes()
