"""Prophesee DAT files: a streaming record decoder, a chunked file reader and a writer.

Layout (little endian): the ``%`` header (``% Data file containing CD events``,
``% Version 2``, ``% Width 640``, ``% Height 480``), one byte event type (0x0C CD, 0x00
generic 2-D event, 0x0E external trigger), one byte event size (8), then 8-byte records:

- CD / 2-D (version 2): uint32 t [us]; uint32 with x in bits 13..0, y in bits 27..14,
  polarity in bits 31..28 (OpenEB's ``Event2d::RawEvent``). Version 1 files: x bits 8..0,
  y bits 16..9, polarity bit 17.
- trigger: uint32 t [us]; uint32 with edge in bits 3..0 and channel id in bits 31..26.

Times are the 32-bit values of the file (OpenEB does not extend them). Records with a
polarity/edge other than 0 or 1 are dropped (``stats.invalid_events``); events outside the
header's geometry are dropped (``stats.out_of_bounds``).
"""

from pathlib import Path

import numpy as np

from .codec_errors import (CodecError, DecoderStats, EventOutOfRangeError, UnsupportedFormat,
                           as_byte_array, validate_geometry)
from .events import EVENT_DTYPE, TRIGGER_DTYPE
from .evt3 import _field
from .prophesee_header import (DAT_EVENT_2D, DAT_EVENT_CD, DAT_EVENT_SIZE, DAT_EVENT_TRIGGER,
                               FORMAT_DAT, read_header)

RECORD_DTYPE = np.dtype([('t', '<u4'), ('data', '<u4')])
DEFAULT_CHUNK_BYTES = 8 << 20


class DatDecoder:
    """Stateful decoder of DAT records (the bytes after the header's type/size bytes).

    event_type: 0x0C (CD), 0x00 (2-D, decoded as CD) or 0x0E (trigger); version: header
    ``% Version`` (1 or 2); width, height: sensor size [pixels] or ``None``.
    Packets may be split anywhere; :meth:`finish` counts an incomplete last record.
    """

    def __init__(self, event_type=DAT_EVENT_CD, version=2, width=None, height=None):
        if event_type not in (DAT_EVENT_CD, DAT_EVENT_2D, DAT_EVENT_TRIGGER):
            raise UnsupportedFormat(f'DAT event type 0x{event_type:02x} is not supported')
        self.event_type = event_type
        self.version = version
        self.width, self.height = validate_geometry(width, height)
        self.stats = DecoderStats()
        self._pending = b''

    def decode(self, data):
        """Decode one packet.

        Returns ``(events, triggers)``: ``EVENT_DTYPE`` (n,) and ``TRIGGER_DTYPE`` (k,).
        """
        raw = as_byte_array(data)
        if self._pending:
            raw = np.concatenate((np.frombuffer(self._pending, dtype=np.uint8), raw))
            self._pending = b''
        usable = raw.size - raw.size % DAT_EVENT_SIZE
        if usable != raw.size:
            self._pending = raw[usable:].tobytes()
        records = raw[:usable].view(RECORD_DTYPE)
        self.stats.words += records.size
        if self.event_type == DAT_EVENT_TRIGGER:
            return np.empty(0, EVENT_DTYPE), self._triggers(records)
        return self._events(records), np.empty(0, TRIGGER_DTYPE)

    def finish(self):
        """Mark the end of the file; returns (and counts) the bytes of an incomplete record."""
        trailing = len(self._pending)
        self.stats.trailing_bytes += trailing
        self._pending = b''
        return trailing

    def _events(self, records):
        data = records['data']
        if self.version >= 2:
            x, y, p = data & 0x3FFF, (data >> 14) & 0x3FFF, data >> 28
        else:
            x, y, p = data & 0x1FF, (data >> 9) & 0xFF, (data >> 17) & 1
        valid_polarity = p <= 1
        inside = np.ones(records.size, dtype=bool)
        if self.width is not None:
            inside &= x < self.width
        if self.height is not None:
            inside &= y < self.height
        keep = valid_polarity & inside
        self.stats.invalid_events += int(records.size - np.count_nonzero(valid_polarity))
        self.stats.out_of_bounds += int(np.count_nonzero(valid_polarity & ~inside))
        if not keep.all():
            records, x, y, p = records[keep], x[keep], y[keep], p[keep]
        events = np.empty(records.size, dtype=EVENT_DTYPE)
        events['t'] = records['t']
        events['x'] = x
        events['y'] = y
        events['p'] = p
        self.stats.events += events.size
        return events

    def _triggers(self, records):
        data = records['data']
        edge = data & 0xF
        keep = edge <= 1
        self.stats.invalid_events += int(records.size - np.count_nonzero(keep))
        if not keep.all():
            records, data, edge = records[keep], data[keep], edge[keep]
        triggers = np.empty(records.size, dtype=TRIGGER_DTYPE)
        triggers['t'] = records['t']
        triggers['id'] = data >> 26
        triggers['p'] = edge
        self.stats.triggers += triggers.size
        return triggers


