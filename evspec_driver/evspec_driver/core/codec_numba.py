"""Optional numba kernels for the EVT 3.0 / EVT 2.0 codecs (same results as the numpy paths).

Why: the numpy paths are fully vectorised, but every numpy step materialises a temporary
array, and the EVT 3.0 decoder needs ~40 such passes over the words and events. On the
shared 2-core VM of this project that tops out near 30 Mev/s for a dense laser-scan stream
and near 12 Mev/s for the real Gen4 sample (mostly single ADDR_X words); the target is
50 Mev/s. A compiled state machine makes one pass and writes the output records directly.

The kernels mirror the numpy code word for word; ``test_codec_fuzz.py`` checks that both
backends give identical events, triggers, counters and state on random and mutated streams.
Importing this module raises ``ImportError`` when numba is not installed; the codecs then
use numpy (:func:`resolve_backend`).
"""

import numba
import numpy as np

# Indices into the EVT 3.0 decoder state vector (int64).
E3_STARTED, E3_HIGH_RAW, E3_LOOPS, E3_HIGH_US, E3_LOW, E3_LOW_SEEN = 0, 1, 2, 3, 4, 5
E3_ROW, E3_ROW_KIND, E3_BASE, E3_ADVANCE, E3_POLARITY, E3_BASE_SEEN = 6, 7, 8, 9, 10, 11
E3_STATE_SIZE = 12

# Indices into the counters vector (int64), shared by the decoders.
C_DROPPED, C_UNKNOWN, C_OTHER, C_OUT_OF_BOUNDS, C_LOOPS, C_BACKWARDS = 0, 1, 2, 3, 4, 5
COUNTER_SIZE = 6

_ROW_CD = 1
_ROW_NON_CD = 2

_BIT_INDEX = np.zeros(1 << 12, np.int64)
_BIT_INDEX[1 << np.arange(12)] = np.arange(12)
"""Position of a single set bit of a 12-bit vector mask (indexed by the bit's value)."""


@numba.njit(cache=True, nogil=True)
def evt3_output_bounds(words):
    """Upper bounds (events, triggers) of what ``evt3_decode`` can write for ``words``.

    One ADDR_X event per type-0x2 word, one per set bit of a VECT_12 (12 bits) / VECT_8
    (8 bits) mask, one trigger per EXT_TRIGGER word. Branch free (word types interleave
    unpredictably): a SWAR popcount and comparisons summed as integers, so LLVM
    vectorises the loop.
    """
    events = 0
    triggers = 0
    for i in range(words.size):
        word = np.int32(words[i])
        word_type = word >> 12
        mask = word & (0xFFF if word_type == 0x4 else 0xFF)
        c = mask - ((mask >> 1) & 0x555)
        c = (c & 0x333) + ((c >> 2) & 0x333)
        c = (c + (c >> 4)) & 0x0F0F
        c = (c + (c >> 8)) & 0x1F
        vector = np.int32((word_type == 0x4) | (word_type == 0x5))
        events += np.int32(word_type == 0x2) + vector * c
        triggers += np.int32(word_type == 0xA)
    return events, triggers


