"""The ``%`` text header of Prophesee RAW and DAT files: split, parse, detect format/geometry.

A Prophesee file starts with ASCII lines beginning with ``%`` (``% key value``), then binary
data. What the header says, and what this module makes of it:

- format: ``% evt 3.0`` / ``% evt 2.0`` (OpenEB <= 3), ``% format EVT3;height=720;width=1280``
  (OpenEB >= 4) or, for DAT, ``% Data file containing CD events``. Without any format line
  the plugin name decides as OpenEB did for old recordings (Gen3 plugins wrote EVT 2.0,
  Gen4 plugins EVT 3.0).
- geometry: ``% geometry 1280x720``, the ``width=/height=`` of the format line, DAT's
  ``% Width`` / ``% Height``, else the sensor implied by ``% plugin_name``
  (``hal_plugin_gen3_fx3`` -> 640x480, ``..._gen41_...`` -> 1280x720).
- the header ends at the first byte that does not start a ``%`` line, or right after a
  ``% end`` line (OpenEB >= 4 writes one).
"""

import re
from dataclasses import dataclass, field
from pathlib import Path

from .codec_errors import NotAPropheseeFile, TruncatedInput, UnsupportedFormat

MAX_HEADER_BYTES = 1 << 20     # a longer run of '%' lines is not a Prophesee header

FORMAT_EVT3 = 'evt3'
FORMAT_EVT2 = 'evt2'
FORMAT_DAT = 'dat'

# plugin / sensor name fragment -> (width, height, format its recordings use by default)
_SENSOR_BY_NAME = (
    ('gen41', (1280, 720, FORMAT_EVT3)),
    ('imx636', (1280, 720, FORMAT_EVT3)),
    ('imx646', (1280, 720, FORMAT_EVT3)),
    ('gen4', (1280, 720, FORMAT_EVT3)),
    ('genx320', (320, 320, FORMAT_EVT3)),
    ('gen31', (640, 480, FORMAT_EVT2)),
    ('gen3', (640, 480, FORMAT_EVT2)),
)

DAT_EVENT_CD = 0x0C
DAT_EVENT_2D = 0x00
DAT_EVENT_TRIGGER = 0x0E
DAT_EVENT_SIZE = 8


@dataclass(frozen=True)
class PropheseeHeader:
    """What the header of one file says.

    lines:          header lines as written, without the line end (``'% evt 3.0'``).
    fields:         ``{key: value}`` from ``% key value`` lines (first occurrence wins).
    format:         'evt3', 'evt2' or 'dat'.
    format_source:  which line decided the format ('evt', 'format', 'dat', 'plugin_name').
    width, height:  sensor size [pixels] or ``None`` if the header does not tell.
    data_offset:    byte offset of the first data byte (DAT: after the type/size bytes).
    dat_event_type, dat_event_size, dat_version: DAT only (else ``None``).
    """

    lines: tuple
    fields: dict = field(hash=False)
    format: str
    format_source: str
    width: object
    height: object
    data_offset: int
    dat_event_type: object = None
    dat_event_size: object = None
    dat_version: object = None


def split_header(prefix, at_end_of_file):
    """Split the ``%`` lines off the start of ``prefix`` (bytes).

    at_end_of_file: True when ``prefix`` is the whole file (so a header line without a
    newline means the file was truncated inside its header).
    Returns ``(lines, data_offset)``. Raises :class:`NotAPropheseeFile` (empty file, no
    ``%`` header, header too long) or :class:`TruncatedInput` (file ends inside a line).
    """
    if len(prefix) == 0:
        raise NotAPropheseeFile('empty file')
    if prefix[:1] != b'%':
        raise NotAPropheseeFile("no Prophesee '%' header at the start of the file")
    lines = []
    position = 0
    while position < len(prefix) and prefix[position:position + 1] == b'%':
        end = prefix.find(b'\n', position)
        candidate = prefix[position:end if end >= 0 else len(prefix)].rstrip(b'\r')
        if lines and not _is_text(candidate):
            break     # binary data that happens to start with '%' (0x25)
        if end < 0:
            if at_end_of_file:
                raise TruncatedInput(
                    f'file ends inside its header (line {len(lines) + 1} has no newline)')
            raise NotAPropheseeFile(f'header longer than {MAX_HEADER_BYTES} bytes')
        if not _is_text(candidate):
            raise NotAPropheseeFile('the first line starts with % but is not text')
        line = candidate.decode('ascii')
        lines.append(line)
        position = end + 1
        if line.strip().lower() == '% end':
            break
    if position >= len(prefix) and not at_end_of_file:
        raise NotAPropheseeFile(f'header longer than {MAX_HEADER_BYTES} bytes')
    return lines, position


_TEXT_LINE = re.compile(rb'[\x20-\x7e\t]*')


def _is_text(line):
    """Tell whether ``line`` (bytes) is printable ASCII (tabs allowed)."""
    return _TEXT_LINE.fullmatch(line) is not None


def _header_fields(lines):
    fields = {}
    for line in lines:
        text = line[1:].strip()
        if not text:
            continue
        key, _, value = text.partition(' ')
        fields.setdefault(key, value.strip())
    return fields


