"""Associate decoded events with sweep steps through the rig's effective times.

The driver answers every bias / projector change with the sensor time from which it
applies (``effective_time_us``; also published in ``rig_state``). The stream is cut into
**segments** ``[effective_time_k, effective_time_k+1)``, each tagged with a step key (band
index, bias level) or ``None`` (not part of a sweep). Inside a segment, events are grouped
into **flashes**: a flash starts at an EXT_TRIGGER rising edge (the projector's flash start)
and lasts until the next trigger or one flash period. A flash counts for its segment's step
when it starts at least ``settle_time_us`` after the segment's effective time and ends
before the next change; otherwise it is discarded (counted), so a bias that is still
settling, or a change in the middle of a flash, never mixes two levels.

Per step and pixel the assembler keeps how many usable flashes held at least one ON event
(``fired``, what the threshold estimator needs) and, optionally, the number of ON events
(``on_counts``, the counting baseline). Segments with the same key are merged (a level that
comes back adds flashes to it).

Without triggers (a camera whose trigger input is not wired) set ``flash_timing='period'``:
flashes are then assumed to start at the effective time + k · period. A flash during which
packets were lost (:meth:`SweepAssembler.mark_gap`, from the packets' sequence numbers) is
discarded too: a missing packet would read as pixels that did not fire.

Pure numpy, no ROS. Events must be fed in time order (as the camera emits them).
"""

from dataclasses import dataclass, field

import numpy as np

FLASH_TIMING = ('trigger', 'period')


@dataclass
class StepData:
    """Accumulated observations of one sweep step (band, level).

    ``fired``: uint16 (H·W,) usable flashes in which the pixel had ≥ 1 ON event;
    ``on_counts``: uint32 (H·W,) ON events in usable flashes (None unless counting);
    ``flashes``: usable flashes; ``on_events``: ON events in them; ``first_us`` /
    ``last_us``: sensor time span of the usable flashes [µs] (−1 before the first).
    """

    key: tuple
    fired: np.ndarray
    on_counts: np.ndarray = None
    flashes: int = 0
    on_events: int = 0
    first_us: int = -1
    last_us: int = -1
    limit: int = None

    @property
    def band_index(self):
        """Index of the band in the sweep's band list."""
        return self.key[0]

    @property
    def level(self):
        """Bias level of the step (whatever the key holds: an int, or a tuple in replay)."""
        return self.key[1]


@dataclass
class _Segment:
    start_us: int
    key: object
    end_us: int = None


@dataclass
class _Flash:
    start_us: int
    pixels: list = field(default_factory=list)
    events: int = 0
    damaged: bool = False


