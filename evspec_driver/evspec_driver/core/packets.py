"""Cutting event streams into EventPacket payloads of a fixed sensor-time span.

Two paths, both producing EVT 3.0 payloads (the stack's canonical encoding):

- :class:`Evt3Packetizer` passes EVT 3.0 words through *unchanged* (the sensor's own bytes,
  including its slightly out-of-order TIME_LOW words) and only chooses where to cut: at the
  first time word whose sensor time reaches the next ``packet_time_us`` boundary. A decoder
  fed the packets one after the other sees exactly the original stream.
- :class:`EventPacketizer` takes decoded events (EVT 2.0 / DAT files, the virtual rig),
  splits them by time and encodes each packet with one stateful :class:`Evt3Encoder`.

Both close a packet early when it reaches ``max_events`` (the size threshold).
"""

from dataclasses import dataclass

import numpy as np

from .events import EVENT_DTYPE, TRIGGER_DTYPE
from .evt3 import (TIME_LOOP_US, TYPE_ADDR_X, TYPE_TIME_HIGH, TYPE_TIME_LOW, TYPE_VECT_8,
                   TYPE_VECT_12, Evt3Encoder)

_POPCOUNT_12 = np.array([bin(i).count('1') for i in range(1 << 12)], dtype=np.int64)


def packets_lost(previous_seq, seq):
    """Packets missing between the packet numbered ``previous_seq`` and the next, ``seq``.

    0 for the first packet (``previous_seq`` None), for an unnumbered one (``seq`` 0) and
    when ``seq`` does not move forward (a driver restart, a bag loop: the consumers' time
    jump handling takes those). A consumer that gets > 0 resynchronises its decoder
    (:meth:`~.stream_decoder.StreamDecoder.resync`) before decoding the packet.
    """
    if previous_seq is None or not seq or seq <= previous_seq + 1:
        return 0
    return int(seq - previous_seq - 1)


@dataclass(frozen=True)
class EventChunk:
    """One packet's worth of EVT 3.0 words.

    payload:        EVT 3.0 words as little-endian bytes.
    first_time_us:  sensor time of the packet's first time word / event [µs].
    last_time_us:   largest sensor time in the packet [µs].
    event_count:    CD events the words carry (ADDR_X + set vector bits).
    trigger_count:  EXT_TRIGGER words.
    """

    payload: bytes
    first_time_us: int
    last_time_us: int
    event_count: int
    trigger_count: int


def evt3_event_count(words):
    """Count CD events and triggers in EVT 3.0 ``words`` (uint16) without decoding.

    Returns ``(events, triggers)``. Vector words count their set mask bits.
    """
    words = np.asarray(words, dtype=np.uint16)
    kinds = words >> 12
    payload = words & 0xFFF
    events = int(np.count_nonzero(kinds == TYPE_ADDR_X))
    events += int(_POPCOUNT_12[payload[kinds == TYPE_VECT_12]].sum())
    events += int(_POPCOUNT_12[payload[kinds == TYPE_VECT_8] & 0xFF].sum())
    return events, int(np.count_nonzero(kinds == 0xA))


