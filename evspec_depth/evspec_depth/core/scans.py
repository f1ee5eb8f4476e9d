"""Streaming scan assembly: decoded events + triggers → one :class:`Scan` per projector frame.

A projector frame starts with an EXT_TRIGGER rising edge (the projector's vsync wired to
the camera's trigger input) and its events end ``active_scan_us`` + latency later; the rest
of the frame is blanking. :class:`ScanAssembler` cuts the stream into scans:

- **trigger mode**: a scan opens at every rising edge (of ``trigger_channel``, any if None)
  and closes as soon as sensor time passes ``origin + close_after_us`` (the end of the
  active scan plus a latency tail, default 1 ms: the scan is handed on ~1 ms after its
  last event instead of waiting for the next trigger), or at the next trigger. A trigger
  that does not come ``missing_margin_us`` after it was due is replaced by the phase-locked
  origin ``last origin + frame_period_us`` (``origin_source='locked'``, counted in
  ``missed_triggers``);
- **gap mode** (no trigger ever seen, or ``use_triggers=False``): a scan is a burst of
  activity between blanking gaps. Activity is counted in ``bin_us`` bins; a bin with at
  least ``active_events_per_bin`` events is active, ``gap_us`` of inactive bins separate
  scans. Its origin is estimated from the first active bin (``origin_source='gap'``) and
  refined by :func:`.origin.refine_origin`; :meth:`ScanAssembler.lock_phase` then locks the
  following scans to it (``locked``), exactly like missing triggers. With
  ``use_triggers`` the first ``STARTUP_BURSTS`` bursts seen before any trigger (after a
  start or a reset) are not handed on (``startup_bursts_skipped``): the next frame's
  trigger will give the true origin, while a burst's origin rests on a guessed depth
  (``nominal_depth_m``; a plane at 0.7 m read 1.04–1.07 m on the scan that opened a
  running stream) — a stream that shows no trigger by then is treated as trigger-less.

Rig states (:class:`RigTimeline`) tell which projector mode held at a sensor time: a scan
whose origin falls in a non-SCAN state (a FLASH of a spectral sweep also raises triggers)
is dropped and counted. States and events travel on different topics, so the state that
ends a sweep can arrive after the trigger of the first scan it covers, and a rig change
is several states of one effective time that arrive one by one (the sweep's restore: its
bias states, the projector still FLASH, then the projector's SCAN). So a non-SCAN state
is final for a trigger only once a state later than ``origin + missing_margin_us`` is
known; until then the trigger opens a tentative scan — no per-packet work — decided
against the timeline again at its close: released as soon as the state at its origin
reads SCAN, dropped once a later state makes a non-SCAN one final. Still undecided (a
reliable sample lost on the way waits for the writer's next heartbeat), the scan waits,
at most ``PENDING_MAX`` of them, until a state settles it
(:meth:`ScanAssembler.release_pending`, called on every push and by the node on every
state it receives) or until ``STATE_GRACE_US`` of sensor time has passed (then it counts
as not a scan). Time going backwards by more than
``backwards_tolerance_us`` (a bag loop, a replay restart) resets the assembler;
:attr:`ScanAssembler.resets` counts it. Pure numpy, no ROS.
"""

import bisect

import numpy as np

from evspec_driver.core.events import EVENT_DTYPE

PROJECTOR_OFF, PROJECTOR_SCAN, PROJECTOR_FLASH = 0, 1, 2