@numba.njit(cache=True, nogil=True)
def evt3_decode(words, state, counters, x_limit, y_limit, out_t, out_x, out_y, out_p,
                trig_t, trig_id, trig_p):
    """Decode EVT 3.0 ``words`` (uint16) with ``state`` carried in/out; returns counts."""
    started = state[E3_STARTED] != 0
    high_raw = state[E3_HIGH_RAW]
    loops = state[E3_LOOPS]
    high_us = state[E3_HIGH_US]
    low = state[E3_LOW]
    low_seen = state[E3_LOW_SEEN] != 0
    row = state[E3_ROW]
    row_kind = state[E3_ROW_KIND]
    base = state[E3_BASE]
    advance = state[E3_ADVANCE]
    polarity = state[E3_POLARITY]
    base_seen = state[E3_BASE_SEEN] != 0
    n_events = 0
    n_triggers = 0
    for i in range(words.size):
        word = np.int64(words[i])
        word_type = word >> 12
        payload = word & 0xFFF
        if not started:
            if word_type != 0x8:
                counters[C_DROPPED] += 1
                continue
        if word_type == 0x2:
            if low_seen and row_kind == _ROW_CD:
                x = payload & 0x7FF
                if x < x_limit and row < y_limit:
                    out_t[n_events] = high_us + low
                    out_x[n_events] = x
                    out_y[n_events] = row
                    out_p[n_events] = payload >> 11
                    n_events += 1
                else:
                    counters[C_OUT_OF_BOUNDS] += 1
            else:
                counters[C_DROPPED] += 1
        elif word_type == 0x4 or word_type == 0x5:
            width = 12 if word_type == 0x4 else 8
            if low_seen and row_kind == _ROW_CD and base_seen:
                mask = payload if word_type == 0x4 else payload & 0xFF
                first_x = base + advance
                t = high_us + low
                # one pass per set bit, lowest first (a bit-by-bit scan mispredicts on
                # every other bit: 20-25 % of the whole decode on a laser scan)
                while mask:
                    lowest = mask & -mask
                    mask ^= lowest
                    x = first_x + _BIT_INDEX[lowest]
                    if x < x_limit and row < y_limit:
                        out_t[n_events] = t
                        out_x[n_events] = x
                        out_y[n_events] = row
                        out_p[n_events] = polarity
                        n_events += 1
                    else:
                        counters[C_OUT_OF_BOUNDS] += 1
            else:
                counters[C_DROPPED] += 1
            advance += width
        elif word_type == 0x0 or word_type == 0x1:
            row = payload & 0x7FF
            row_kind = _ROW_CD if word_type == 0x0 else _ROW_NON_CD
        elif word_type == 0x3:
            base = payload & 0x7FF
            polarity = payload >> 11
            advance = 0
            base_seen = True
        elif word_type == 0x6:
            low = payload
            low_seen = True
        elif word_type == 0x8:
            # (high_raw is -1 before the stream's first TIME_HIGH; after a resync it is
            # the last one seen, so the rollover test holds across the gap)
            if high_raw >= payload + 2048:
                loops += 1
                counters[C_LOOPS] += 1
            elif payload < high_raw:
                counters[C_BACKWARDS] += 1
            if payload != high_raw:
                low = 0
            started = True
            high_raw = payload
            high_us = (loops * 4096 + payload) * 4096
        elif word_type == 0xA:
            if low_seen:
                trig_t[n_triggers] = high_us + low
                trig_id[n_triggers] = (payload >> 8) & 0xF
                trig_p[n_triggers] = payload & 1
                n_triggers += 1
            else:
                counters[C_DROPPED] += 1
        elif word_type == 0x7 or word_type >= 0xD:
            counters[C_OTHER] += 1
        else:
            counters[C_UNKNOWN] += 1
    state[E3_STARTED] = 1 if started else 0
    state[E3_HIGH_RAW] = high_raw
    state[E3_LOOPS] = loops
    state[E3_HIGH_US] = high_us
    state[E3_LOW] = low
    state[E3_LOW_SEEN] = 1 if low_seen else 0
    state[E3_ROW] = row
    state[E3_ROW_KIND] = row_kind
    state[E3_BASE] = base
    state[E3_ADVANCE] = advance
    state[E3_POLARITY] = polarity
    state[E3_BASE_SEEN] = 1 if base_seen else 0
    return n_events, n_triggers


# Indices into the EVT 2.0 decoder state vector (int64).
E2_STARTED, E2_BASE_US, E2_SHIFT_US, E2_SYNCED = 0, 1, 2, 3
E2_STATE_SIZE = 4