def _sensor_from_name(name):
    lowered = name.lower()
    for fragment, sensor in _SENSOR_BY_NAME:
        if fragment in lowered:
            return sensor
    return None


def _positive_int(text, what):
    try:
        value = int(text)
    except ValueError:
        raise UnsupportedFormat(f'header {what} {text!r} is not an integer') from None
    if value <= 0:
        raise UnsupportedFormat(f'header {what} {value} is not positive')
    return value


def parse_header(prefix, at_end_of_file, file_name=''):
    """Parse the header at the start of ``prefix`` (bytes) into a :class:`PropheseeHeader`.

    at_end_of_file: True when ``prefix`` holds the whole file. file_name: used only to
    recognise a ``.dat`` file whose header names no content type.
    Raises :class:`NotAPropheseeFile`, :class:`TruncatedInput` or :class:`UnsupportedFormat`.
    """
    lines, offset = split_header(prefix, at_end_of_file)
    fields = _header_fields(lines)
    lowered = {key.lower(): value for key, value in reversed(list(fields.items()))}
    width = height = None
    event_format = source = None

    if 'data' in lowered and lowered['data'].lower().startswith('file containing'):
        event_format, source = FORMAT_DAT, 'dat'
    elif 'evt' in lowered:
        version = lowered['evt'].strip()
        event_format = {'3.0': FORMAT_EVT3, '2.0': FORMAT_EVT2}.get(version)
        if event_format is None:
            raise UnsupportedFormat(f"header says '% evt {version}'; only EVT 3.0, EVT 2.0 "
                                    'and DAT are supported')
        source = 'evt'
    elif 'format' in lowered:
        parts = [part.strip() for part in lowered['format'].split(';')]
        name = parts[0].upper()
        event_format = {'EVT3': FORMAT_EVT3, 'EVT30': FORMAT_EVT3, 'EVT3.0': FORMAT_EVT3,
                        'EVT2': FORMAT_EVT2, 'EVT20': FORMAT_EVT2,
                        'EVT2.0': FORMAT_EVT2}.get(name)
        if event_format is None:
            raise UnsupportedFormat(f"header says '% format {parts[0]}'; only EVT3, EVT2 and "
                                    'DAT are supported')
        source = 'format'
        options = dict(part.partition('=')[::2] for part in parts[1:] if '=' in part)
        if 'width' in options and 'height' in options:
            width = _positive_int(options['width'], 'width')
            height = _positive_int(options['height'], 'height')
    elif str(file_name).lower().endswith('.dat'):
        event_format, source = FORMAT_DAT, 'dat'

    if 'geometry' in lowered and width is None:
        match = re.fullmatch(r'\s*(\d+)\s*[xX]\s*(\d+)\s*', lowered['geometry'])
        if match is None:
            raise UnsupportedFormat(f"header geometry {lowered['geometry']!r} is not WxH")
        width = _positive_int(match.group(1), 'width')
        height = _positive_int(match.group(2), 'height')
    if width is None and 'width' in lowered and 'height' in lowered:
        width = _positive_int(lowered['width'], 'Width')
        height = _positive_int(lowered['height'], 'Height')
    sensor_name = lowered.get('plugin_name', '') or lowered.get('sensor_name', '')
    sensor = _sensor_from_name(sensor_name) if sensor_name else None
    if width is None and sensor is not None:
        width, height = sensor[0], sensor[1]
    if event_format is None:
        if sensor is None:
            raise UnsupportedFormat('the header names no event format (no "% evt", '
                                    '"% format" or known "% plugin_name" line)')
        event_format, source = sensor[2], 'plugin_name'

    dat_type = dat_size = dat_version = None
    if event_format == FORMAT_DAT:
        if len(prefix) < offset + 2:
            raise TruncatedInput('DAT file ends before its event type and size bytes')
        dat_type, dat_size = prefix[offset], prefix[offset + 1]
        if dat_type not in (DAT_EVENT_2D, DAT_EVENT_CD, DAT_EVENT_TRIGGER):
            raise UnsupportedFormat(f'DAT event type 0x{dat_type:02x} is not supported '
                                    '(CD 0x0c, 2D 0x00, trigger 0x0e)')
        if dat_size != DAT_EVENT_SIZE:
            raise UnsupportedFormat(f'DAT event size {dat_size} is not {DAT_EVENT_SIZE} bytes')
        version_text = lowered.get('version', '2').strip() or '2'
        dat_version = int(version_text) if version_text.isdigit() else 2
        offset += 2
    return PropheseeHeader(lines=tuple(lines), fields=fields, format=event_format,
                           format_source=source, width=width, height=height,
                           data_offset=offset, dat_event_type=dat_type,
                           dat_event_size=dat_size, dat_version=dat_version)


def read_header(path):
    """Read and parse the header of the file at ``path`` (see :func:`parse_header`)."""
    path = Path(path)
    with path.open('rb') as stream:
        prefix = stream.read(MAX_HEADER_BYTES + 2)
        at_end = len(stream.read(1)) == 0
    return parse_header(prefix, at_end_of_file=at_end, file_name=path.name)
