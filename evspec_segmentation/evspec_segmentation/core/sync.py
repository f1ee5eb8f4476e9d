"""Approximate time pairing of two streams (colour and depth) by their stamps.

:class:`StampPairer` is the ``message_filters.ApproximateTimeSynchronizer`` idea reduced to
two streams with a hard tolerance and bounded memory, with every item that can never be
paired counted instead of silently forgotten:

- an arriving item pairs with the pending item of the other stream nearest in stamp, if
  ``|Δt| ≤ tolerance_s``; pending items older than either paired item are dropped (counted
  ``unpaired_<stream>``): the streams are time ordered, so they can no longer pair;
- a pending item older than the other stream's newest stamp minus the tolerance is
  dropped the same way, and at most ``max_pending`` items wait per stream (drop-oldest);
- a stamp more than the tolerance *behind* its stream's last stamp (a bag loop, a
  restarted publisher) clears everything pending (``time_resets``).

Pure Python; no rclpy.
"""

import collections

__all__ = ['StampPairer', 'STREAMS']

STREAMS = ('colour', 'depth')


class StampPairer:
    """Pair ``colour`` and ``depth`` items whose stamps [s] differ by ≤ ``tolerance_s``."""

    def __init__(self, tolerance_s=0.5, max_pending=8):
        if not tolerance_s >= 0:
            raise ValueError(f'tolerance_s must be >= 0 [s], got {tolerance_s!r}')
        if int(max_pending) < 1:
            raise ValueError(f'max_pending must be >= 1, got {max_pending!r}')
        self.tolerance_s = float(tolerance_s)
        self.max_pending = int(max_pending)
        self.pending = {s: collections.deque() for s in STREAMS}
        self.last_stamp = {s: None for s in STREAMS}
        self.counters = collections.Counter()

    @staticmethod
    def _other(stream):
        return 'depth' if stream == 'colour' else 'colour'

    def clear(self):
        """Forget every pending item (not counted as drops) and the last stamps."""
        for s in STREAMS:
            self.pending[s].clear()
            self.last_stamp[s] = None

    def _drop_older(self, stream, stamp_s):
        queue = self.pending[stream]
        while queue and queue[0][0] < stamp_s:
            queue.popleft()
            self.counters[f'unpaired_{stream}'] += 1

    def add(self, stream, stamp_s, item):
        """Add an item; return ``(colour_item, depth_item, stamp_colour, stamp_depth)`` or None."""
        if stream not in STREAMS:
            raise ValueError(f'stream must be one of {STREAMS}, got {stream!r}')
        stamp_s = float(stamp_s)
        last = self.last_stamp[stream]
        if last is not None and stamp_s < last - self.tolerance_s:
            self.counters['time_resets'] += 1
            self.clear()
        last = self.last_stamp[stream]
        self.last_stamp[stream] = stamp_s if last is None else max(last, stamp_s)
        other = self._other(stream)
        candidates = self.pending[other]
        best, best_dt = None, None
        for index, (t, _) in enumerate(candidates):
            dt = abs(t - stamp_s)
            if dt <= self.tolerance_s and (best_dt is None or dt < best_dt):
                best, best_dt = index, dt
        if best is not None:
            t_other, other_item = candidates[best]
            del candidates[best]
            self._drop_older(other, t_other)
            self._drop_older(stream, stamp_s)
            self.counters['paired'] += 1
            if stream == 'colour':
                return item, other_item, stamp_s, t_other
            return other_item, item, t_other, stamp_s
        # no partner yet: wait, bounded; the other stream's old items can never pair now
        self._drop_older(other, stamp_s - self.tolerance_s)
        queue = self.pending[stream]
        queue.append((stamp_s, item))
        while len(queue) > self.max_pending:
            queue.popleft()
            self.counters[f'unpaired_{stream}'] += 1
        self._drop_older(stream, self._newest(other) - self.tolerance_s)
        return None

    def _newest(self, stream):
        last = self.last_stamp[stream]
        return float('-inf') if last is None else last
