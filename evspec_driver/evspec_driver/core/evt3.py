"""Prophesee EVT 3.0: a streaming decoder and an encoder, vectorised with numpy.

EVT 3.0 is a stream of 16-bit little-endian words; bits 15..12 give the word type, bits 11..0
its payload. The stream is stateful: a word only says what changed.

=====  ============== ===================================================================
type   name           payload
=====  ============== ===================================================================
0x0    EVT_ADDR_Y     bits 10..0 row ``y``; bit 11 system type (master/slave), ignored
0x2    EVT_ADDR_X     bits 10..0 column ``x``; bit 11 polarity. One CD event at (x, y, t)
0x3    VECT_BASE_X    bits 10..0 base column; bit 11 polarity of the following vectors
0x4    VECT_12        bits 11..0 mask: event at ``base + i`` for each set bit i; base += 12
0x5    VECT_8         bits 7..0 mask: event at ``base + i`` for each set bit i; base += 8
0x6    EVT_TIME_LOW   bits 11..0 = time bits 11..0 [us]
0x7    CONTINUED_4    payload of a preceding OTHERS word (skipped)
0x8    EVT_TIME_HIGH  bits 11..0 = time bits 23..12 [us]
0xA    EXT_TRIGGER    bit 0 edge (1 rising), bits 11..8 trigger channel id
0xE    OTHERS         system words (ERC counters, ...), skipped with their CONTINUED words
0xF    CONTINUED_12   payload of a preceding OTHERS word (skipped)
=====  ============== ===================================================================

Decoding semantics (those of OpenEB's EVT 3.0 decoder):

- The time is a 24-bit microsecond clock: TIME_HIGH sets bits 23..12, TIME_LOW bits 11..0.
  A TIME_HIGH whose value differs from the previous one clears the low bits (TIME_LOW
  normally follows at once); a repeated equal TIME_HIGH keeps them.
- A TIME_LOW smaller than the previous one is **not** a wrap (the sensor emits slightly
  out-of-order times). Only a TIME_HIGH that goes backwards by at least half the range
  (2048 steps of 4096 us) is a rollover: 2**24 us is added to all later times
  (``stats.time_loops``). A smaller backwards step is a protocol violation; time follows it
  and ``stats.time_backwards`` counts it.
- Words before the first TIME_HIGH are skipped (``stats.dropped_words``). Events (CD and
  trigger) before the first TIME_LOW, CD events before the first ADDR_Y, and vector events
  before the first VECT_BASE_X are dropped and counted there too.
- VECT_12 and VECT_8 are decoded word by word (each advances the base by 12 or 8), which is
  exactly what the 12-12-8 triplets of Gen4 sensors need and also works for other patterns.
- Events outside the sensor (``x >= width`` or ``y >= height`` when the geometry is given,
  else beyond the 11-bit address range) are dropped (``stats.out_of_bounds``).
- Type 0x1 (OpenEB: row address of non-CD, exposure-measurement pixels) is counted in
  ``stats.unknown_types`` and, as in OpenEB, makes the following ADDR_X / vector words
  non-CD (dropped) until the next ADDR_Y. Types 0x9, 0xB, 0xC are unknown and skipped;
  OTHERS, CONTINUED_4/12 and IMU (0xD) are skipped (``stats.other_words``).
- Output order is word order; inside one vector word, increasing ``x``.

Two interchangeable implementations (``backend=``): a vectorised numpy decoder (state
forward-filled over index arrays, vector masks expanded with ``np.unpackbits``) and a numba
state machine (:mod:`codec_numba`, the default when numba is installed). They give
identical events, triggers, counters and carried state.

Decoder output: CD events as ``EVENT_DTYPE`` (t int64 [us], rollover-extended; x, y uint16
[pixels]; p uint8, 1 = ON) and triggers as ``TRIGGER_DTYPE`` (t int64 [us], id uint8, p uint8).
"""

from typing import NamedTuple

import numpy as np

from .codec_errors import (CodecError, EventOutOfRangeError, UnsortedEventsError, numba_kernels,
                           resolve_backend, validate_geometry)
from .events import EVENT_DTYPE, TRIGGER_DTYPE
from .stream_decoder import StreamDecoder

WORD_DTYPE = np.dtype('<u2')

TYPE_ADDR_Y = 0x0
TYPE_ADDR_Y_NON_CD = 0x1       # OpenEB: row address of exposure-measurement (non-CD) pixels
TYPE_ADDR_X = 0x2
TYPE_VECT_BASE_X = 0x3
TYPE_VECT_12 = 0x4
TYPE_VECT_8 = 0x5
TYPE_TIME_LOW = 0x6
TYPE_CONTINUED_4 = 0x7
TYPE_TIME_HIGH = 0x8
TYPE_EXT_TRIGGER = 0xA
TYPE_IMU = 0xD
TYPE_OTHERS = 0xE
TYPE_CONTINUED_12 = 0xF

