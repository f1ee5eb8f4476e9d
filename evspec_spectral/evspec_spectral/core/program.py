"""The sequence of rig changes of one sweep, shared by spectral_node and the rig runner.

:class:`SweepProgram` is a generator of actions — :class:`SetBias`, :class:`SetProjector`,
:class:`Collect` — that whoever drives the rig executes one at a time: a change is sent
to the driver (or the virtual rig), and the sensor time from which it applies goes to the
:class:`~.assembly.SweepAssembler` as a new segment with the action's ``key``; a Collect
waits until the assembler holds that many usable flashes of the step. The adaptive sweep
chooses its refinement levels inside the generator, from what the assembler has when the
coarse steps are done, so the node and the offline runner adapt identically.

Order of one sweep: the operating biases (held during the sweep), then per band: projector
FLASH in the band (segment key None: a band change is never a step), the first level
(key = (band index, level)), collect, next level, … :func:`restore_actions` returns the rig
to where it was, in an order the Gen3.1 cross-rules accept. Pure Python.
"""

import math
from dataclasses import dataclass

from evspec_driver.core.biases import BiasError, apply_biases

from . import adaptive as adapt
from .cube import band_estimate
from .sweep import METHOD_ADAPTIVE, METHOD_COUNTING, SweepError


@dataclass(frozen=True)
class SetBias:
    """Set one bias; from its effective time the rig is in segment ``key``."""

    name: str
    value: int
    key: object = None


@dataclass(frozen=True)
class SetProjector:
    """Set the projector (``mode`` OFF / SCAN / FLASH, ``band``, ``power``); then ``key``."""

    mode: str
    band: str
    power: float
    key: object = None


@dataclass(frozen=True)
class Collect:
    """Wait for ``flashes`` usable flashes of step ``key`` (band ``band_index``, ``step``)."""

    key: tuple
    flashes: int
    band_index: int
    step: int


def safe_order(current, targets):
    """Order bias changes so that each one alone passes the Gen3.1 rules.

    ``current``: full bias dict in force; ``targets``: dict name → value. Returns a list of
    (name, value). Raises :class:`~.sweep.SweepError` (INVALID_GOAL) if no order works.
    """
    state = dict(current)
    pending = {k: int(v) for k, v in targets.items() if state.get(k) != int(v)}
    order = []
    while pending:
        for name in sorted(pending):
            try:
                state = apply_biases(state, {name: pending[name]})
            except BiasError:
                continue
            order.append((name, pending.pop(name)))
            break
        else:
            raise SweepError(SweepError.INVALID_GOAL,
                             'no order of single bias changes reaches '
                             f'{dict(sorted(pending.items()))} from the biases in force '
                             'without breaking a Gen3.1 rule')
    return order


def restore_actions(initial_biases, current_biases, projector):
    """Actions that put the rig back: biases first (rule-safe order), then the projector.

    ``projector``: (mode, band, power) in force before the sweep.
    """
    changed = {k: v for k, v in initial_biases.items()
               if k in current_biases and current_biases[k] != v}
    try:
        order = safe_order(current_biases, changed)
    except SweepError:
        order = sorted(changed.items())   # best effort: the driver reports what it refuses
    actions = [SetBias(name, value) for name, value in order]
    mode, band, power = projector
    actions.append(SetProjector(mode, band, power))
    return actions


class SweepProgram:
    """Actions of one sweep (module docstring).

    ``goal``: :class:`~.sweep.SweepGoal`; ``assembler``: the sweep's
    :class:`~.assembly.SweepAssembler` (read by the adaptive planner); ``biases``: biases in
    force before the sweep (dict); ``reference``: :class:`~.normalise.ReferenceMap` or None
    (adaptive range); ``settings``: :class:`~.adaptive.AdaptiveSettings`; ``power``:
    projector power [0..1].
    """

    def __init__(self, goal, assembler, biases, reference=None, settings=None, power=1.0,
                 codes_per_decade=None):
        self.goal = goal
        self.assembler = assembler
        self.biases = dict(biases)
        self.reference = reference if reference is not None and \
            reference.sweep_bias == goal.sweep_bias else None
        self.settings = settings or adapt.AdaptiveSettings()
        self.power = float(power)
        self.codes_per_decade = codes_per_decade
        self.steps_done = 0
        self.band_index = 0
        self.step = 0
        self.levels = {}

    @property
    def fraction_done(self):
        """Share of the sweep's steps completed [0..1]."""
        return min(1.0, self.steps_done / max(self.goal.total_steps, 1))

    def actions(self):
        """Yield the sweep's actions in order (a generator; see the module docstring)."""
        goal = self.goal
        for name, value in safe_order(self.biases, goal.operating_biases):
            self.biases[name] = value
            yield SetBias(name, value)
        for b, band in enumerate(goal.bands):
            self.band_index, self.step = b, 0
            self.levels[band] = []
            yield SetProjector('FLASH', band, self.power)
            for step, level in enumerate(self._band_levels(b, band)):
                self.step = step
                self.levels[band].append(level)
                self.biases[goal.sweep_bias] = level
                yield SetBias(goal.sweep_bias, level, (b, level))
                yield Collect((b, level), goal.flashes_per_step, b, step)
                self.steps_done += 1

    def _band_levels(self, b, band):
        goal = self.goal
        if goal.method == METHOD_COUNTING:
            yield goal.start
            return
        if goal.method != METHOD_ADAPTIVE:
            yield from goal.levels
            return
        ref = None
        if self.reference is not None and band in self.reference.band_names:
            ref = self.reference.band_level(band)
        easiest, hardest = adapt.informative_range(goal.start, goal.stop, goal.sweep_bias,
                                                   ref, self.settings, self.codes_per_decade)
        budget = goal.steps
        used = []
        for level in adapt.coarse_levels(easiest, hardest, budget, self.settings):
            used.append(level)
            yield level
        while len(used) < budget:
            shape = (self.assembler.height, self.assembler.width)
            estimate = band_estimate(self.assembler, b, goal.sweep_bias, shape)
            count = min(self.settings.batch, budget - len(used))
            new = adapt.refinement_levels(used, estimate.level if estimate else [], count,
                                          goal.sweep_bias)
            if not new:
                return
            for level in new:
                used.append(level)
                yield level


def total_flashes_estimate(goal):
    """Flashes a sweep takes at most (all bands, all steps)."""
    return int(math.ceil(goal.total_steps * goal.flashes_per_step))