class SweepAssembler:
    """Stream events + rig changes in; per-step firing statistics out (module docstring).

    ``width``, ``height``: sensor size [px]; ``flash_period_us``: nominal flash period [µs]
    (portable laser flash 16 667, lab chopper 10 000); ``settle_time_us``: flashes that start
    sooner than this after a change are discarded; ``count_events``: keep ON counts too.
    """

    def __init__(self, width, height, flash_period_us, settle_time_us=0, count_events=False,
                 flash_timing='trigger'):
        if flash_timing not in FLASH_TIMING:
            raise ValueError(f'flash_timing must be one of {FLASH_TIMING}, got {flash_timing!r}')
        if not flash_period_us > 0:
            raise ValueError(f'flash_period_us must be > 0, got {flash_period_us!r}')
        self.width, self.height = int(width), int(height)
        self.flash_period_us = float(flash_period_us)
        self.settle_time_us = int(settle_time_us)
        self.count_events = bool(count_events)
        self.flash_timing = flash_timing
        self.steps = {}
        self.counters = {'events': 0, 'on_events': 0, 'triggers': 0, 'flashes_used': 0,
                         'flashes_settling': 0, 'flashes_straddling': 0,
                         'flashes_outside': 0, 'flashes_surplus': 0, 'flashes_damaged': 0,
                         'events_outside_flashes': 0,
                         'out_of_bounds': 0}
        self.sensor_time_us = -1
        self._segments = []
        self._flash = None
        self._seen = np.zeros(self.width * self.height, bool)   # scratch: fired this flash
        self._next_synthetic_us = None

    # --- rig changes ------------------------------------------------------------------

    def set_segment(self, effective_time_us, key, max_flashes=None):
        """Declare that from sensor time ``effective_time_us`` on the rig is in step ``key``.

        ``key``: ``(band_index, level)`` for a sweep step, ``None`` for anything else (the
        operating point being set, a band change, the restore at the end); ``max_flashes``:
        keep at most this many flashes of the step (later ones, which arrive while the next
        change is on its way, are counted as surplus). Times must not go backwards; a
        change at the same time as the previous one replaces it.
        """
        t = int(effective_time_us)
        if self._segments:
            last = self._segments[-1]
            if t < last.start_us:
                raise ValueError(f'effective time {t} us is before the previous change '
                                 f'{last.start_us} us')
            if t == last.start_us:
                self._segments.pop()
                if self._segments:
                    self._segments[-1].end_us = t
            else:
                last.end_us = t
        self._segments.append(_Segment(t, key))
        if self.flash_timing == 'period':
            self._next_synthetic_us = t + self.settle_time_us if key is not None else None
        if key is not None and key not in self.steps:
            self.steps[key] = StepData(
                key=key, fired=np.zeros(self.width * self.height, np.uint16),
                on_counts=np.zeros(self.width * self.height, np.uint32)
                if self.count_events else None)
        if key is not None:
            self.steps[key].limit = None if max_flashes is None else int(max_flashes)

    # --- events -----------------------------------------------------------------------

    def add(self, events, triggers=None):
        """Feed decoded events (``EVENT_DTYPE``) and triggers (``TRIGGER_DTYPE``) in order."""
        self.counters['events'] += int(events.size)
        if events.size:
            self.sensor_time_us = max(self.sensor_time_us, int(events['t'][-1]))
        starts = self._flash_starts(triggers, events)
        if starts.size:
            self.sensor_time_us = max(self.sensor_time_us, int(starts[-1]))
        on = events[events['p'] == 1] if events.size else events
        inside = (on['x'] < self.width) & (on['y'] < self.height)
        if not inside.all():
            self.counters['out_of_bounds'] += int(np.count_nonzero(~inside))
            on = on[inside]
        self.counters['on_events'] += int(on.size)
        times = on['t']
        pixel = on['y'].astype(np.int64) * self.width + on['x']
        cuts = np.searchsorted(times, starts, side='left')
        begin = 0
        for start_us, cut in zip(starts.tolist(), cuts.tolist()):
            self._add_to_flash(times[begin:cut], pixel[begin:cut])
            self._close_flash(int(start_us))
            self._flash = _Flash(int(start_us))
            begin = cut
        self._add_to_flash(times[begin:], pixel[begin:])

    def mark_gap(self):
        """Say that packets were lost before the next ones: the open flash is incomplete.

        Its events (and perhaps the trigger of the next flash) are missing, so it is not
        used (``flashes_damaged``); the step waits for an intact flash instead.
        """
        if self._flash is not None:
            self._flash.damaged = True

    def _flash_starts(self, triggers, events):
        if self.flash_timing == 'trigger':
            if triggers is None or not triggers.size:
                return np.zeros(0, np.int64)
            rising = triggers[triggers['p'] == 1]
            self.counters['triggers'] += int(rising.size)
            return np.asarray(rising['t'], np.int64)
        if self._next_synthetic_us is None or not events.size:
            return np.zeros(0, np.int64)
        last = int(events['t'][-1])
        if last < self._next_synthetic_us:
            return np.zeros(0, np.int64)
        n = int((last - self._next_synthetic_us) // self.flash_period_us) + 1
        starts = self._next_synthetic_us + np.round(np.arange(n) * self.flash_period_us)
        self._next_synthetic_us = int(starts[-1] + round(self.flash_period_us))
        self.counters['triggers'] += n
        return starts.astype(np.int64)

    def _add_to_flash(self, times, pixel):
        if not times.size:
            return
        flash = self._flash
        if flash is not None:
            # a flash without a following trigger ends one period after its start
            end = flash.start_us + self.flash_period_us
            n_in = int(np.searchsorted(times, end, side='left'))
            if n_in:
                flash.pixels.append(pixel[:n_in])
                flash.events += n_in
            if n_in < times.size:
                self._close_flash(int(round(end)))
                self._flash = None
                self.counters['events_outside_flashes'] += int(times.size - n_in)
            return
        self.counters['events_outside_flashes'] += int(times.size)

    def flush(self, time_us=None):
        """Close the open flash if the stream has reached its end (or at ``time_us``)."""
        flash = self._flash
        if flash is None:
            return
        now = self.sensor_time_us if time_us is None else int(time_us)
        if now + 1 >= flash.start_us + self.flash_period_us:   # frames are whole µs
            self._close_flash(int(round(flash.start_us + self.flash_period_us)))
            self._flash = None

    def _segment_at(self, t):
        for segment in reversed(self._segments):
            if segment.start_us <= t:
                return segment
        return None

    def _close_flash(self, end_us):
        flash = self._flash
        if flash is None:
            return
        self._flash = None
        segment = self._segment_at(flash.start_us)
        if segment is None or segment.key is None:
            self.counters['flashes_outside'] += 1
            return
        if flash.damaged:
            self.counters['flashes_damaged'] += 1
            return
        if flash.start_us < segment.start_us + self.settle_time_us:
            self.counters['flashes_settling'] += 1
            return
        length = min(end_us - flash.start_us, self.flash_period_us)
        if segment.end_us is not None and flash.start_us + length > segment.end_us:
            self.counters['flashes_straddling'] += 1
            return
        step = self.steps[segment.key]
        if step.limit is not None and step.flashes >= step.limit:
            self.counters['flashes_surplus'] += 1
            return
        if flash.pixels:
            pixels = np.concatenate(flash.pixels)
            if pixels.size * 16 < step.fired.size:
                # a small flash (a sensor window, a dark scene): touch only its pixels
                fired_pixels, counts = np.unique(pixels, return_counts=True)
                step.fired[fired_pixels] += 1
                if step.on_counts is not None:
                    step.on_counts[fired_pixels] += counts.astype(np.uint32)
            else:
                # +1 per pixel that fired at least once (a scratch mask: no sort, ~1 ms at VGA)
                self._seen[pixels] = True
                step.fired += self._seen
                self._seen[pixels] = False
                if step.on_counts is not None:
                    step.on_counts += np.bincount(pixels, minlength=step.on_counts.size).astype(
                        np.uint32)
        step.flashes += 1
        step.on_events += flash.events
        if step.first_us < 0:
            step.first_us = flash.start_us
        step.last_us = int(flash.start_us + length)
        self.counters['flashes_used'] += 1

    # --- queries ----------------------------------------------------------------------

    def flashes(self, key):
        """Usable flashes collected so far for step ``key`` (0 if unknown)."""
        step = self.steps.get(key)
        return step.flashes if step is not None else 0

    def band_steps(self, band_index):
        """Return the steps of one band with at least one usable flash (first use order)."""
        return [s for k, s in self.steps.items() if k[0] == band_index and s.flashes > 0]

    def capture_span_us(self):
        """Sensor time from the first usable flash to the end of the last one [µs]."""
        used = [s for s in self.steps.values() if s.flashes > 0]
        if not used:
            return 0
        return max(s.last_us for s in used) - min(s.first_us for s in used)

    def flash_count(self):
        """Usable flashes over all steps."""
        return sum(s.flashes for s in self.steps.values())

    def merged_by(self, key_of):
        """Return a new assembler whose steps merge this one's by ``key_of(old_key)``.

        Used by replay, whose steps are keyed by every sweepable bias until it is known which
        one was swept; ``key_of`` returning None drops a step.
        """
        merged = SweepAssembler(self.width, self.height, self.flash_period_us,
                                self.settle_time_us, self.count_events, self.flash_timing)
        for key, step in self.steps.items():
            new_key = key_of(key)
            if new_key is None or step.flashes == 0:
                continue
            target = merged.steps.get(new_key)
            if target is None:
                target = merged.steps[new_key] = StepData(
                    key=new_key, fired=np.zeros_like(step.fired),
                    on_counts=None if step.on_counts is None else np.zeros_like(step.on_counts))
            target.fired += step.fired
            if target.on_counts is not None:
                target.on_counts += step.on_counts
            target.flashes += step.flashes
            target.on_events += step.on_events
            target.first_us = step.first_us if target.first_us < 0 else \
                min(target.first_us, step.first_us)
            target.last_us = max(target.last_us, step.last_us)
        merged.counters = dict(self.counters)
        merged.sensor_time_us = self.sensor_time_us
        return merged
