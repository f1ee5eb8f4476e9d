"""raw_info FILE: decode a Prophesee RAW (EVT 3.0 / EVT 2.0) or DAT file and summarise it.

Prints a few human-readable lines, then one JSON object as the last line of stdout
(DESIGN §6) with at least ``count, on, t_first, t_last, x_max, y_max, sum_x, sum_y,
sum_t_mod_1e9`` plus the format, geometry, header lines, trigger count, the decoder's
dropped / invalid word counters, the first and last three events and ``decode_s``.

Exit status: 0 on success; 1 when the file decoded but was truncated (a partial last word
or record; the JSON is still printed); 2 when the file cannot be decoded at all (missing,
not a Prophesee file, unsupported format, header cut short). Problems are reported as one
line on stderr: ``raw_info: FILE: problem``.
"""

import argparse
import json
import sys
import time

import numpy as np

from ..core.codec_errors import CodecError
from ..core.raw_file import DEFAULT_CHUNK_BYTES, open_event_file

EDGE_EVENTS = 3   # first / last events reported


class EventStreamSummary:
    """Order-aware running summary of decoded CD events (fed chunk by chunk).

    Sums are exact Python integers; ``sum_t_mod_1e9`` is ``sum(t) mod 10**9`` with t [us].
    """

    def __init__(self):
        self.count = 0
        self.on = 0
        self.triggers = 0
        self.t_first = None
        self.t_last = None
        self.x_max = None
        self.y_max = None
        self.sum_x = 0
        self.sum_y = 0
        self.sum_t = 0
        self.first_events = []
        self.last_events = []

    def add(self, events, triggers):
        """Account for one chunk: ``EVENT_DTYPE`` (n,) events, ``TRIGGER_DTYPE`` (k,) triggers."""
        self.triggers += int(triggers.size)
        if events.size == 0:
            return
        if self.t_first is None:
            self.t_first = int(events['t'][0])
        self.t_last = int(events['t'][-1])
        self.count += int(events.size)
        self.on += int(np.count_nonzero(events['p']))
        x_max = int(events['x'].max())
        y_max = int(events['y'].max())
        self.x_max = x_max if self.x_max is None else max(self.x_max, x_max)
        self.y_max = y_max if self.y_max is None else max(self.y_max, y_max)
        self.sum_x += int(events['x'].sum(dtype=np.int64))
        self.sum_y += int(events['y'].sum(dtype=np.int64))
        self.sum_t += int(events['t'].sum(dtype=np.int64))
        as_lists = [[int(e['t']), int(e['x']), int(e['y']), int(e['p'])]
                    for e in events[:EDGE_EVENTS]]
        if len(self.first_events) < EDGE_EVENTS:
            self.first_events = (self.first_events + as_lists)[:EDGE_EVENTS]
        tail = [[int(e['t']), int(e['x']), int(e['y']), int(e['p'])]
                for e in events[-EDGE_EVENTS:]]
        self.last_events = (self.last_events + tail)[-EDGE_EVENTS:]

    def as_dict(self):
        """Return the DESIGN §6 keys (``t_first`` etc. are ``None`` for a file without events)."""
        return {
            'count': self.count, 'on': self.on, 't_first': self.t_first,
            't_last': self.t_last, 'x_max': self.x_max, 'y_max': self.y_max,
            'sum_x': self.sum_x, 'sum_y': self.sum_y,
            'sum_t_mod_1e9': self.sum_t % 1_000_000_000, 'triggers': self.triggers,
            'first_events_t_x_y_p': self.first_events,
            'last_events_t_x_y_p': self.last_events,
        }


def summarize_file(path, chunk_bytes=DEFAULT_CHUNK_BYTES, width=None, height=None,
                   backend=None):
    """Decode ``path`` chunk by chunk; returns ``(report dict, decoder stats)``.

    Raises :class:`CodecError` (bad file) or ``OSError`` (unreadable file).
    """
    start = time.perf_counter()
    reader = open_event_file(path, chunk_bytes=chunk_bytes, width=width, height=height,
                             backend=backend)
    summary = EventStreamSummary()
    decode_s = 0.0
    chunk_start = time.perf_counter()
    for events, triggers in reader:
        decode_s += time.perf_counter() - chunk_start
        summary.add(events, triggers)
        chunk_start = time.perf_counter()
    decode_s += time.perf_counter() - chunk_start
    header = reader.header
    report = summary.as_dict()
    report.update({
        'file': str(path),
        'format': header.format,
        'width': reader.width,
        'height': reader.height,
        'header': list(header.lines),
        'backend': getattr(reader.decoder, 'backend', 'numpy'),
    })
    stats = reader.stats
    for name in ('words', 'dropped_words', 'unknown_types', 'other_words', 'out_of_bounds',
                 'invalid_events', 'time_loops', 'time_backwards', 'trailing_bytes'):
        report[name] = getattr(stats, name)
    report['decode_s'] = round(decode_s, 6)
    report['total_s'] = round(time.perf_counter() - start, 6)
    return report, stats


def main(argv=None):
    """Console entry point; returns the exit status (0 ok, 1 truncated, 2 not decodable)."""
    parser = argparse.ArgumentParser(
        prog='raw_info', description='Decode a Prophesee RAW (EVT 3.0 / 2.0) or DAT file and '
                                     'print a summary; the last stdout line is JSON.')
    parser.add_argument('file', help='path of the .raw or .dat file')
    parser.add_argument('--chunk-mib', type=float, default=DEFAULT_CHUNK_BYTES / (1 << 20),
                        help='bytes read per chunk [MiB] (default %(default)s)')
    parser.add_argument('--width', type=int, default=None,
                        help='sensor width [pixels], overrides the header')
    parser.add_argument('--height', type=int, default=None,
                        help='sensor height [pixels], overrides the header')
    parser.add_argument('--backend', choices=('numpy', 'numba'), default=None,
                        help='decoder implementation (default: numba if installed)')
    args = parser.parse_args(argv)
    chunk_bytes = max(int(args.chunk_mib * (1 << 20)), 8)
    try:
        report, stats = summarize_file(args.file, chunk_bytes=chunk_bytes, width=args.width,
                                       height=args.height, backend=args.backend)
    except CodecError as error:
        print(f'raw_info: {args.file}: {error}', file=sys.stderr)
        return 2
    except OSError as error:
        print(f'raw_info: {args.file}: {error.strerror or error}', file=sys.stderr)
        return 2
    print(f"{report['file']}: {report['format']} {report['width']}x{report['height']}, "
          f"{report['count']} events ({report['on']} ON), {report['triggers']} triggers, "
          f"t {report['t_first']}..{report['t_last']} us, decoded in {report['decode_s']} s")
    problems = stats.problems()
    if problems:
        print(f'input problems: {problems}')
    print(json.dumps(report))
    if stats.trailing_bytes:
        print(f'raw_info: {args.file}: truncated: {stats.trailing_bytes} trailing bytes do not '
              'make up a whole word/record', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