@numba.njit(cache=True, nogil=True)
def evt2_decode(words, state, counters, x_limit, y_limit, max_time_us, loop_threshold_us,
                time_loop_us, out_t, out_x, out_y, out_p, trig_t, trig_id, trig_p):
    """Decode EVT 2.0 ``words`` (uint32) with ``state`` carried in/out; returns counts."""
    started = state[E2_STARTED] != 0
    base_us = state[E2_BASE_US]
    shift_us = state[E2_SHIFT_US]
    synced = state[E2_SYNCED] != 0      # the time base is current (not before a resync)
    n_events = 0
    n_triggers = 0
    for i in range(words.size):
        word = np.int64(words[i])
        word_type = word >> 28
        if not synced:
            if word_type != 0x8:
                counters[C_DROPPED] += 1
                continue
        if word_type <= 0x1:
            x = (word >> 11) & 0x7FF
            y = word & 0x7FF
            if x < x_limit and y < y_limit:
                out_t[n_events] = base_us + ((word >> 22) & 0x3F)
                out_x[n_events] = x
                out_y[n_events] = y
                out_p[n_events] = word_type
                n_events += 1
            else:
                counters[C_OUT_OF_BOUNDS] += 1
        elif word_type == 0x8:
            new_base = ((word & 0x0FFFFFFF) << 6) + shift_us
            if started and new_base < base_us:
                if base_us - new_base >= max_time_us - loop_threshold_us:
                    shift_us += time_loop_us
                    new_base += time_loop_us
                    counters[C_LOOPS] += 1
                else:
                    counters[C_BACKWARDS] += 1
            started = True
            synced = True
            base_us = new_base
        elif word_type == 0xA:
            trig_t[n_triggers] = base_us + ((word >> 22) & 0x3F)
            trig_id[n_triggers] = (word >> 8) & 0x1F
            trig_p[n_triggers] = word & 1
            n_triggers += 1
        elif word_type >= 0xD:
            counters[C_OTHER] += 1
        else:
            counters[C_UNKNOWN] += 1
    state[E2_STARTED] = 1 if started else 0
    state[E2_BASE_US] = base_us
    state[E2_SHIFT_US] = shift_us
    state[E2_SYNCED] = 1 if synced else 0
    return n_events, n_triggers


# Indices into the EVT 3.0 encoder state vector (int64); -1 = nothing encoded yet.
ENC_LAST_T, ENC_LAST_HIGH, ENC_LAST_ROW = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def _emit_time(out, n_out, t, state):
    high = t >> 12
    previous = state[ENC_LAST_HIGH]
    if state[ENC_LAST_T] < 0:
        previous = min(high, 4095) - 2047
    while previous < high:
        previous = min(previous + 2047, high)
        out[n_out] = 0x8000 | (previous & 0xFFF)
        n_out += 1
    out[n_out] = 0x6000 | (t & 0xFFF)
    n_out += 1
    state[ENC_LAST_T] = t
    state[ENC_LAST_HIGH] = high
    return n_out


@numba.njit(cache=True, nogil=True)
def evt3_encode(t, x, y, p, trig_t, trig_id, trig_p, width, state, out):
    """Encode sorted events + triggers into ``out`` (uint16); returns the word count.

    Inputs may be any integer arrays (e.g. the strided fields of an ``EVENT_DTYPE`` array);
    every value is widened to int64 before arithmetic. Word for word the output of the
    numpy encoder (``Evt3Encoder._encode_numpy``).
    """
    n = t.size
    n_trig = trig_t.size
    n_out = 0
    j = 0
    i = 0
    clamp = max(width - 32, 0)
    while i < n:
        ti = np.int64(t[i])
        while j < n_trig and np.int64(trig_t[j]) < ti:
            n_out = _emit_trigger(out, n_out, trig_t, trig_id, trig_p, j, state)
            j += 1
        # The run starting at i: same t, y, p; strictly increasing x; gaps <= 32.
        yi = np.int64(y[i])
        pi = np.int64(p[i])
        x0 = np.int64(x[i])
        end = i + 1
        while (end < n and np.int64(t[end]) == ti and np.int64(y[end]) == yi
               and np.int64(p[end]) == pi):
            dx = np.int64(x[end]) - np.int64(x[end - 1])
            if dx <= 0 or dx > 32:
                break
            end += 1
        run_length = end - i
        # Vector cost: 3 words per group plus a VECT_BASE_X where the base does not follow.
        cost = 0
        previous_group = -1
        previous_base = 0
        for k in range(i, end):
            group = (np.int64(x[k]) - x0) // 32
            if group != previous_group:
                group_base = min(x0 + group * 32, clamp)
                explicit = previous_group < 0 or group_base != previous_base + 32
                cost += 4 if explicit else 3
                previous_group = group
                previous_base = group_base
        if ti != state[ENC_LAST_T]:
            n_out = _emit_time(out, n_out, ti, state)
        if yi != state[ENC_LAST_ROW]:
            out[n_out] = yi
            n_out += 1
            state[ENC_LAST_ROW] = yi
        if cost < run_length:
            previous_group = -1
            previous_base = 0
            k = i
            while k < end:
                group = (np.int64(x[k]) - x0) // 32
                group_base = min(x0 + group * 32, clamp)
                if previous_group < 0 or group_base != previous_base + 32:
                    out[n_out] = 0x3000 | (pi << 11) | group_base
                    n_out += 1
                mask = np.int64(0)
                while k < end and (np.int64(x[k]) - x0) // 32 == group:
                    mask |= np.int64(1) << (np.int64(x[k]) - group_base)
                    k += 1
                out[n_out] = 0x4000 | (mask & 0xFFF)
                out[n_out + 1] = 0x4000 | ((mask >> 12) & 0xFFF)
                out[n_out + 2] = 0x5000 | ((mask >> 24) & 0xFF)
                n_out += 3
                previous_group = group
                previous_base = group_base
        else:
            for k in range(i, end):
                out[n_out] = 0x2000 | (pi << 11) | np.int64(x[k])
                n_out += 1
        i = end
    while j < n_trig:
        n_out = _emit_trigger(out, n_out, trig_t, trig_id, trig_p, j, state)
        j += 1
    return n_out


