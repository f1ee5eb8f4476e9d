"""Passive sweep assembly from a recorded stream: the rig states describe the sweep.

On replay (a bag of ``events`` + ``rig_state``) nobody calls the driver; the recorded
RigState messages say, with their effective times, which band flashed and which biases
were in force. :class:`ReplaySweepTracker` turns that sequence into the segments of a
:class:`~.assembly.SweepAssembler`:

- a **sweep** is a run of consecutive FLASH states; it ends at the first state that is not
  FLASH (the restore at the end of a live sweep), or when a band that already had its turn
  in the run comes back (a new sweep started without a pause);
- bands are numbered in their order of appearance; every FLASH state is a segment keyed
  ``(band index, (bias_diff_on, bias_fo, bias_pr))`` — which bias was swept is decided at
  the end (:meth:`ReplaySweep.goal`): the given one, else the sweepable bias that took the
  most distinct values within the bands (none varying → event counting at a fixed bias).

Pure Python + numpy; the states are :class:`evspec_driver.core.event_sources.RigSnapshot`.
"""

from dataclasses import dataclass, field

from evspec_driver.core.event_sources import PROJECTOR_FLASH

from .assembly import SweepAssembler
from .sweep import (METHOD_COUNTING, METHOD_THRESHOLD, SWEEPABLE_BIASES, SweepError,
                    SweepGoal, hardness)


@dataclass
class ReplaySweep:
    """One sweep seen on replay: assembler, band order (+ wavelength, FWHM), span [µs]."""

    assembler: SweepAssembler
    bands: list = field(default_factory=list)
    band_info: dict = field(default_factory=dict)
    start_us: int = 0
    end_us: int = None
    sweep_bias: str = None

    def goal(self):
        """Reconstruct the :class:`~.sweep.SweepGoal` and the assembler keyed by level.

        Returns (goal, assembler). Raises :class:`~.sweep.SweepError` (NO_EVENTS) when the
        sweep has no usable flash.
        """
        keys = [k for k, s in self.assembler.steps.items() if s.flashes > 0]
        if not keys:
            raise SweepError(SweepError.NO_EVENTS, 'replayed sweep: no usable flash')
        bias = self.sweep_bias
        if bias is None:
            spread = {}
            for i, name in enumerate(SWEEPABLE_BIASES):
                per_band = {}
                for band, values in keys:
                    per_band.setdefault(band, set()).add(values[i])
                spread[name] = max(len(v) for v in per_band.values())
            bias = max(SWEEPABLE_BIASES, key=lambda n: (spread[n], n == 'bias_pr'))
            varying = spread[bias] > 1
        else:
            varying = True
        index = SWEEPABLE_BIASES.index(bias)
        merged = self.assembler.merged_by(lambda key: (key[0], int(key[1][index])))
        levels = sorted({k[1] for k in merged.steps})
        method = METHOD_THRESHOLD if varying and len(levels) > 1 else METHOD_COUNTING
        if method == METHOD_COUNTING:
            merged.count_events = True
        order = sorted(levels, key=lambda v: float(hardness([v], bias)[0]))
        steps = max(1, max(sum(1 for k in merged.steps if k[0] == b)
                           for b in range(len(self.bands))))
        flashes = max(1, min(s.flashes for s in merged.steps.values()))
        goal = SweepGoal(bands=tuple(self.bands), sweep_bias=bias, start=int(order[0]),
                         stop=int(order[-1]), steps=steps, flashes_per_step=flashes,
                         method=method, levels=tuple(int(v) for v in order))
        return goal, merged


class ReplaySweepTracker:
    """Feed rig states (:meth:`on_state`) and events (:meth:`add`); collect finished sweeps.

    ``width``, ``height``: sensor size; ``flash_period_us``: nominal flash period;
    ``settle_time_us``: as for live sweeps; ``sweep_bias``: force the swept bias (None =
    infer). Finished sweeps wait in :attr:`finished` until the stream has passed their end
    (:meth:`ready`).
    """

    def __init__(self, width, height, flash_period_us, settle_time_us=0, sweep_bias=None):
        if sweep_bias is not None and sweep_bias not in SWEEPABLE_BIASES:
            raise ValueError(f'sweep_bias must be one of {SWEEPABLE_BIASES}, got '
                             f'{sweep_bias!r}')
        self.shape = (int(height), int(width))
        self.flash_period_us = float(flash_period_us)
        self.settle_time_us = int(settle_time_us)
        self.sweep_bias = sweep_bias
        self.current = None
        self.finished = []
        self.last_state_us = None

    def _new_sweep(self, t):
        assembler = SweepAssembler(self.shape[1], self.shape[0], self.flash_period_us,
                                   self.settle_time_us, count_events=True)
        return ReplaySweep(assembler=assembler, start_us=int(t), sweep_bias=self.sweep_bias)

    def on_state(self, snapshot):
        """Take one rig state (in stream order)."""
        t = int(snapshot.effective_time_us)
        if self.last_state_us is not None and t < self.last_state_us:
            self.reset()          # time went backwards: a bag loop or a new recording
        self.last_state_us = t
        flash = snapshot.projector_mode == PROJECTOR_FLASH and bool(snapshot.band_name)
        sweep = self.current
        if not flash:
            if sweep is not None:
                self._finish(t)
            return
        band = snapshot.band_name
        if sweep is not None and band in sweep.bands and band != sweep.bands[-1]:
            self._finish(t)       # a band came back: the next sweep started
            sweep = None
        if sweep is None:
            sweep = self.current = self._new_sweep(t)
        if band not in sweep.bands:
            sweep.bands.append(band)
            sweep.band_info[band] = (float(snapshot.wavelength_nm),
                                     float(snapshot.bandwidth_nm))
        values = tuple(int(snapshot.biases.get(name, 0)) for name in SWEEPABLE_BIASES)
        sweep.assembler.set_segment(t, (sweep.bands.index(band), values))

    def _finish(self, t):
        sweep = self.current
        self.current = None
        sweep.assembler.set_segment(t, None)
        sweep.end_us = int(t)
        self.finished.append(sweep)

    def add(self, events, triggers=None, gap=False):
        """Feed decoded events and triggers to every sweep still collecting.

        ``gap``: packets were lost just before these (see ``SweepAssembler.mark_gap``).
        """
        for sweep in self.finished + ([self.current] if self.current else []):
            if gap:
                sweep.assembler.mark_gap()
            sweep.assembler.add(events, triggers)

    def ready(self, force=False):
        """Pop the finished sweeps the stream has passed (all of them with ``force``)."""
        done, waiting = [], []
        for sweep in self.finished:
            sweep.assembler.flush()
            if force or sweep.assembler.sensor_time_us >= sweep.end_us:
                sweep.assembler.flush(sweep.end_us + self.flash_period_us)
                done.append(sweep)
            else:
                waiting.append(sweep)
        self.finished = waiting
        return done

    def reset(self):
        """Forget every sweep in progress (time jumped backwards)."""
        self.current = None
        self.finished = []
        self.last_state_us = None