class Evt3Packetizer:
    """Cut an EVT 3.0 word stream into packets of ``packet_time_us`` without re-encoding.

    Feed any byte chunks with :meth:`feed` (a chunk may end mid-word); each call returns
    the packets completed so far; :meth:`flush` returns the last partial packet.
    Times follow OpenEB's rules (TIME_HIGH bits 23..12 with 2**24 µs rollover, TIME_LOW
    bits 11..0); cuts use the running maximum so out-of-order TIME_LOWs never cut backwards.
    Words before the first TIME_HIGH travel in the first packet.
    """

    def __init__(self, packet_time_us=1000, max_events=200_000):
        if packet_time_us <= 0:
            raise ValueError(f'packet_time_us must be > 0, got {packet_time_us}')
        self.packet_time_us = int(packet_time_us)
        self.max_events = int(max_events)
        self._pending_byte = b''
        self._words = []          # word arrays of the open packet
        self._open_words = 0
        self._open_events = 0
        self._open_first = None   # sensor time the open packet started at [µs]
        self._high = None         # last TIME_HIGH, extended [µs]
        self._low = 0             # last TIME_LOW bits [µs]
        self._loops = 0
        self._max_time = None

    def feed(self, data):
        """Add bytes; return the list of :class:`EventChunk` completed by them."""
        raw = self._pending_byte + bytes(data)
        usable = len(raw) & ~1
        self._pending_byte = raw[usable:]
        words = np.frombuffer(raw[:usable], dtype='<u2')
        if not words.size:
            return []
        times = self._word_times(words)
        chunks = []
        start = 0
        # A new packet starts at a time word whose time passes the open packet's end.
        while start < words.size:
            cut = self._next_cut(words, times, start)
            self._append(words[start:cut], times[start:cut])
            if cut >= words.size:
                break
            chunks.append(self._close())
            start = cut
        return chunks

    def flush(self):
        """Return the open packet (or an empty list) and reset the time state's packet."""
        return [self._close()] if self._open_words else []

    def _word_times(self, words):
        """Running-max sensor time [µs] of each word (-1 before the first TIME_HIGH)."""
        kinds = words >> 12
        payload = (words & 0xFFF).astype(np.int64)
        index = np.arange(words.size)
        is_high = kinds == TYPE_TIME_HIGH
        is_low = kinds == TYPE_TIME_LOW
        highs = payload[is_high] << 12
        if highs.size:
            previous = self._high if self._high is not None else highs[0]
            steps = np.diff(np.concatenate(([previous % TIME_LOOP_US], highs)))
            loops = self._loops + np.cumsum(steps <= -(TIME_LOOP_US >> 1))
            extended = highs + loops * TIME_LOOP_US
            self._loops = int(loops[-1])
        else:
            extended = highs
        last_high_at = np.maximum.accumulate(np.where(is_high, index, -1))
        last_low_at = np.maximum.accumulate(np.where(is_low, index, -1))
        high_value = np.full(words.size, -1 if self._high is None else self._high, np.int64)
        if highs.size:
            high_ordinal = np.cumsum(is_high) - 1
            has_high = last_high_at >= 0
            high_value[has_high] = extended[high_ordinal[has_high]]
        low_value = np.where(last_low_at >= 0, payload[np.maximum(last_low_at, 0)], self._low)
        low_value = np.where(last_low_at >= last_high_at, low_value,
                             np.where(last_high_at >= 0, 0, low_value))
        times = np.where(high_value >= 0, high_value + low_value, -1)
        if self._max_time is not None:
            times = np.maximum(times, self._max_time)
        times = np.maximum.accumulate(times)
        if highs.size:
            self._high = int(extended[-1])
        if is_low.any() and last_low_at[-1] > last_high_at[-1]:
            self._low = int(payload[last_low_at[-1]])
        elif highs.size:
            self._low = 0
        self._max_time = int(times[-1]) if times[-1] >= 0 else self._max_time
        return times

    def _next_cut(self, words, times, start):
        if self._open_first is None:
            known = np.flatnonzero(times[start:] >= 0)
            if not known.size:
                return words.size
            self._open_first = int(times[start + known[0]])
        boundary = self._open_first + self.packet_time_us
        beyond = np.flatnonzero(times[start:] >= boundary)
        cut = start + int(beyond[0]) if beyond.size else words.size
        if self.max_events:
            counts = np.zeros(cut - start, np.int64)
            kinds = words[start:cut] >> 12
            payload = words[start:cut] & 0xFFF
            counts[kinds == TYPE_ADDR_X] = 1
            counts[kinds == TYPE_VECT_12] = _POPCOUNT_12[payload[kinds == TYPE_VECT_12]]
            counts[kinds == TYPE_VECT_8] = _POPCOUNT_12[payload[kinds == TYPE_VECT_8] & 0xFF]
            room = self.max_events - self._open_events
            over = np.flatnonzero(np.cumsum(counts) > room)
            if over.size:
                is_time = (kinds == TYPE_TIME_LOW) | (kinds == TYPE_TIME_HIGH)
                candidates = np.flatnonzero(is_time[:over[0] + 1])
                if candidates.size and start + candidates[-1] > start:
                    cut = min(cut, start + int(candidates[-1]))
        if cut == start and self._open_words == 0:
            cut = start + 1  # never emit an empty packet
        return cut

    def _append(self, words, times):
        if not words.size:
            return
        self._words.append(words)
        self._open_words += words.size
        self._open_events += evt3_event_count(words)[0]
        if self._open_first is None and (times >= 0).any():
            self._open_first = int(times[times >= 0][0])
        self._open_last = int(times[-1])

    def _close(self):
        words = np.concatenate(self._words) if len(self._words) > 1 else self._words[0]
        events, triggers = evt3_event_count(words)
        first = self._open_first if self._open_first is not None else -1
        chunk = EventChunk(words.tobytes(), first, max(self._open_last, first), events,
                           triggers)
        self._words, self._open_words, self._open_events = [], 0, 0
        self._open_first = None
        return chunk


