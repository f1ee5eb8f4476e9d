"""Per-pixel scan time of the ON events of one scan (first, last, mean or robust mean).

A laser spot crosses a camera pixel once per scan (tens of ns); the pixel answers with one
ON event (a few when it is bright, plus OFF events as it decays). The time map holds, per
pixel, one time [µs after the scan origin] from its ON events:

- ``first``: the earliest ON event (the threshold crossing closest to the spot's passage;
  what the measurements chose: README, "Choices measured");
- ``last``: the latest ON event;
- ``mean``: the mean of the ON events;
- ``robust_mean``: the mean of the ON events within ``cluster_us`` of the pixel's mean
  (a background event far from the spot's passage is left out); pixels with one ON event
  keep it.

OFF events, events outside the scan window and events outside the sensor are not used
(the last two are counted).
"""

from dataclasses import dataclass

import numpy as np

from .backend import numba_kernels, resolve_backend

TIME_STATISTICS = ('first', 'last', 'mean', 'robust_mean')
_STAT_CODES = {name: i for i, name in enumerate(TIME_STATISTICS)}


class TimeMapError(ValueError):
    """An unknown time statistic or an event array of the wrong dtype."""


@dataclass
class TimeMap:
    """Time map of one scan: ``time_us`` (H, W) float32 [µs since the origin], NaN = none.

    ``on_count`` (H, W) uint16: ON events used per pixel; ``used``: events used;
    ``out_of_bounds``: ON events outside the sensor; ``outside_window``: ON events outside
    ``[origin, origin + window)``.
    """

    time_us: np.ndarray
    on_count: np.ndarray
    used: int
    out_of_bounds: int
    outside_window: int


def statistic_code(name):
    """Return the kernel code of a statistic name (raise :class:`TimeMapError`)."""
    if name not in _STAT_CODES:
        raise TimeMapError(f'unknown time statistic {name!r}; expected one of '
                           f'{", ".join(TIME_STATISTICS)}')
    return _STAT_CODES[name]


def kernel_events(events):
    """Return ``events`` with at least two records, for the numba kernels.

    A 0- or 1-record field view is contiguous (numba layout ``C``) while every other is
    strided (``A``): a one-event scan or packet would compile a second version of a kernel
    in the middle of a run (0.5 s here, in the depth worker). The padding is OFF events,
    which every time-map kernel skips before counting anything.
    """
    if events.size >= 2:
        return events
    return np.concatenate([events, np.zeros(2 - events.size, events.dtype)])   # p = 0


def build_time_map(events, origin_us, window_us, width, height, statistic='first',
                   cluster_us=4.0, backend=None):
    """Build the :class:`TimeMap` of ``events`` (``EVENT_DTYPE``) for one scan.

    ``origin_us``: sensor time of the scan origin (trigger) [µs]; ``window_us``: events at
    ``origin ≤ t < origin + window`` are used [µs].
    """
    code = statistic_code(statistic)
    for name in ('t', 'x', 'y', 'p'):
        if events.dtype.names is None or name not in events.dtype.names:
            raise TimeMapError('events must be a structured array with fields t, x, y, p')
    n = width * height
    out_time = np.empty(n, np.float32)
    out_count = np.empty(n, np.uint16)
    if resolve_backend(backend) == 'numba':
        k = numba_kernels()
        events = kernel_events(events)
        # strided field views: the kernel reads the records in place (no copies)
        used, oob, outside = k.time_map(
            events['t'], events['x'], events['y'], events['p'],
            np.int64(origin_us), float(window_us), int(width), int(height), code,
            float(cluster_us), out_time, out_count)
    else:
        used, oob, outside = _time_map_numpy(events, origin_us, window_us, width, height,
                                             code, cluster_us, out_time, out_count)
    return TimeMap(out_time.reshape(height, width), out_count.reshape(height, width),
                   int(used), int(oob), int(outside))


def _time_map_numpy(events, origin_us, window_us, width, height, code, cluster_us,
                    out_time, out_count):
    on = events[events['p'] != 0]
    x = on['x'].astype(np.int64)
    y = on['y'].astype(np.int64)
    inside = (x < width) & (y < height)
    oob = int(np.count_nonzero(~inside))
    rel = (on['t'] - np.int64(origin_us)).astype(np.float64)
    in_window = inside & (rel >= 0) & (rel < window_us)
    outside = int(np.count_nonzero(inside & ~in_window))
    idx = (y * width + x)[in_window]
    rel = rel[in_window]
    n = width * height
    counts = np.bincount(idx, minlength=n)
    out_count[:] = np.minimum(counts, 65535).astype(np.uint16)
    out_time[:] = np.nan
    ordered = bool(rel.size < 2 or np.all(rel[1:] >= rel[:-1]))
    forward = np.arange(rel.size) if ordered else np.argsort(rel, kind='stable')
    if code == 0:                       # the last assignment wins: write latest first
        order = forward[::-1]
        out_time[idx[order]] = rel[order]
    elif code == 1:
        out_time[idx[forward]] = rel[forward]
    else:
        sums = np.bincount(idx, weights=rel, minlength=n)
        has = counts > 0
        mean = np.zeros(n)
        mean[has] = sums[has] / counts[has]
        if code == 2:
            out_time[has] = mean[has]
        else:
            order = forward[::-1]
            first = np.full(n, np.nan)
            first[idx[order]] = rel[order]
            near = np.abs(rel - mean[idx]) <= cluster_us
            s2 = np.bincount(idx[near], weights=rel[near], minlength=n)
            c2 = np.bincount(idx[near], minlength=n)
            robust = np.where(c2 > 0, s2 / np.maximum(c2, 1), first)
            robust = np.where(counts > 1, robust, first)
            out_time[has] = robust[has]
    return int(idx.size), oob, outside