class DatFileReader:
    """Chunked reader of one DAT file: ``for events, triggers in reader: ...``.

    path: the file; chunk_bytes: bytes read per chunk; width/height: override the header's
    geometry. Raises :class:`CodecError` subclasses for a file that is not a DAT file.
    ``header`` is the :class:`PropheseeHeader`, ``stats`` the decoder counters.
    """

    def __init__(self, path, chunk_bytes=DEFAULT_CHUNK_BYTES, width=None, height=None,
                 backend=None):
        del backend   # DAT needs no compiled path; accepted for a uniform reader interface
        self.path = Path(path)
        self.header = read_header(self.path)
        if self.header.format != FORMAT_DAT:
            raise UnsupportedFormat(f'{self.path.name} is a {self.header.format} RAW file, '
                                    'not DAT')
        if int(chunk_bytes) < DAT_EVENT_SIZE:
            raise CodecError(f'chunk_bytes must be >= {DAT_EVENT_SIZE}, got {chunk_bytes}')
        self.chunk_bytes = int(chunk_bytes) - int(chunk_bytes) % DAT_EVENT_SIZE
        self.width = width if width is not None else self.header.width
        self.height = height if height is not None else self.header.height
        self.decoder = DatDecoder(self.header.dat_event_type, self.header.dat_version,
                                  self.width, self.height)

    @property
    def format(self):
        return FORMAT_DAT

    @property
    def stats(self):
        return self.decoder.stats

    def __iter__(self):
        return self.chunks()

    def chunks(self):
        """Yield ``(events, triggers)`` per chunk in file order (as :meth:`DatDecoder.decode`)."""
        with self.path.open('rb') as stream:
            stream.seek(self.header.data_offset)
            while True:
                block = stream.read(self.chunk_bytes)
                if not block:
                    break
                yield self.decoder.decode(block)
        self.decoder.finish()


def read_dat(path, width=None, height=None):
    """Read a whole DAT file; returns a :class:`~.raw_file.DecodedRecording`."""
    from .raw_file import read_recording
    reader = DatFileReader(path, width=width, height=height)
    return read_recording(reader)


def encode_dat(events=None, triggers=None, width=None, height=None, date=None):
    """Write a DAT file (as bytes) holding CD ``events`` or ``triggers`` (not both).

    events: structured array with t [us] in [0, 2**32), x, y in [0, 2**14), p in {0, 1}.
    triggers: structured array with t [us], id in [0, 64), p in {0, 1}.
    width, height: written as ``% Width`` / ``% Height`` when given.
    """
    if (events is None) == (triggers is None):
        raise CodecError('encode_dat writes either events or triggers')
    lines = ['% Data file containing ' + ('CD' if triggers is None else 'Trigger') + ' events']
    if date is not None:
        lines.append(f'% Date {date}')
    lines.append('% Version 2')
    width, height = validate_geometry(width, height)
    if width is not None:
        lines.append(f'% Width {width}')
    if height is not None:
        lines.append(f'% Height {height}')
    header = ('\n'.join(lines) + '\n').encode('ascii')
    if triggers is None:
        t = np.asarray(_field(events, 't', 'events')).astype(np.int64)
        fields = [(np.asarray(_field(events, name, 'events')).astype(np.int64), limit, name)
                  for name, limit in (('x', 1 << 14), ('y', 1 << 14), ('p', 2))]
        event_type = DAT_EVENT_CD
    else:
        t = np.asarray(_field(triggers, 't', 'triggers')).astype(np.int64)
        fields = [(np.asarray(_field(triggers, name, 'triggers')).astype(np.int64), limit, name)
                  for name, limit in (('id', 64), ('p', 2))]
        event_type = DAT_EVENT_TRIGGER
    for values, limit, name in [(t, 1 << 32, 't [us]')] + fields:
        bad = (values < 0) | (values >= limit)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise EventOutOfRangeError(f'{name} must be in [0, {limit}); element {i} is '
                                       f'{int(values[i])}')
    records = np.empty(t.size, dtype=RECORD_DTYPE)
    records['t'] = t
    if triggers is None:
        x, y, p = (values for values, _, _ in fields)
        records['data'] = x | (y << 14) | (p << 28)
    else:
        trigger_id, p = (values for values, _, _ in fields)
        records['data'] = p | (trigger_id << 26)
    return header + bytes([event_type, DAT_EVENT_SIZE]) + records.tobytes()
