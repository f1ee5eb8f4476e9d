"""What every stateful EVT decoder shares: packets split anywhere, blocks, counters.

A subclass sets :attr:`StreamDecoder.WORD_DTYPE` and implements ``_decode_words(words)``
(numpy) and ``_decode_words_numba(words)``, each returning ``(events, triggers)`` and
carrying its own time base across calls in the state ``_reset_state`` creates.
"""

import numpy as np

from .codec_errors import (DecoderStats, as_byte_array, numba_kernels, resolve_backend,
                           validate_geometry)
from .events import EVENT_DTYPE, TRIGGER_DTYPE


def warm_up_kernels(backend=None):
    """Load (or compile) the numba decoders now when ``backend`` resolves to numba.

    For a subscriber that creates its decoder on the first packet: there the load — with a
    cold cache a compile of seconds, the GIL held — would drop the packets arriving
    meanwhile. Cheap once done (the kernels load once per process).
    """
    if resolve_backend(backend) == 'numba':
        numba_kernels().warm_up()


class StreamDecoder:
    """Base of the stateful decoders: feed packets in order, get events out.

    width, height: sensor size [pixels] or ``None``; events outside it are dropped and
    counted in ``stats.out_of_bounds``. backend: 'numpy', 'numba' or ``None`` (see
    :func:`codec_errors.resolve_backend`); both give identical results. ``decode(a)`` then
    ``decode(b)`` gives exactly ``decode(a + b)``; :meth:`finish` counts an incomplete last
    word in ``stats.trailing_bytes``.
    """

    WORD_DTYPE = None
    ADDRESS_LIMIT = 2048     # 11-bit x / y addresses of both formats [pixels]
    BLOCK_WORDS = 1 << 22    # words per numpy block (bounds the temporary memory)

    def __init__(self, width=None, height=None, backend=None):
        self.width, self.height = validate_geometry(width, height)
        self.backend = resolve_backend(backend)
        if self.backend == 'numba':
            numba_kernels().warm_up()
        self.stats = DecoderStats()
        self._reset_state()

    def _reset_state(self):
        self._pending = b''      # bytes of an incomplete word, kept for the next packet

    def reset(self):
        """Forget all stream state and counters (e.g. after a seek or a bag loop)."""
        self.stats = DecoderStats()
        self._reset_state()

    def resync(self):
        """Say that packets were lost before the next one (a ``seq`` gap): resynchronise.

        The words of a lost packet may have moved the state the next words rely on — a
        TIME_HIGH (EVT 3.0: 4 096 µs; without it the next ≤ 4 ms of events come out
        4 096 µs early), a row, a vector base — so until the stream sets each of them again
        the words that need it are dropped (``stats.dropped_words``; EVT 3.0: ≤ 4.1 ms of
        events, EVT 2.0: ≤ 64 µs). The rollover count is kept (a gap shorter than a
        rollover, 16.8 s / 4.8 h, is followed exactly); a half word left from the packet
        before is dropped. Counted in ``stats.resyncs``.
        """
        self.stats.resyncs += 1
        if self._pending:
            self.stats.dropped_words += 1
            self._pending = b''
        self._resync_state()

    def _resync_state(self):
        raise NotImplementedError

    def decode(self, data):
        """Decode one packet.

        data: bytes-like or numpy array of words (any length; an incomplete trailing word
        is kept for the next call). Returns ``(events, triggers)``: ``EVENT_DTYPE`` (n,)
        and ``TRIGGER_DTYPE`` (k,) arrays.
        """
        raw = as_byte_array(data)
        if self._pending:
            if raw.size == 0:
                return np.empty(0, EVENT_DTYPE), np.empty(0, TRIGGER_DTYPE)
            raw = np.concatenate((np.frombuffer(self._pending, dtype=np.uint8), raw))
            self._pending = b''
        usable = raw.size - raw.size % self.WORD_DTYPE.itemsize
        if usable != raw.size:
            self._pending = raw[usable:].tobytes()
        words = raw[:usable].view(self.WORD_DTYPE)
        if self.backend == 'numba':
            return self._decode_words_numba(words)
        if words.size <= self.BLOCK_WORDS:
            return self._decode_words(words)
        parts = [self._decode_words(words[start:start + self.BLOCK_WORDS])
                 for start in range(0, words.size, self.BLOCK_WORDS)]
        return (np.concatenate([events for events, _ in parts]),
                np.concatenate([triggers for _, triggers in parts]))

    def finish(self):
        """Mark the end of the stream; return (and count) the bytes of an incomplete word."""
        trailing = len(self._pending)
        self.stats.trailing_bytes += trailing
        self._pending = b''
        return trailing

    def _x_limit(self):
        return self.width if self.width is not None else self.ADDRESS_LIMIT

    def _y_limit(self):
        return self.height if self.height is not None else self.ADDRESS_LIMIT

    def _decode_words(self, words):
        raise NotImplementedError

    def _decode_words_numba(self, words):
        raise NotImplementedError