@numba.njit(cache=True, nogil=True)
def _emit_trigger(out, n_out, trig_t, trig_id, trig_p, j, state):
    tj = np.int64(trig_t[j])
    if tj != state[ENC_LAST_T]:
        n_out = _emit_time(out, n_out, tj, state)
    out[n_out] = 0xA000 | (np.int64(trig_id[j]) << 8) | np.int64(trig_p[j])
    return n_out + 1


_warmed_up = False


def kernel_words(words):
    """Return ``words`` as the decoders' one argument type: a read-only view (no copy).

    numba compiles one machine-code version per argument type, and read-only (a ROS
    message's bytes) and writable (a file, a joined carry) arrays are different types: a
    version first needed on a live packet compiles while the callback holds the GIL —
    seconds with a cold cache, during which the packets that arrive are lost.
    """
    view = words.view()
    view.flags.writeable = False
    return view


def record_buffer(count, dtype):
    """Return an output record array of at least 2 records (``np.empty``).

    Its field views are then strided (numba layout ``A``) whatever ``count`` is: a 0- or
    1-record field view is contiguous (``C``), another type, another compiled version.
    """
    return np.empty(max(int(count), 2), dtype=dtype)


def warm_up():
    """Compile (or load from numba's cache) every kernel once, so timings exclude it.

    With the argument types of the real calls (:func:`kernel_words`,
    :func:`record_buffer`), so that no first packet compiles a version of its own.
    """
    global _warmed_up
    if _warmed_up:
        return
    from .events import EVENT_DTYPE, TRIGGER_DTYPE
    events = record_buffer(1, EVENT_DTYPE)
    triggers = record_buffer(1, TRIGGER_DTYPE)
    counters = np.zeros(COUNTER_SIZE, dtype=np.int64)
    words16 = kernel_words(np.array([0x8000], dtype=np.uint16))
    evt3_output_bounds(words16)
    evt3_decode(words16, np.zeros(E3_STATE_SIZE, dtype=np.int64), counters, 2048, 2048,
                events['t'], events['x'], events['y'], events['p'], triggers['t'],
                triggers['id'], triggers['p'])
    evt2_decode(kernel_words(np.array([0x80000000], dtype=np.uint32)),
                np.zeros(E2_STATE_SIZE, np.int64), counters, 2048, 2048, 1, 0, 1,
                events['t'], events['x'], events['y'], events['p'], triggers['t'],
                triggers['id'], triggers['p'])
    one = np.zeros(1, dtype=np.int64)
    evt3_encode(one, one, one, one, one[:0], one[:0], one[:0], 2048,
                np.full(3, -1, dtype=np.int64), np.empty(8, dtype=np.uint16))
    _warmed_up = True
