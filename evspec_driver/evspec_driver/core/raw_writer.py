"""Writing Prophesee RAW files (EVT 3.0), header included, so OpenEB tools open them."""

import datetime
from pathlib import Path


def raw_header_bytes(width, height, plugin_name='evspec', date=None, **fields):
    """Return the ASCII ``%`` header of an EVT 3.0 RAW file for a ``width`` x ``height`` sensor.

    Extra ``fields`` become ``% key value`` lines. Ends with ``% end`` as Metavision writes.
    """
    date = date or datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M:%S')
    lines = [f'% date {date}', '% evt 3.0', f'% format EVT3;height={height};width={width}',
             f'% geometry {width}x{height}', f'% plugin_name {plugin_name}']
    lines += [f'% {key} {value}' for key, value in fields.items()]
    lines.append('% end')
    return ('\n'.join(lines) + '\n').encode('ascii')


class RawWriter:
    """Write EVT 3.0 payloads (bytes of little-endian words) into a RAW file, in order."""

    def __init__(self, path, width, height, plugin_name='evspec', **fields):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open('wb')
        self._file.write(raw_header_bytes(width, height, plugin_name, **fields))
        self.bytes_written = 0

    def write(self, payload):
        """Append EVT 3.0 words (bytes-like; an even number of bytes)."""
        if len(payload) % 2:
            raise ValueError(f'{self.path}: EVT 3.0 payload of {len(payload)} bytes is not '
                             'whole 16-bit words')
        self._file.write(payload)
        self.bytes_written += len(payload)

    def close(self):
        """Flush and close the file (safe to call twice)."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