class EventPacketizer:
    """Split decoded events (time-sorted) into ``packet_time_us`` packets, encoded as EVT 3.0.

    :meth:`feed` returns the packets completed by the new events; events of the last,
    still open time window wait for the next call or :meth:`flush`. Events older than what
    was already encoded (a source whose times go slightly backwards across chunks) are
    clamped to the last encoded time and counted in ``clamped_events``.
    """

    def __init__(self, packet_time_us=1000, max_events=200_000, width=None, height=None,
                 start_time_us=None):
        if packet_time_us <= 0:
            raise ValueError(f'packet_time_us must be > 0, got {packet_time_us}')
        self.packet_time_us = int(packet_time_us)
        self.max_events = int(max_events)
        self.encoder = Evt3Encoder(width=width, height=height)
        self._window_start = start_time_us
        self._events = None
        self._triggers = None
        self._last_time = None
        self.clamped_events = 0
        self.reordered_chunks = 0

    def feed(self, events, triggers=None):
        """Add events (+ triggers); return the list of completed :class:`EventChunk`."""
        events = self._prepare(events)
        triggers = self._prepare(triggers) if triggers is not None else None
        self._events = events if self._events is None else np.concatenate((self._events, events))
        if triggers is not None:
            self._triggers = triggers if self._triggers is None else \
                np.concatenate((self._triggers, triggers))
        return self._emit(final=False)

    def flush(self):
        """Encode and return everything still open."""
        return self._emit(final=True)

    def _prepare(self, array):
        if array.size and np.any(np.diff(array['t']) < 0):
            array = array[np.argsort(array['t'], kind='stable')]
            self.reordered_chunks += 1
        if self._last_time is not None and array.size and array['t'][0] < self._last_time:
            array = array.copy()
            late = array['t'] < self._last_time
            self.clamped_events += int(np.count_nonzero(late))
            array['t'][late] = self._last_time
        return array

    def _emit(self, final):
        chunks = []
        events = self._events if self._events is not None else np.zeros(0, EVENT_DTYPE)
        triggers = self._triggers if self._triggers is not None else \
            np.zeros(0, TRIGGER_DTYPE)
        if not events.size and not triggers.size:
            return chunks
        if self._window_start is None:
            firsts = [a['t'][0] for a in (events, triggers) if a.size]
            self._window_start = int(min(firsts))
        while events.size or triggers.size:
            end = self._window_start + self.packet_time_us
            n_events = int(np.searchsorted(events['t'], end, 'left'))
            if self.max_events and n_events > self.max_events:
                n_events = self.max_events
                end = int(events['t'][n_events - 1]) + 1 if n_events else end
            n_triggers = int(np.searchsorted(triggers['t'], end, 'left'))
            window_open = (not final and n_events == events.size and
                           n_triggers == triggers.size)
            if window_open:
                break
            packet_events, packet_triggers = events[:n_events], triggers[:n_triggers]
            events, triggers = events[n_events:], triggers[n_triggers:]
            if packet_events.size or packet_triggers.size:
                chunks.append(self._encode(packet_events, packet_triggers))
            # After a gap the next window starts at the next event, not empty window by window.
            remaining = [int(a['t'][0]) for a in (events, triggers) if a.size]
            self._window_start = max(end, min(remaining)) if remaining else end
        self._events, self._triggers = events, triggers
        return chunks

    def _encode(self, events, triggers):
        payload = self.encoder.encode(events, triggers if triggers.size else None)
        times = [int(a['t'][-1]) for a in (events, triggers) if a.size]
        firsts = [int(a['t'][0]) for a in (events, triggers) if a.size]
        self._last_time = max(times)
        return EventChunk(payload, min(firsts), max(times), int(events.size),
                          int(triggers.size))