class Scan:
    """The events of one projector scan.

    ``origin_us``: sensor time of the frame start [µs]; ``origin_source``: ``trigger``,
    ``locked`` (gap mode, phase locked to earlier triggers) or ``gap`` (estimated);
    ``events``: ``EVENT_DTYPE`` (n,) in ``[origin, close)``; ``t_last_us``: the last event
    time (-1 = none); ``tokens``: what the caller passed with the pushes that carried this
    scan's events (packet headers), in order; ``index``: running scan number;
    ``partial``: what the assembler's ``accumulator`` built from the events as they came
    (a per-packet time map; None without one); ``incomplete``: set by a caller that knows
    data of the scan was lost on the way (a gap in the packets' sequence numbers), False
    otherwise.

    ``events`` may be given as the list of the packets' chunks: they are joined on the
    first read of :attr:`events`, not at the close. Joining a VGA scan (≈ 300 k packed
    13-byte records, 4 MB) costs ≈ 4 ms here, and a scan whose time map was built per
    packet (``partial``) never needs the joined array — :attr:`event_count` does not
    join.
    """

    def __init__(self, index, origin_us, origin_source, events, t_last_us, tokens=None,
                 partial=None):
        self.index = int(index)
        self.origin_us = int(origin_us)
        self.origin_source = origin_source
        if isinstance(events, np.ndarray):
            self._events, self._chunks = events, None
            self._count = int(events.size)
        else:
            self._events, self._chunks = None, list(events)
            self._count = sum(int(c.size) for c in self._chunks)
        self.t_last_us = int(t_last_us)
        self.tokens = list(tokens) if tokens is not None else []
        self.partial = partial
        self.incomplete = False

    @property
    def events(self):
        """Return the scan's events, ``EVENT_DTYPE`` (n,), joined on the first read."""
        if self._events is None:
            self._events = np.concatenate(self._chunks) if self._chunks else \
                np.empty(0, EVENT_DTYPE)
            self._chunks = None
        return self._events

    @property
    def event_count(self):
        """Return the number of events (without joining the packets' chunks)."""
        return self._count

    def __repr__(self):
        return (f'Scan(index={self.index}, origin_us={self.origin_us}, '
                f'origin_source={self.origin_source!r}, events={self._count}, '
                f't_last_us={self.t_last_us})')


class RigTimeline:
    """Projector modes over sensor time from RigState messages (``effective_time_us``).

    Without any state every time counts as SCAN (a RAW recording carries no states).
    """

    def __init__(self, max_states=256):
        self._times = []
        self._modes = []
        self._powers = []
        self.max_states = int(max_states)

    def add(self, effective_time_us, projector_mode, power=1.0):
        """Record that ``projector_mode`` (at ``power`` 0–1) holds from ``effective_time_us``."""
        t = int(effective_time_us)
        power = float(power) if power and 0.0 < power <= 1.0 else 1.0
        i = bisect.bisect_right(self._times, t)
        if i > 0 and self._times[i - 1] == t:
            self._modes[i - 1] = int(projector_mode)
            self._powers[i - 1] = power
        else:
            self._times.insert(i, t)
            self._modes.insert(i, int(projector_mode))
            self._powers.insert(i, power)
        if len(self._times) > self.max_states:
            del self._times[0]
            del self._modes[0]
            del self._powers[0]

    def known_after(self, t_us):
        """Tell whether a state later than ``t_us`` is known (the one in force is final).

        Not "a state began at ``t_us``": a rig change is several states with one effective
        time (the sweep's restore: three bias states still FLASH, then the projector's SCAN),
        and they arrive one by one — the first of them does not settle the moment.
        """
        return bisect.bisect_right(self._times, int(t_us)) < len(self._times)

    def clear(self):
        self._times.clear()
        self._modes.clear()
        self._powers.clear()

    def _index(self, t_us):
        i = bisect.bisect_right(self._times, int(t_us))
        return i - 1 if i > 0 else 0

    def mode_at(self, t_us):
        """Projector mode in force at sensor time ``t_us`` (SCAN before the first state)."""
        if not self._times:
            return PROJECTOR_SCAN
        return self._modes[self._index(t_us)]

    def power_at(self, t_us):
        """Projector power (0–1] in force at ``t_us`` (1.0 without states)."""
        if not self._times:
            return 1.0
        return self._powers[self._index(t_us)]

    def __len__(self):
        return len(self._times)


class _OpenScan:
    def __init__(self, origin_us, source):
        self.origin_us = int(origin_us)
        self.source = source
        self.tentative = False      # opened in a non-SCAN state not yet final (module docstring)
        self.chunks = []
        self.tokens = []
        self.count = 0
        self.t_last = -1
        self.partial = None


NODE_TAIL_US = 600.0
"""depth_node's ``scan_tail_us``: a live scan closes this long after its active part
[µs] (the assembler's own default, 1 ms, is the offline tools')."""