ADDRESS_LIMIT = 2048           # 11-bit x / y address space [pixels]
TIME_HIGH_STEP_US = 1 << 12    # one TIME_HIGH unit [us]
TIME_LOOP_US = 1 << 24         # period of the 24-bit sensor clock [us]
TIME_HIGH_LOOP_THRESHOLD = 1 << 11   # a TIME_HIGH this many units backwards is a rollover
MAX_TIME_HIGH_STEP = TIME_HIGH_LOOP_THRESHOLD - 1   # largest forward step the encoder emits


_IS_STATE_WORD = np.zeros(16, dtype=bool)
_IS_STATE_WORD[[TYPE_ADDR_Y, TYPE_ADDR_Y_NON_CD, TYPE_VECT_BASE_X, TYPE_TIME_LOW,
                TYPE_TIME_HIGH]] = True
_IS_OUTPUT_WORD = np.zeros(16, dtype=bool)
_IS_OUTPUT_WORD[[TYPE_ADDR_X, TYPE_VECT_12, TYPE_VECT_8, TYPE_EXT_TRIGGER]] = True
_VECTOR_WIDTH = np.zeros(16, dtype=np.int64)
_VECTOR_WIDTH[TYPE_VECT_12] = 12
_VECTOR_WIDTH[TYPE_VECT_8] = 8
_IS_SKIPPED_WORD = ~(_IS_STATE_WORD | _IS_OUTPUT_WORD)
_MASK_BY_TYPE = np.zeros(16, dtype=np.uint16)
_MASK_BY_TYPE[TYPE_VECT_12] = 0xFFF
_MASK_BY_TYPE[TYPE_VECT_8] = 0xFF
_UNKNOWN_TYPES = (0x9, 0xB, 0xC)
_SKIPPED_TYPES = (TYPE_CONTINUED_4, TYPE_IMU, TYPE_OTHERS, TYPE_CONTINUED_12)

_ROW_NONE, _ROW_CD, _ROW_NON_CD = 0, 1, 2


def popcount16(values):
    """Count the set bits of each element of a uint16 (n,) array; returns int64 (n,)."""
    if hasattr(np, 'bitwise_count'):
        return np.bitwise_count(values).astype(np.int64)
    bits = np.unpackbits(values.astype(np.uint16).view(np.uint8))
    return bits.reshape(-1, 16).sum(axis=1, dtype=np.int64)


def expand_bit_masks(masks, first_x):
    """Expand per-word bit masks into one index per set bit.

    masks:   uint16 (m,) bit masks (bit i = an event at ``first_x + i``).
    first_x: int64 (m,) column of bit 0 [pixels].
    Returns ``(counts, x)``: int64 (m,) events per word and int64 (sum(counts),) columns,
    in word order and, inside a word, in increasing bit order.
    """
    masks = np.ascontiguousarray(masks, dtype=np.uint16)
    counts = popcount16(masks)
    bits = np.unpackbits(masks.view(np.uint8), bitorder='little').view(bool)
    bit_index = np.flatnonzero(bits) & 15
    x = np.repeat(first_x, counts) + bit_index
    return counts, x


class _StateTable(NamedTuple):
    """Decoder state after each state word of a block; index 0 = state entering the block.

    All fields are arrays (k+1,): time_us int64 [us]; time_valid bool (a TIME_LOW seen);
    row int64 [pixels]; single_ok / vector_ok bool (an ADDR_X / vector word here yields CD
    events); vector_first_x int64 [pixels] (column of bit 0 of the first vector word after
    the base, minus the vector advance before the state word); polarity int64;
    base_width int64 (vector advance counter at the current base).
    """

    time_us: np.ndarray
    time_valid: np.ndarray
    row: np.ndarray
    single_ok: np.ndarray
    vector_ok: np.ndarray
    vector_first_x: np.ndarray
    polarity: np.ndarray
    base_width: np.ndarray


def _prepend(first, values):
    dtype = np.result_type(values.dtype, np.min_scalar_type(first))
    result = np.empty(values.size + 1, dtype=dtype)
    result[0] = first
    result[1:] = values
    return result


def _trimmed(array, count):
    """``array[:count]``, copied when that frees more than half of the allocation."""
    if count == array.size:
        return array
    if count < array.size // 2:
        return array[:count].copy()
    return array[:count]


def _add_counters(stats, counters, kernels, words, events, triggers):
    """Add the counters of one compiled-kernel call to ``stats``."""
    stats.words += int(words)
    stats.events += int(events)
    stats.triggers += int(triggers)
    stats.dropped_words += int(counters[kernels.C_DROPPED])
    stats.unknown_types += int(counters[kernels.C_UNKNOWN])
    stats.other_words += int(counters[kernels.C_OTHER])
    stats.out_of_bounds += int(counters[kernels.C_OUT_OF_BOUNDS])
    stats.time_loops += int(counters[kernels.C_LOOPS])
    stats.time_backwards += int(counters[kernels.C_BACKWARDS])


