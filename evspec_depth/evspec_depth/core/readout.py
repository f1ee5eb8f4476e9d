"""Is the sensor's readout saturated? Busy runs of the event stream at the readout limit.

An event camera reads its pixels out serially: at most ``limit`` events per µs (Gen3 VGA
≈ 50 Mev/s, DESIGN §5). When more fire, they wait in the sensor's FIFO and leave it
stamped late — a delay common to every event of that moment, tens to ~160 µs (the FIFO's
depth) — and a full FIFO drops them. For structured light a late event is a wrong line:
a dense canopy scan with OFF events enabled ran the readout at its limit for 6.4 ms of its
13 ms and read 5.6 cm RMSE; with the OFF threshold raised (``bias_diff_off`` 221 → 150)
its longest busy run was 0.38 ms and it read 1.0 cm (doc/measurements.md, "Readout
saturation").

:class:`ReadoutMonitor` sees only the decoded stream: per µs of sensor time it counts the
events; a µs with at least ``BUSY_FRACTION`` of the limit is *busy*, and consecutive busy
µs form a run. A line of the projector alone keeps the readout busy for ≤ ~12 µs on a
bright plane (one line period is 18 µs); a run of ``saturated_run_us`` (1 ms) means the
FIFO is backed up.
"""

import numpy as np

from .backend import numba_kernels, resolve_backend

READOUT_LIMIT_MEV_S = 50.0
"""Readout limit of the virtual rig's Gen3 VGA sensor [Mev/s = events per µs]."""
BUSY_FRACTION = 0.95
"""A µs is busy when it carries at least this fraction of the limit."""
SATURATED_RUN_US = 1000.0
"""A busy run at least this long [µs] counts as a saturated readout."""


class ReadoutMonitor:
    """Busy runs of the decoded event stream at the readout limit (module docstring).

    Feed the events of each packet in stream order with :meth:`add` (their ``t`` [µs]).
    Counters: ``busy_us`` (busy µs seen), ``saturated_runs`` (runs ≥ ``saturated_run_us``),
    ``longest_run_us`` (the longest run since :meth:`take_longest` was last called; a run
    still open counts with its length so far). Times earlier than the last µs seen (a
    reordered or repeated packet) are counted into that µs; a jump back by more than
    ``reset_us`` (a bag loop) closes the open run and starts afresh.
    """

    def __init__(self, limit_mev_s=READOUT_LIMIT_MEV_S, saturated_run_us=SATURATED_RUN_US,
                 reset_us=1_000_000, backend=None):
        if not limit_mev_s > 0:
            raise ValueError(f'limit_mev_s must be > 0, got {limit_mev_s}')
        self.backend = resolve_backend(backend)
        self.threshold = BUSY_FRACTION * float(limit_mev_s)
        self.saturated_run_us = float(saturated_run_us)
        self.reset_us = int(reset_us)
        self.busy_us = 0
        self.saturated_runs = 0
        self.longest_run_us = 0
        self._bin = None          # the last µs seen
        self._count = 0           # its events so far
        self._run = 0             # busy µs of the open run before the last µs

    def add(self, t_us):
        """Count the events of one packet (``t_us`` int array [µs], stream order)."""
        t = np.asarray(t_us, np.int64)
        if t.size == 0:
            return
        if self.backend == 'numba':
            self._add_numba(t)
            return
        if self._bin is not None and int(t[0]) < self._bin - self.reset_us:
            # time went back (bag loop): close the last µs and its run, start afresh
            self._close(np.zeros(1 if self._count >= self.threshold else 0, np.int64), 1)
            self._finish(np.array([self._run]))
            self._bin, self._count, self._run = None, 0, 0
        start = int(t[0]) if self._bin is None else self._bin
        offsets = np.sort(np.maximum(t - start, 0), kind='stable')
        # idle stretches shortened to one idle µs: the same runs, bins however long the
        # packet spans (a sparse stream's packet can span seconds)
        steps = np.minimum(np.diff(offsets, prepend=0), 2)
        counts = np.bincount(np.cumsum(steps))
        counts[0] += self._count
        last = counts.size - 1
        busy = np.flatnonzero(counts[:last] >= self.threshold)
        last_count = int(counts[last])
        # every µs before the last is complete; the last may go on in the next packet
        self._close(busy, last)
        self._bin = start + int(offsets[-1])
        self._count = last_count
        self.longest_run_us = max(self.longest_run_us,
                                  self._run + int(self._count >= self.threshold))

    def _add_numba(self, t):
        state = np.array([-1 if self._bin is None else self._bin, self._count, self._run,
                          self.busy_us, self.longest_run_us, self.saturated_runs,
                          int(self._bin is not None)], np.int64)
        numba_kernels().readout_runs(t, float(self.threshold), float(self.saturated_run_us),
                                     self.reset_us, state)
        self._bin, self._count, self._run = int(state[0]), int(state[1]), int(state[2])
        self.busy_us, self.longest_run_us = int(state[3]), int(state[4])
        self.saturated_runs = int(state[5])

    def _close(self, busy, complete):
        """Account the busy µs ``busy`` (sorted offsets among the first ``complete``)."""
        self.busy_us += int(busy.size)
        if busy.size == 0:
            if complete:
                self._finish(np.array([self._run]))
                self._run = 0
            return
        breaks = np.flatnonzero(np.diff(busy) != 1)
        firsts = np.concatenate(([0], breaks + 1))
        lasts = np.concatenate((breaks, [busy.size - 1]))
        lengths = lasts - firsts + 1
        if busy[0] == 0:
            lengths[0] += self._run            # the open run goes on
        else:
            self._finish(np.array([self._run]))    # it ended before these µs
        if busy[-1] == complete - 1:
            self._run = int(lengths[-1])       # still open at the last complete µs
            lengths = lengths[:-1]
        else:
            self._run = 0
        self._finish(lengths)
        self.longest_run_us = max(self.longest_run_us, self._run)

    def _finish(self, lengths):
        """Close busy runs of ``lengths`` µs (zeros allowed)."""
        if lengths.size:
            self.longest_run_us = max(self.longest_run_us, int(lengths.max()))
            self.saturated_runs += int(np.count_nonzero(lengths >= self.saturated_run_us))

    def warm_up(self):
        """Compile the kernel for decoded events (a strided ``t`` field) and start afresh."""
        from evspec_driver.core.events import EVENT_DTYPE
        events = np.zeros(3, EVENT_DTYPE)
        events['t'] = (0, 0, 2)
        self.add(events['t'])
        self.add(np.ascontiguousarray(events['t']))
        self.busy_us = self.saturated_runs = self.longest_run_us = 0
        self._bin, self._count, self._run = None, 0, 0

    def take_longest(self):
        """Return the longest run [µs] since the last call and start a new window."""
        longest = self.longest_run_us
        self.longest_run_us = self._run
        return longest
