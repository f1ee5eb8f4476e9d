"""Prophesee RAW files (EVT 3.0 / EVT 2.0): chunked reading and whole-file convenience.

A RAW file is the ``%`` text header (see :mod:`prophesee_header`) followed by the camera's
word stream. :class:`RawFileReader` detects the format and the sensor geometry from the
header and yields ``(events, triggers)`` chunk by chunk with a streaming decoder, so a file
of any size is read in bounded memory; :func:`read_raw` returns the whole file at once.
:func:`open_event_file` / :func:`read_events` accept RAW or DAT alike.

Typical use::

    reader = open_event_file('recording.raw')
    for events, triggers in reader:          # EVENT_DTYPE (n,), TRIGGER_DTYPE (k,)
        ...
    print(reader.header.width, reader.stats.dropped_words)
"""

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .codec_errors import CodecError, DecoderStats, UnsupportedFormat
from .events import EVENT_DTYPE, TRIGGER_DTYPE
from .evt2 import Evt2Decoder
from .evt3 import Evt3Decoder
from .prophesee_header import (FORMAT_DAT, FORMAT_EVT2, FORMAT_EVT3, PropheseeHeader,
                               read_header)

DEFAULT_CHUNK_BYTES = 8 << 20   # 8 MiB of words per chunk

__all__ = ['DEFAULT_CHUNK_BYTES', 'DecodedRecording', 'PropheseeHeader', 'RawFileReader',
           'open_event_file', 'read_events', 'read_raw', 'read_raw_header', 'read_recording']


def read_raw_header(path):
    """Parse the header of a RAW or DAT file; returns a :class:`PropheseeHeader`."""
    return read_header(path)


class DecodedRecording(NamedTuple):
    """A whole decoded file.

    events:   ``EVENT_DTYPE`` (n,) CD events in stream order (t [us], x, y [pixels], p).
    triggers: ``TRIGGER_DTYPE`` (k,) external triggers (t [us], id, p).
    header:   the file's :class:`PropheseeHeader`.
    stats:    the decoder's :class:`DecoderStats` (dropped / invalid words, truncation).
    """

    events: np.ndarray
    triggers: np.ndarray
    header: PropheseeHeader
    stats: DecoderStats


class RawFileReader:
    """Chunked reader of one EVT 3.0 / EVT 2.0 RAW file: ``for events, triggers in reader``.

    path:          the file.
    chunk_bytes:   bytes of words read (and decoded) per chunk.
    width, height: override the geometry found in the header [pixels]; events outside it
                   are dropped and counted (``stats.out_of_bounds``).
    backend:       decoder backend ('numpy', 'numba', ``None`` = default).
    Raises :class:`NotAPropheseeFile`, :class:`TruncatedInput` (inside the header) or
    :class:`UnsupportedFormat` at construction; decoding itself never raises on bad words.
    """

    def __init__(self, path, chunk_bytes=DEFAULT_CHUNK_BYTES, width=None, height=None,
                 backend=None):
        self.path = Path(path)
        self.header = read_header(self.path)
        if self.header.format == FORMAT_DAT:
            raise UnsupportedFormat(f'{self.path.name} is a DAT file; use DatFileReader or '
                                    'open_event_file')
        try:
            chunk_bytes = int(chunk_bytes)
        except (TypeError, ValueError):
            raise CodecError(f'chunk_bytes must be an integer, got {chunk_bytes!r}') from None
        if chunk_bytes < 4:
            raise CodecError(f'chunk_bytes must be >= 4, got {chunk_bytes}')
        self.chunk_bytes = chunk_bytes - chunk_bytes % 4
        self.width = width if width is not None else self.header.width
        self.height = height if height is not None else self.header.height
        decoder_class = Evt3Decoder if self.header.format == FORMAT_EVT3 else Evt2Decoder
        self.decoder = decoder_class(width=self.width, height=self.height, backend=backend)

    @property
    def format(self):
        """'evt3' or 'evt2'."""
        return self.header.format

    @property
    def stats(self):
        """Return the decoder's running :class:`DecoderStats`."""
        return self.decoder.stats

    def __iter__(self):
        return self.chunks()

    def chunks(self):
        """Yield ``(events EVENT_DTYPE (n,), triggers TRIGGER_DTYPE (k,))`` in file order.

        At the end of the file a dangling partial word is counted in
        ``stats.trailing_bytes`` (a truncated recording); nothing is raised.
        """
        with self.path.open('rb') as stream:
            stream.seek(self.header.data_offset)
            while True:
                block = stream.read(self.chunk_bytes)
                if not block:
                    break
                yield self.decoder.decode(block)
        self.decoder.finish()


def open_event_file(path, chunk_bytes=DEFAULT_CHUNK_BYTES, width=None, height=None,
                    backend=None):
    """Open a RAW (EVT 3.0 / 2.0) or DAT file for chunked reading, chosen by its header.

    Returns a :class:`RawFileReader` or :class:`~.dat.DatFileReader` (same interface:
    iteration yields ``(events, triggers)``; ``header``, ``stats``, ``format``).
    """
    header = read_header(path)
    if header.format == FORMAT_DAT:
        from .dat import DatFileReader
        return DatFileReader(path, chunk_bytes=chunk_bytes, width=width, height=height)
    if header.format in (FORMAT_EVT3, FORMAT_EVT2):
        return RawFileReader(path, chunk_bytes=chunk_bytes, width=width, height=height,
                             backend=backend)
    raise UnsupportedFormat(f'unsupported format {header.format!r}')   # pragma: no cover


def read_recording(reader):
    """Drain a chunked reader into one :class:`DecodedRecording`."""
    event_parts, trigger_parts = [], []
    for events, triggers in reader:
        event_parts.append(events)
        trigger_parts.append(triggers)
    events = np.concatenate(event_parts) if event_parts else np.empty(0, EVENT_DTYPE)
    triggers = np.concatenate(trigger_parts) if trigger_parts else np.empty(0, TRIGGER_DTYPE)
    return DecodedRecording(events, triggers, reader.header, reader.stats)


def read_raw(path, width=None, height=None, backend=None):
    """Decode a whole RAW file; returns a :class:`DecodedRecording`."""
    return read_recording(RawFileReader(path, width=width, height=height, backend=backend))


def read_events(path, width=None, height=None, backend=None):
    """Decode a whole RAW or DAT file; returns a :class:`DecodedRecording`."""
    return read_recording(open_event_file(path, width=width, height=height, backend=backend))