def _forward_fill_index(mask):
    """For each position i, the last position j <= i with mask[j] (or -1). int64 (n,)."""
    positions = np.where(mask, np.arange(mask.size), -1)
    return np.maximum.accumulate(positions) if mask.size else positions


class Evt3Decoder(StreamDecoder):
    """Stateful EVT 3.0 decoder: feed it packets in order, get events out.

    Packets may be split anywhere (inside a word, between a VECT_BASE_X and its vectors,
    between a TIME_HIGH and the events it times): the concatenated output of
    ``decode(a)``, ``decode(b)`` equals ``decode(a + b)``. Call :meth:`finish` at the end of
    the stream to account for a dangling half word (``stats.trailing_bytes``). Arguments
    and the shared packet handling: :class:`~.stream_decoder.StreamDecoder`.
    """

    WORD_DTYPE = WORD_DTYPE
    ADDRESS_LIMIT = ADDRESS_LIMIT

    def _reset_state(self):
        super()._reset_state()
        self._started = False        # a TIME_HIGH has been seen
        self._time_high_raw = -1     # last TIME_HIGH payload (12 bits)
        self._time_loops = 0         # rollovers so far
        self._time_high_us = 0       # (loops * 4096 + raw) * 4096 [us]
        self._time_low = 0           # current low bits [us]
        self._time_low_seen = False
        self._row = 0
        self._row_kind = _ROW_NONE
        self._vector_base = 0        # last VECT_BASE_X column [pixels]
        self._vector_polarity = 0
        self._vector_advance = 0     # columns advanced by vectors since that base [pixels]
        self._vector_base_seen = False

    def _resync_state(self):
        # as at the stream's start (a TIME_HIGH, then a TIME_LOW, an ADDR_Y and a
        # VECT_BASE_X before the events that need them), the rollover count kept: the next
        # TIME_HIGH is checked against the last one
        self._started = False
        self._time_low_seen = False
        self._row_kind = _ROW_NONE
        self._vector_base_seen = False

    @property
    def last_time_us(self):
        """Sensor time [us] after the last decoded word, or ``None`` before any time base."""
        if self._time_high_raw < 0:
            return None
        return self._time_high_us + self._time_low

    # -- compiled path ---------------------------------------------------------------------

    def _decode_words_numba(self, words):
        kernels = numba_kernels()
        state = np.array([self._started, self._time_high_raw, self._time_loops,
                          self._time_high_us, self._time_low, self._time_low_seen, self._row,
                          self._row_kind, self._vector_base, self._vector_advance,
                          self._vector_polarity, self._vector_base_seen], dtype=np.int64)
        counters = np.zeros(kernels.COUNTER_SIZE, dtype=np.int64)
        words = kernels.kernel_words(words)
        max_events, max_triggers = kernels.evt3_output_bounds(words)
        events = kernels.record_buffer(max_events, EVENT_DTYPE)
        triggers = kernels.record_buffer(max_triggers, TRIGGER_DTYPE)
        x_limit, y_limit = self._x_limit(), self._y_limit()
        n_events, n_triggers = kernels.evt3_decode(
            words, state, counters, x_limit, y_limit, events['t'], events['x'], events['y'],
            events['p'], triggers['t'], triggers['id'], triggers['p'])
        (self._started, self._time_high_raw, self._time_loops, self._time_high_us,
         self._time_low, self._time_low_seen, self._row, self._row_kind, self._vector_base,
         self._vector_advance, self._vector_polarity, self._vector_base_seen) = (
            int(value) for value in state)
        self._started = bool(self._started)
        self._time_low_seen = bool(self._time_low_seen)
        self._vector_base_seen = bool(self._vector_base_seen)
        _add_counters(self.stats, counters, kernels, words.size, n_events, n_triggers)
        return _trimmed(events, n_events), _trimmed(triggers, n_triggers)

    # -- the vectorised numpy core ----------------------------------------------------------

    def _decode_words(self, words):
        stats = self.stats
        stats.words += words.size
        word_type = words >> 12
        if not self._started:
            is_time_high = word_type == TYPE_TIME_HIGH
            if not is_time_high.any():
                stats.dropped_words += words.size
                return np.empty(0, EVENT_DTYPE), np.empty(0, TRIGGER_DTYPE)
            first = int(np.argmax(is_time_high))
            stats.dropped_words += first
            words = words[first:]
            word_type = word_type[first:]

        # Three classes of words: state (rows, vector bases, time), output (events,
        # triggers) and skipped (OTHERS, CONTINUED, IMU, unknown).
        state_pos = np.flatnonzero(_IS_STATE_WORD[word_type])
        out_pos = np.flatnonzero(_IS_OUTPUT_WORD[word_type])
        skipped = words.size - state_pos.size - out_pos.size
        if skipped:
            skip_pos = np.flatnonzero(_IS_SKIPPED_WORD[word_type])
            type_counts = np.bincount(word_type[skip_pos], minlength=16)
            stats.unknown_types += int(type_counts[list(_UNKNOWN_TYPES)].sum())
            stats.other_words += int(type_counts[list(_SKIPPED_TYPES)].sum())
            skipped_before_out = np.searchsorted(skip_pos, out_pos)
            skipped_before_state = np.searchsorted(skip_pos, state_pos)
        else:
            skipped_before_out = skipped_before_state = 0
        # Every word before a given word is of one of the three classes, so the number of
        # state words before output word j (at position q) is q - j - skipped-before-q.
        state_index = out_pos - np.arange(out_pos.size) - skipped_before_out   # 0 = incoming
        outputs_before_state = state_pos - np.arange(state_pos.size) - skipped_before_state

        state_words = words[state_pos]
        out_words = words[out_pos]
        out_type = out_words >> 12
        out_payload = out_words & 0xFFF
        # Columns advanced by the vector words, cumulated over the block.
        out_width = _VECTOR_WIDTH[out_type]
        width_cum = np.cumsum(out_width)
        width_before_out = width_cum - out_width
        width_cum0 = np.empty(width_cum.size + 1, dtype=width_cum.dtype)
        width_cum0[0] = 0
        width_cum0[1:] = width_cum
        width_before_state = width_cum0[outputs_before_state]
        table = self._state_table(state_words >> 12, (state_words & 0xFFF).astype(np.int64),
                                  width_before_state)
        self._vector_advance = int(width_cum0[-1]) - int(table.base_width[-1])

        is_trigger = out_type == TYPE_EXT_TRIGGER
        if is_trigger.any():
            trig_index = np.flatnonzero(is_trigger)
            triggers = self._trigger_events(out_payload[trig_index], state_index[trig_index],
                                            table)
            cd_index = np.flatnonzero(~is_trigger)
            out_type, out_payload = out_type[cd_index], out_payload[cd_index]
            state_index, width_before_out = state_index[cd_index], width_before_out[cd_index]
        else:
            triggers = np.empty(0, TRIGGER_DTYPE)
        events = self._cd_events(out_type, out_payload, state_index, width_before_out, table)
        return events, triggers

    def _state_table(self, state_type, payload, width_before_state):
        """State after each state word, the incoming state at index 0 (arrays (k+1,))."""
        count = state_type.size

        # Time high: rollovers and changes.
        is_high = state_type == TYPE_TIME_HIGH
        high_index = np.flatnonzero(is_high)
        high_raw = payload[high_index]
        previous_raw = np.empty_like(high_raw)
        if high_raw.size:
            previous_raw[0] = self._time_high_raw
            previous_raw[1:] = high_raw[:-1]
        loop = previous_raw >= high_raw + TIME_HIGH_LOOP_THRESHOLD
        backwards = (high_raw < previous_raw) & ~loop
        self.stats.time_loops += int(np.count_nonzero(loop))
        self.stats.time_backwards += int(np.count_nonzero(backwards))
        loops = self._time_loops + np.cumsum(loop)
        high_us = (loops * (TIME_LOOP_US // TIME_HIGH_STEP_US) + high_raw) * TIME_HIGH_STEP_US
        changed = high_raw != previous_raw

        high_by_pos = np.zeros(count, dtype=np.int64)
        high_by_pos[high_index] = high_us
        last_high = _forward_fill_index(is_high)
        high_now = np.where(last_high >= 0, high_by_pos[last_high], self._time_high_us)

        last_low = _forward_fill_index(state_type == TYPE_TIME_LOW)
        is_change = np.zeros(count, dtype=bool)
        is_change[high_index[changed]] = True
        last_change = _forward_fill_index(is_change)
        low_now = np.where(last_low > last_change, payload[last_low],
                           np.where(last_change >= 0, 0, self._time_low))
        time_valid = self._time_low_seen | (last_low >= 0)

        # Rows.
        last_row = _forward_fill_index(state_type <= TYPE_ADDR_Y_NON_CD)
        row_now = np.where(last_row >= 0, payload[last_row] & 0x7FF, self._row)
        row_kind_now = np.where(last_row >= 0,
                                np.where(state_type[last_row] == TYPE_ADDR_Y, _ROW_CD,
                                         _ROW_NON_CD),
                                self._row_kind)

        # Vector bases.
        last_base = _forward_fill_index(state_type == TYPE_VECT_BASE_X)
        has_base = last_base >= 0
        base_now = np.where(has_base, payload[last_base] & 0x7FF, self._vector_base)
        polarity_now = np.where(has_base, (payload[last_base] >> 11) & 1, self._vector_polarity)
        base_width_now = np.where(has_base, width_before_state[last_base], -self._vector_advance)
        base_seen_now = self._vector_base_seen | has_base

        single_ok = time_valid & (row_kind_now == _ROW_CD)
        table = _StateTable(
            time_us=_prepend(self._time_high_us + self._time_low, high_now + low_now),
            time_valid=_prepend(self._time_low_seen, time_valid),
            row=_prepend(self._row, row_now),
            single_ok=_prepend(self._time_low_seen and self._row_kind == _ROW_CD, single_ok),
            vector_ok=_prepend(self._time_low_seen and self._row_kind == _ROW_CD
                               and self._vector_base_seen, single_ok & base_seen_now),
            vector_first_x=_prepend(self._vector_base + self._vector_advance,
                                    base_now - base_width_now),
            polarity=_prepend(self._vector_polarity, polarity_now),
            base_width=_prepend(-self._vector_advance, base_width_now),
        )
        # Carry the state after the block's last state word.
        self._started = True
        if high_raw.size:
            self._time_high_raw = int(high_raw[-1])
            self._time_loops = int(loops[-1])
            self._time_high_us = int(high_us[-1])
        if count:
            self._time_low = int(low_now[-1])
            self._time_low_seen = bool(time_valid[-1])
            self._row = int(row_now[-1])
            self._row_kind = int(row_kind_now[-1])
            self._vector_base = int(base_now[-1])
            self._vector_polarity = int(polarity_now[-1])
            self._vector_base_seen = bool(base_seen_now[-1])
        return table

    def _cd_events(self, word_type, payload, state_index, width_before, table):
        stats = self.stats
        is_single = word_type == TYPE_ADDR_X
        all_single = bool(is_single.all())
        if all_single:
            valid = table.single_ok[state_index]
        else:
            valid = np.where(is_single, table.single_ok[state_index],
                             table.vector_ok[state_index])
        if not valid.all():
            keep = np.flatnonzero(valid)
            stats.dropped_words += int(valid.size - keep.size)
            word_type, payload, state_index = word_type[keep], payload[keep], state_index[keep]
            width_before, is_single = width_before[keep], is_single[keep]

        event_time = table.time_us[state_index]
        event_row = table.row[state_index]
        if all_single:
            x = payload & 0x7FF
            event_polarity = payload >> 11
        else:
            first_x = np.where(is_single, payload & 0x7FF,
                               table.vector_first_x[state_index] + width_before)
            word_polarity = np.where(is_single, payload >> 11, table.polarity[state_index])
            masks = np.where(is_single, 1, payload & _MASK_BY_TYPE[word_type])
            counts, x = expand_bit_masks(masks.astype(np.uint16), first_x)
            event_time = np.repeat(event_time, counts)
            event_row = np.repeat(event_row, counts)
            event_polarity = np.repeat(word_polarity, counts)

        x_limit, y_limit = self._x_limit(), self._y_limit()
        outside = (x >= x_limit) | (event_row >= y_limit)
        if outside.any():
            inside = ~outside
            stats.out_of_bounds += int(np.count_nonzero(outside))
            x, event_row = x[inside], event_row[inside]
            event_time, event_polarity = event_time[inside], event_polarity[inside]

        events = np.empty(x.size, dtype=EVENT_DTYPE)
        events['t'] = event_time
        events['x'] = x
        events['y'] = event_row
        events['p'] = event_polarity
        stats.events += events.size
        return events

    def _trigger_events(self, payload, state_index, table):
        valid = table.time_valid[state_index]
        keep = np.flatnonzero(valid)
        self.stats.dropped_words += int(valid.size - keep.size)
        triggers = np.empty(keep.size, dtype=TRIGGER_DTYPE)
        triggers['t'] = table.time_us[state_index[keep]]
        triggers['id'] = (payload[keep] >> 8) & 0xF
        triggers['p'] = payload[keep] & 1
        self.stats.triggers += triggers.size
        return triggers


def decode_evt3(data, width=None, height=None, backend=None):
    """Decode a complete EVT 3.0 word stream (no file header) in one call.

    Returns ``(events, triggers, stats)``: ``EVENT_DTYPE`` (n,), ``TRIGGER_DTYPE`` (k,) and
    the :class:`DecoderStats` of the decode (``trailing_bytes`` set for an odd length).
    """
    decoder = Evt3Decoder(width=width, height=height, backend=backend)
    events, triggers = decoder.decode(data)
    decoder.finish()
    return events, triggers, decoder.stats


# -- encoder ------------------------------------------------------------------------------

VECTOR_GROUP_WIDTH = 32   # one VECT_12 + VECT_12 + VECT_8 triplet covers 32 columns


def _check_sorted_times(times, previous_time, what):
    if times.size == 0:
        return
    if previous_time is not None and times[0] < previous_time:
        raise UnsortedEventsError(
            f'{what}: first t={int(times[0])} us is before the last encoded t={previous_time} us;'
            ' the encoder needs non-decreasing times across calls')
    if times.size > 1:
        backwards = np.flatnonzero(times[1:] < times[:-1])
        if backwards.size:
            i = int(backwards[0]) + 1
            raise UnsortedEventsError(
                f'{what} must be sorted by t (stable); t[{i}]={int(times[i])} us < '
                f't[{i - 1}]={int(times[i - 1])} us')


def _check_range(values, low, high, what):
    """Raise :class:`EventOutOfRangeError` unless low <= values (< high when given)."""
    if values.size == 0:
        return
    # Two reductions, no temporaries, on the common (valid) path.
    too_low = values.dtype.kind == 'i' and values.min() < low
    too_high = high is not None and values.max() >= high
    if too_low or too_high:
        bad = (values < low) if high is None else (values < low) | (values >= high)
        i = int(np.flatnonzero(bad)[0])
        allowed = f'>= {low}' if high is None else f'in [{low}, {high})'
        raise EventOutOfRangeError(f'{what} must be {allowed}; element {i} is {int(values[i])}')


def _integer_field(array, name, what):
    """Return the ``name`` field of a structured array, checked to be integer (a view)."""
    values = _field(array, name, what)
    if values.dtype.kind not in 'iu':
        raise CodecError(f'{what} field {name!r} must be integer, got dtype {values.dtype}')
    return values


def _field(array, name, what):
    if not isinstance(array, np.ndarray) or array.dtype.names is None or \
            name not in array.dtype.names:
        raise CodecError(f'{what} must be a structured numpy array with field {name!r}')
    return array[name]


class Evt3Encoder:
    """Stateful EVT 3.0 encoder: events (+ triggers) in time order -> EVT 3.0 words.

    Precondition: within a call and across consecutive calls, event times are non-decreasing
    (a stable time sort), and so are trigger times; :class:`UnsortedEventsError` otherwise.
    Coordinates must lie inside the sensor (``width``/``height``, default the 11-bit address
    range), polarities and trigger edges in {0, 1}, trigger ids in 0..15, times >= 0;
    :class:`EventOutOfRangeError` otherwise.

    Encoding: TIME_HIGH (extra TIME_HIGH steps for gaps >= 2**23 us and at start-up for
    times >= 2**24 us, so the decoder's rollover rule rebuilds the full 64-bit time) and
    TIME_LOW when the time changes; ADDR_Y when the row changes; runs of consecutive events
    with the same (t, y, p) and increasing x become VECT_BASE_X + VECT_12/VECT_12/VECT_8
    triplets (the Gen4 pattern, 32 columns each) when that is shorter, ADDR_X words
    otherwise; EXT_TRIGGER words are merged in by time (after the events of the same t).

    Round trip: ``Evt3Decoder().decode(encoder.encode(ev, tr))`` returns ``ev`` and ``tr``
    exactly, element by element in the same order.
    """

    def __init__(self, width=None, height=None, backend=None):
        self.width, self.height = validate_geometry(width, height)
        self.backend = resolve_backend(backend)
        if self.backend == 'numba':
            numba_kernels().warm_up()
        for name, value in (('width', self.width), ('height', self.height)):
            if value is not None and value > ADDRESS_LIMIT:
                raise CodecError(
                    f'EVT 3.0 addresses at most {ADDRESS_LIMIT} pixels; {name}={value}')
        self._last_time = None      # [us] time of the last encoded word
        self._last_high = None      # extended TIME_HIGH of the last encoded TIME_HIGH
        self._last_row = None

    def encode(self, events, triggers=None):
        """Encode one packet; returns ``bytes`` of EVT 3.0 words (little endian).

        events:   structured array with fields t [us] (int, non-decreasing), x, y [pixels],
                  p (1 = ON), e.g. ``EVENT_DTYPE`` (n,).
        triggers: optional structured array with fields t [us], id, p (``TRIGGER_DTYPE``).
        """
        return self.encode_words(events, triggers).tobytes()

    def encode_words(self, events, triggers=None):
        """Like :meth:`encode` but returns the words as a uint16 (w,) numpy array."""
        if events is None:
            events = np.empty(0, EVENT_DTYPE)
        if triggers is None:
            triggers = np.empty(0, TRIGGER_DTYPE)
        fields = [_integer_field(events, name, 'events') for name in 'txyp']
        fields += [_integer_field(triggers, name, 'triggers') for name in ('t', 'id', 'p')]
        self._validate(*fields)
        if fields[0].size == 0 and fields[4].size == 0:
            return np.empty(0, dtype=WORD_DTYPE)
        if self.backend == 'numba':
            return self._encode_numba(*fields)
        t, x, y, p = fields[:4]
        return self._encode_numpy(t.astype(np.int64), x, y, p,
                                  *[values.astype(np.int64) for values in fields[4:]])

    def _encode_numba(self, t, x, y, p, trig_t, trig_id, trig_p):
        kernels = numba_kernels()
        state = np.array([-1 if self._last_time is None else self._last_time,
                          -1 if self._last_high is None else self._last_high,
                          -1 if self._last_row is None else self._last_row], dtype=np.int64)
        last_t = max(int(t[-1]) if t.size else 0, int(trig_t[-1]) if trig_t.size else 0)
        first_t = min(int(t[0]) if t.size else last_t, int(trig_t[0]) if trig_t.size else last_t)
        start_high = (self._last_high if self._last_high is not None
                      else min(first_t >> 12, TIME_HIGH_STEP_US - 1) - MAX_TIME_HIGH_STEP)
        capacity = (6 * (t.size + trig_t.size) + 2
                    + ((last_t >> 12) - start_high) // MAX_TIME_HIGH_STEP + 1)
        out = np.empty(capacity, dtype=WORD_DTYPE)
        count = kernels.evt3_encode(t, x, y, p, trig_t, trig_id, trig_p,
                                    self.width or ADDRESS_LIMIT, state, out)
        self._last_time = int(state[0])
        self._last_high = int(state[1])
        self._last_row = None if state[2] < 0 else int(state[2])
        return out[:count]

    def _validate(self, t, x, y, p, trig_t, trig_id, trig_p):
        _check_sorted_times(t, self._last_time, 'events')
        _check_sorted_times(trig_t, self._last_time, 'triggers')
        x_limit = self.width or ADDRESS_LIMIT
        y_limit = self.height or ADDRESS_LIMIT
        for values, high, what in ((t, None, 'events t [us]'), (x, x_limit, 'events x'),
                                   (y, y_limit, 'events y'), (p, 2, 'events p'),
                                   (trig_t, None, 'triggers t [us]'), (trig_id, 16, 'triggers id'),
                                   (trig_p, 2, 'triggers p')):
            _check_range(values, 0, high, what)

    def _encode_numpy(self, t, x, y, p, trig_t, trig_id, trig_p):
        units = _event_units(t, x, y, p, self.width or ADDRESS_LIMIT)
        unit_t, unit_y, unit_p, unit_x, unit_is_group, unit_mask, unit_explicit = units
        n_units = unit_t.size
        n_trig = trig_t.size

        # Merge triggers after the event units of the same time (stable).
        unit_slot = np.arange(n_units) + np.searchsorted(trig_t, unit_t, side='left')
        trig_slot = np.arange(n_trig) + np.searchsorted(unit_t, trig_t, side='right')
        total = n_units + n_trig
        merged_t = np.empty(total, dtype=np.int64)
        merged_t[unit_slot] = unit_t
        merged_t[trig_slot] = trig_t

        # Time words.
        previous_t = np.empty(total, dtype=np.int64)
        previous_t[1:] = merged_t[:-1]
        previous_t[0] = -1 if self._last_time is None else self._last_time
        time_changes = merged_t != previous_t
        high = merged_t >> 12
        previous_high = np.empty(total, dtype=np.int64)
        previous_high[1:] = high[:-1]
        if self._last_high is None:
            # Virtual predecessor: the first TIME_HIGH written is min(high, 4095), decoded
            # without rollover; later steps climb to the target.
            previous_high[0] = min(int(high[0]), TIME_HIGH_STEP_US - 1) - MAX_TIME_HIGH_STEP
        else:
            previous_high[0] = self._last_high
        high_gap = high - previous_high
        high_words = -(-high_gap // MAX_TIME_HIGH_STEP)          # ceil, 0 when unchanged
        low_words = time_changes.astype(np.int64)

        # Row words: per event unit, when the row differs from the previous event unit's.
        previous_row = np.empty(n_units, dtype=np.int64)
        previous_row[1:] = unit_y[:-1]
        if n_units:
            previous_row[0] = -1 if self._last_row is None else self._last_row
        row_words_units = (unit_y != previous_row).astype(np.int64)
        body_words_units = np.where(unit_is_group, 3 + unit_explicit, 1)

        row_words = np.zeros(total, dtype=np.int64)
        row_words[unit_slot] = row_words_units
        body_words = np.ones(total, dtype=np.int64)
        body_words[unit_slot] = body_words_units

        words_per_slot = high_words + low_words + row_words + body_words
        slot_end = np.cumsum(words_per_slot)
        slot_start = slot_end - words_per_slot
        out = np.empty(int(slot_end[-1]), dtype=WORD_DTYPE)

        # TIME_HIGH words (usually 0 or 1 per slot).
        with_high = np.flatnonzero(high_words)
        if with_high.size:
            repeats = high_words[with_high]
            slot_of_word = np.repeat(with_high, repeats)
            first_of_slot = np.repeat(np.cumsum(repeats) - repeats, repeats)
            step = np.arange(slot_of_word.size) - first_of_slot + 1
            value = np.minimum(previous_high[slot_of_word] + step * MAX_TIME_HIGH_STEP,
                               high[slot_of_word])
            out[slot_start[slot_of_word] + step - 1] = (TYPE_TIME_HIGH << 12) | (value & 0xFFF)
        cursor = slot_start + high_words
        with_low = np.flatnonzero(low_words)
        out[cursor[with_low]] = (TYPE_TIME_LOW << 12) | (merged_t[with_low] & 0xFFF)
        cursor += low_words

        # Event units.
        unit_cursor = cursor[unit_slot]
        with_row = np.flatnonzero(row_words_units)
        out[unit_cursor[with_row]] = (TYPE_ADDR_Y << 12) | unit_y[with_row]
        unit_cursor += row_words_units
        singles = np.flatnonzero(~unit_is_group)
        out[unit_cursor[singles]] = ((TYPE_ADDR_X << 12) | (unit_p[singles] << 11)
                                     | unit_x[singles])
        groups = np.flatnonzero(unit_is_group)
        if groups.size:
            explicit = groups[unit_explicit[groups].astype(bool)]
            out[unit_cursor[explicit]] = ((TYPE_VECT_BASE_X << 12) | (unit_p[explicit] << 11)
                                          | unit_x[explicit])
            first = unit_cursor[groups] + unit_explicit[groups]
            mask = unit_mask[groups]
            out[first] = (TYPE_VECT_12 << 12) | (mask & 0xFFF)
            out[first + 1] = (TYPE_VECT_12 << 12) | ((mask >> 12) & 0xFFF)
            out[first + 2] = (TYPE_VECT_8 << 12) | ((mask >> 24) & 0xFF)

        # Triggers.
        out[cursor[trig_slot]] = (TYPE_EXT_TRIGGER << 12) | (trig_id << 8) | trig_p

        # Carry state.
        self._last_time = int(merged_t[-1])
        self._last_high = int(high[-1])
        if n_units:
            self._last_row = int(unit_y[-1])
        return out


def _event_units(t, x, y, p, width):
    """Split events into encoder units: single events (ADDR_X) and 32-column vector groups.

    t: int64 (n,) [us]; x, y: integer (n,) [pixels]; p: integer (n,); width: the column
    limit used to clamp group bases [pixels].
    Returns per-unit int64 arrays (u,): t, y, p, x (single column or group base), then
    is_group (bool), mask (32-bit group mask), explicit (1 if the group needs its own
    VECT_BASE_X).
    """
    n = t.size
    if n == 0:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty, empty, empty, np.empty(0, dtype=bool), empty, empty
    x = x.astype(np.int32)
    y = y.astype(np.int32)
    p = p.astype(np.int32)
    # Runs: same t, y, p and strictly increasing x with gaps of at most one group.
    run_start = np.empty(n, dtype=bool)
    run_start[0] = True
    dx_minus_one = (x[1:] - x[:-1] - 1).view(np.uint32)     # dx in [1, 32] <=> < 32
    run_start[1:] = ((t[1:] != t[:-1]) | (y[1:] != y[:-1]) | (p[1:] != p[:-1])
                     | (dx_minus_one >= VECTOR_GROUP_WIDTH))
    run_first = np.flatnonzero(run_start)
    run_length = np.diff(np.append(run_first, n))
    run_x0 = np.repeat(x[run_first], run_length)
    group_in_run = (x - run_x0) >> 5
    group_start = run_start.copy()
    group_start[1:] |= group_in_run[1:] != group_in_run[:-1]
    group_first = np.flatnonzero(group_start)
    group_length = np.diff(np.append(group_first, n))
    base_of_group = np.minimum(run_x0[group_first] + (group_in_run[group_first] << 5),
                               max(width - VECTOR_GROUP_WIDTH, 0))
    offset = (x - np.repeat(base_of_group, group_length)).astype(np.uint32)
    group_mask = np.bitwise_or.reduceat(np.left_shift(np.uint32(1), offset), group_first)
    explicit = np.ones(group_first.size, dtype=np.int64)
    same_run = ~run_start[group_first]
    explicit[1:][same_run[1:]] = (base_of_group[1:][same_run[1:]]
                                  != base_of_group[:-1][same_run[1:]] + VECTOR_GROUP_WIDTH)
    # Per run: vector words vs one ADDR_X per event.
    run_of_group = np.cumsum(run_start[group_first]) - 1
    vector_words = np.bincount(run_of_group, weights=3 + explicit,
                               minlength=run_first.size).astype(np.int64)
    run_is_vector = vector_words < run_length
    vector_groups = np.flatnonzero(run_is_vector[run_of_group])

    # Units: every event of a single run, every group of a vector run, in event order
    # (so the group units appear in the order of ``vector_groups``).
    event_is_vector = np.repeat(run_is_vector, run_length)
    unit_first = np.flatnonzero(group_start | ~event_is_vector)
    unit_is_group = event_is_vector[unit_first]
    unit_x = x[unit_first].astype(np.int64)
    unit_x[unit_is_group] = base_of_group[vector_groups]
    unit_mask = np.zeros(unit_first.size, dtype=np.int64)
    unit_mask[unit_is_group] = group_mask[vector_groups]
    unit_explicit = np.zeros(unit_first.size, dtype=np.int64)
    unit_explicit[unit_is_group] = explicit[vector_groups]
    return (t[unit_first], y[unit_first].astype(np.int64), p[unit_first].astype(np.int64),
            unit_x, unit_is_group, unit_mask, unit_explicit)


def encode_evt3(events, triggers=None, width=None, height=None, backend=None):
    """Encode a complete time-sorted event stream to EVT 3.0 bytes (see :class:`Evt3Encoder`).

    events: ``EVENT_DTYPE`` (n,) sorted by t [us]; triggers: ``TRIGGER_DTYPE`` (k,) sorted by t.
    """
    return Evt3Encoder(width=width, height=height, backend=backend).encode(events, triggers)