class ScanAssembler:
    """Cut a decoded event stream into scans (see the module docstring)."""

    STARTUP_BURSTS = 2
    """Bursts held back before the first trigger when ``use_triggers`` (module docstring)."""
    PENDING_MAX = 4
    STATE_GRACE_US = 1_000_000
    """Undecided scans kept, and for how long [µs of sensor time] (module docstring)."""

    def __init__(self, frame_period_us=16667.0, active_scan_us=13000.0, scan_start_us=0.0,
                 tail_us=1000.0, use_triggers=True, trigger_channel=None,
                 missing_margin_us=500.0, gap_us=1500.0, bin_us=100.0,
                 active_events_per_bin=10, max_scan_events=4_000_000,
                 backwards_tolerance_us=None, timeline=None, accumulator=None):
        self.frame_period_us = float(frame_period_us)
        self.close_after_us = float(scan_start_us + active_scan_us + tail_us)
        self.use_triggers = bool(use_triggers)
        self.trigger_channel = trigger_channel
        self.missing_margin_us = float(missing_margin_us)
        self.gap_us = float(gap_us)
        self.bin_us = float(bin_us)
        self.active_events_per_bin = int(active_events_per_bin)
        self.max_scan_events = int(max_scan_events)
        self.backwards_tolerance_us = float(backwards_tolerance_us or self.frame_period_us)
        self.timeline = timeline if timeline is not None else RigTimeline()
        # accumulator(origin_us) → object with add(events), or None: fed every chunk of a
        # trigger / phase-locked scan as it arrives (DepthStream: the per-packet time map)
        self.accumulator = accumulator
        self.counters = {'scans': 0, 'triggers': 0, 'not_scan': 0, 'empty_scans': 0,
                         'events_between_scans': 0, 'resets': 0, 'truncated_scans': 0,
                         'missed_triggers': 0, 'startup_bursts_skipped': 0}
        self.reset()

    # --- state -----------------------------------------------------------------------

    def reset(self):
        """Forget the open scan, the phase lock and the time base (counters are kept)."""
        self._open = None
        self._last_time = None
        self._lock_origin = None
        self._next_origin = None
        self._gap = None          # gap-mode state: [burst_start, last_active_bin_end]
        self._gap_chunks = []
        self._gap_tokens = []
        self._gap_count = 0
        self._trigger_seen = False
        self._bursts_before_trigger = 0
        if getattr(self, '_pending', None):
            self.counters['not_scan'] += len(self._pending)
        self._pending = []        # closed scans whose projector state is still unknown
        self._next_index = getattr(self, '_next_index', 0)

    @property
    def resets(self):
        return self.counters['resets']

    @property
    def phase_locked(self):
        return self._lock_origin is not None

    def lock_phase(self, origin_us):
        """Lock later scans to ``origin_us`` + k frame periods (after a gap-mode scan)."""
        self._lock_origin = int(origin_us)
        k = 1
        if self._last_time is not None:
            k = max(1, int(np.floor((self._last_time - origin_us) / self.frame_period_us)) + 1)
        self._next_origin = origin_us + k * self.frame_period_us

    # --- input -----------------------------------------------------------------------

    def push(self, events, triggers=None, token=None):
        """Add decoded ``events`` (``EVENT_DTYPE``, time ordered) and ``triggers``.

        ``token``: anything to remember with the scans these events land in (a header).
        Returns ``(scans, reset)``: the scans completed by this push and whether the time
        base jumped backwards (the assembler was reset first).
        """
        events = np.asarray(events)
        if events.dtype != EVENT_DTYPE:
            events = events.astype(EVENT_DTYPE)
        trig_t = np.empty(0, np.int64)
        if self.use_triggers and triggers is not None and len(triggers):
            rising = triggers[triggers['p'] == 1]
            if self.trigger_channel is not None:
                rising = rising[rising['id'] == self.trigger_channel]
            trig_t = np.sort(rising['t'].astype(np.int64))
        first = [int(a[0]) for a in (events['t'][:1], trig_t[:1]) if a.size]
        reset = False
        if first and self._last_time is not None and \
                min(first) < self._last_time - self.backwards_tolerance_us:
            self.counters['resets'] += 1
            self.reset()
            reset = True
        last = [int(a[-1]) for a in (events['t'][-1:], trig_t[-1:]) if a.size]
        now = max(last) if last else self._last_time
        if trig_t.size:
            self._trigger_seen = True
        if self._lock_origin is not None or trig_t.size:
            scans = self._push_origins(events, trig_t, token)
        else:
            scans = self._push_gap(events, token)
        if now is not None:
            self._last_time = now if self._last_time is None else max(self._last_time, now)
            scans += self._close_by_time(self._last_time)
        if self._pending:
            scans = self.release_pending() + scans
        return scans, reset

    def release_pending(self):
        """Hand on the undecided scans the timeline now calls SCAN (oldest first).

        Those it settles as another mode, or that waited ``STATE_GRACE_US`` of sensor time,
        are dropped and counted in ``not_scan``.
        """
        released, kept = [], []
        for scan in self._pending:
            if self.timeline.mode_at(scan.origin_us) == PROJECTOR_SCAN:
                released.append(self._count_scan(scan))
            elif self._settled_not_scan(scan.origin_us) or (
                    self._last_time is not None
                    and self._last_time - scan.origin_us > self.STATE_GRACE_US):
                self.counters['not_scan'] += 1
            else:
                kept.append(scan)
        self._pending = kept
        return released

    def _settled_not_scan(self, origin_us):
        """Tell whether the non-SCAN state in force at ``origin_us`` is final.

        Final once a state later than ``origin_us + missing_margin_us`` is known: until
        then more states of the same moment may be on their way — the sweep's restore sends
        its bias states (projector still FLASH) before the projector's SCAN, all with the
        same effective time as the next scan's trigger.
        """
        return self.timeline.known_after(origin_us + self.missing_margin_us)

    @property
    def pending(self):
        """Return how many closed scans still wait for their projector state."""
        return len(self._pending)

    def advance(self, now_us):
        """Tell the assembler sensor time reached ``now_us`` without events (closes scans)."""
        if self._last_time is None or now_us > self._last_time:
            self._last_time = int(now_us)
        scans = self._close_by_time(self._last_time)
        return self.release_pending() + scans if self._pending else scans

    def drop_partial(self):
        """Discard what the accumulator built for the open scan (it completes without one).

        For a consumer that is behind: the scan will likely be skipped, so the per-packet
        work would be wasted; if it is processed after all, it takes the whole-scan path.
        Returns whether there was one to drop.
        """
        scan = self._open
        if scan is None or scan.partial is None:
            return False
        scan.partial = None
        return True

    def flush(self):
        """Close whatever is open (end of a recording); undecided scans count as none."""
        scans = []
        if self._open is not None:
            scans.append(self._finish(self._open))
            self._open = None
        if self._gap is not None:
            scans += self._finish_gap()
        scans = self.release_pending() + scans
        self.counters['not_scan'] += len(self._pending)
        self._pending = []
        return [s for s in scans if s is not None]

    # --- trigger / locked mode ---------------------------------------------------------

    def _push_origins(self, events, trig_t, token):
        """Cut at triggers, or at phase-locked origins where a trigger is missing."""
        scans = []
        if self._gap is not None:       # a trigger ended gap mode: close its burst
            scans += self._finish_gap()
        times = events['t']
        t_end = int(times[-1]) if times.size else (int(trig_t[-1]) if trig_t.size else None)
        start = 0
        ti = 0
        margin = self.missing_margin_us
        while True:
            next_trig = int(trig_t[ti]) if ti < trig_t.size else None
            synth = self._next_origin
            synth_due = synth is not None and t_end is not None and t_end >= synth + margin
            if next_trig is not None and (not synth_due or next_trig <= synth + margin):
                boundary, source = next_trig, 'trigger'
                ti += 1
            elif synth_due:
                boundary, source = int(round(synth)), 'locked'
                if self.use_triggers:
                    self.counters['missed_triggers'] += 1
            else:
                break
            cut = int(np.searchsorted(times, boundary, side='left'))
            self._add_to_open(events[start:cut], token)
            start = cut
            if self._open is not None:
                done = self._finish(self._open)
                if done is not None:
                    scans.append(done)
                self._open = None
            if source == 'trigger':
                self.counters['triggers'] += 1
                self._lock_origin = boundary
                self._next_origin = boundary + self.frame_period_us
            else:
                self._next_origin = synth + self.frame_period_us
            tentative = False
            if self.timeline.mode_at(boundary) != PROJECTOR_SCAN:
                if self._settled_not_scan(boundary):
                    self.counters['not_scan'] += 1
                    continue
                tentative = True        # the state ending a sweep may still be on its way
            self._open = _OpenScan(boundary, source)
            self._open.tentative = tentative
            if self.accumulator is not None and not tentative:
                self._open.partial = self.accumulator(boundary)
        self._add_to_open(events[start:], token)
        return [s for s in scans if s is not None]

    def _add_to_open(self, events, token):
        if not events.size:
            return
        scan = self._open
        if scan is None:
            self.counters['events_between_scans'] += int(events.size)
            return
        # events past the close time belong to no scan (blanking before the next trigger)
        limit = scan.origin_us + self.close_after_us
        inside = events if events['t'][-1] < limit else \
            events[:int(np.searchsorted(events['t'], limit, side='left'))]
        self.counters['events_between_scans'] += int(events.size - inside.size)
        if inside.size:
            if scan.count + inside.size > self.max_scan_events:
                self.counters['truncated_scans'] += 1
                inside = inside[:max(0, self.max_scan_events - scan.count)]
            scan.chunks.append(inside)
            if scan.partial is not None:
                scan.partial.add(inside)
            scan.count += int(inside.size)
            scan.t_last = int(inside['t'][-1])
        if token is not None and (not scan.tokens or scan.tokens[-1] is not token):
            scan.tokens.append(token)

    def _close_by_time(self, now_us):
        scan = self._open
        if scan is not None and now_us >= scan.origin_us + self.close_after_us:
            self._open = None
            done = self._finish(scan)
            return [done] if done is not None else []
        if self._gap is not None and now_us - self._gap[1] >= self.gap_us:
            return self._finish_gap()
        return []

    def _finish(self, scan):
        # the chunks, joined only if someone reads Scan.events (Scan's docstring)
        done = Scan(-1, scan.origin_us, scan.source, scan.chunks, scan.t_last, scan.tokens,
                    scan.partial)
        if self.timeline.mode_at(scan.origin_us) != PROJECTOR_SCAN:
            # tentative, or a FLASH state came while it was open: decided by release_pending
            # (every push, advance, flush): dropped if its state is final, else it waits for
            # the states of that moment that may still be on their way
            self._pending.append(done)
            if len(self._pending) > self.PENDING_MAX:
                self._pending.pop(0)
                self.counters['not_scan'] += 1
            return None
        return self._count_scan(done)

    def _count_scan(self, scan):
        if not scan.event_count:
            self.counters['empty_scans'] += 1
        self.counters['scans'] += 1
        scan.index = self._next_index
        self._next_index += 1
        return scan

    # --- gap mode --------------------------------------------------------------------

    def _push_gap(self, events, token):
        """Bursts of activity separated by ``gap_us`` of (nearly) no events."""
        scans = []
        if not events.size:
            return scans
        t = events['t']
        bins = ((t - t[0]) // int(self.bin_us)).astype(np.int64)
        counts = np.bincount(bins)
        active_bins = np.flatnonzero(counts >= self.active_events_per_bin)
        active_start = t[0] + active_bins * int(self.bin_us)
        cursor = 0
        for a0 in active_start:
            if self._gap is not None and a0 - self._gap[1] >= self.gap_us:
                cut = int(np.searchsorted(t, self._gap[1], side='left'))
                self._gap_add(events[cursor:cut], token)
                cursor = cut
                scans += self._finish_gap()
            if self._gap is None:
                cut = int(np.searchsorted(t, a0, side='left'))
                self.counters['events_between_scans'] += cut - cursor
                cursor = cut
                self._gap = [int(a0), int(a0 + self.bin_us)]
            else:
                self._gap[1] = int(a0 + self.bin_us)
        self._gap_add(events[cursor:], token)
        if self._gap is not None and int(t[-1]) - self._gap[1] >= self.gap_us:
            scans += self._finish_gap()
        return scans

    def _gap_add(self, events, token):
        if self._gap is None:
            self.counters['events_between_scans'] += int(events.size)
            return
        if events.size:
            self._gap_chunks.append(events)
            self._gap_count += int(events.size)
        if token is not None and (not self._gap_tokens or self._gap_tokens[-1] is not token):
            self._gap_tokens.append(token)

    def _finish_gap(self):
        start, end = self._gap
        events = np.concatenate(self._gap_chunks) if self._gap_chunks else \
            np.empty(0, EVENT_DTYPE)
        events = events[events['t'] < end]
        tokens = self._gap_tokens
        self._gap, self._gap_chunks, self._gap_tokens, self._gap_count = None, [], [], 0
        origin, source = int(start), 'gap'
        if self.timeline.mode_at(origin) != PROJECTOR_SCAN:
            self.counters['not_scan'] += 1
            return []
        if self.use_triggers and not self._trigger_seen and \
                self._bursts_before_trigger < self.STARTUP_BURSTS:
            self._bursts_before_trigger += 1
            self.counters['startup_bursts_skipped'] += 1
            return []
        self.counters['scans'] += 1
        index = self._next_index
        self._next_index += 1
        t_last = int(events['t'][-1]) if events.size else -1
        return [Scan(index, origin, source, events, t_last, tokens)]
