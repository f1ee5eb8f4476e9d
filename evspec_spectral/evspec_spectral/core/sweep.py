"""Sweep goals: which bias is swept, over which levels, and how its value maps to light.

A spectral sweep flashes the projector in one band at a time while a camera bias steps
through ``levels``; the estimators then find, per pixel, the *hardest* level at which the
pixel still fired. "Harder" depends on the bias (Gen3.1 conventions, ``docs`` of
evspec_driver):

- ``bias_diff_on``: the ON threshold grows with ``bias_diff_on − bias_diff``; higher = harder.
  The hardest firing level is linear in the pixel's peak log swing:
  ``response = level − bias_diff`` [codes].
- ``bias_pr`` / ``bias_fo``: photoreceptor / source-follower bias currents, exponential in
  the code; higher = faster pixel = easier. In the bandwidth-limited regime of a short flash
  the peak swing is ∝ bandwidth × photocurrent, so the lowest firing level satisfies
  ``photocurrent ∝ 10^(−level / codes_per_decade)``: ``response = 10^(−level / cpd)``.

``response`` is proportional to the light the pixel received; divided by the response of
the 99 % reference panel at the same pixel it gives relative reflectance
(:mod:`.normalise`). Pure numpy, no ROS.
"""

from dataclasses import dataclass, field

import numpy as np

from evspec_driver.core.biases import BIAS_DIFF, BIAS_SPECS, BiasError, apply_biases

METHOD_THRESHOLD = 0
METHOD_COUNTING = 1
METHOD_ADAPTIVE = 2
METHOD_NAMES = {METHOD_THRESHOLD: 'threshold', METHOD_COUNTING: 'counting',
                METHOD_ADAPTIVE: 'adaptive'}

SWEEPABLE_BIASES = ('bias_diff_on', 'bias_fo', 'bias_pr')
HARDER_WHEN_HIGHER = {'bias_diff_on': True, 'bias_fo': False, 'bias_pr': False}
CODES_PER_DECADE = {'bias_pr': 300.0, 'bias_fo': 250.0}
"""Nominal codes per decade of the Gen3.1 bias currents (what the virtual rig uses too);
a colour calibration file may override them (``bias_codes_per_decade``)."""

DEFAULT_OPERATING_POINTS = {
    # portable laser flash (15 ns dwell): widest source follower + highest ON threshold, so
    # the photoreceptor bias alone sets how far a pixel swings: lowest firing bias_pr ∝ −log I
    ('portable', 'bias_pr'): {'bias_fo': 1800, 'bias_diff_on': 1800},
    # threshold sweep: slow photoreceptor + wide source follower keep the swing ∝ light
    ('portable', 'bias_diff_on'): {'bias_pr': 975, 'bias_fo': 1800},
    ('portable', 'bias_fo'): {'bias_diff_on': 1800, 'bias_pr': 1800, 'bias_diff_off': 200,
                              'bias_refr': 1300},
    # lab 5 ms chopper flash: large OFF threshold and long refractory period keep the OFF
    # trains after each flash from flooding the readout
    ('lab', 'bias_pr'): {'bias_diff_on': 1000, 'bias_diff_off': 0, 'bias_refr': 1300},
    ('lab', 'bias_diff_on'): {'bias_diff_off': 0, 'bias_refr': 1300},
    ('lab', 'bias_fo'): {'bias_diff_on': 1000, 'bias_diff_off': 0, 'bias_refr': 1300},
}
"""Biases held during a sweep, per (rig, swept bias): measured choices, see the README."""

MAX_STEPS = 1000
MAX_FLASHES_PER_STEP = 255


class SweepError(ValueError):
    """A sweep that cannot run; ``code`` is the SpectralSweep result name (INVALID_GOAL …)."""

    INVALID_GOAL = 'INVALID_GOAL'
    DRIVER_TIMEOUT = 'DRIVER_TIMEOUT'
    BIAS_REFUSED = 'BIAS_REFUSED'
    NO_EVENTS = 'NO_EVENTS'
    CANCELED = 'CANCELED'
    BUSY = 'BUSY'
    INTERNAL_ERROR = 'INTERNAL_ERROR'

    def __init__(self, code, message):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class SweepGoal:
    """A validated sweep: bands (names, in capture order), bias, levels and flashes.

    ``levels``: int tuple of bias values in the order they are applied (THRESHOLD: the
    uniform grid start → stop; ADAPTIVE: the budget ``steps`` is used per band and levels are
    chosen while sweeping; COUNTING: ``(start,)``). ``operating_biases``: biases held during
    the sweep (dict name → int) besides the swept one.
    """

    bands: tuple
    sweep_bias: str
    start: int
    stop: int
    steps: int
    flashes_per_step: int
    method: int
    levels: tuple
    operating_biases: dict = field(default_factory=dict, hash=False)

    @property
    def method_name(self):
        """Return 'threshold', 'counting' or 'adaptive'."""
        return METHOD_NAMES[self.method]

    @property
    def steps_per_band(self):
        """Bias steps captured per band (1 for counting)."""
        return 1 if self.method == METHOD_COUNTING else self.steps

    @property
    def flashes_per_band(self):
        """Projector flashes used per band."""
        return self.steps_per_band * self.flashes_per_step

    @property
    def total_steps(self):
        """Bias steps over the whole sweep."""
        return self.steps_per_band * len(self.bands)


def uniform_levels(start, stop, steps):
    """Return ``steps`` integer levels from ``start`` to ``stop`` inclusive (int64 array).

    Raises :class:`SweepError` (INVALID_GOAL) when ``steps`` < 2 or the grid would repeat a
    code (more steps than codes in the range).
    """
    start, stop, steps = int(start), int(stop), int(steps)
    if steps < 2:
        raise SweepError(SweepError.INVALID_GOAL, f'steps must be >= 2, got {steps}')
    if steps > abs(stop - start) + 1:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'{steps} steps do not fit in {abs(stop - start) + 1} codes '
                         f'from {start} to {stop}')
    return np.round(np.linspace(start, stop, steps)).astype(np.int64)


def validate_goal(bands, sweep_bias, start, stop, steps, flashes_per_step, method,
                  band_names, biases=None, operating_biases=None):
    """Check a sweep request against the rig; return a :class:`SweepGoal`.

    ``bands``: requested band names (empty = all of ``band_names``, the rig's bands in its
    order); ``biases``: the bias set in force (dict; default the Gen3.1 defaults), used with
    ``operating_biases`` to check every level against the Gen3.1 ranges and cross-rules.
    Raises :class:`SweepError` with code INVALID_GOAL and a message naming the field.
    """
    band_names = tuple(band_names)
    wanted = tuple(str(b) for b in bands) or band_names
    unknown = [b for b in wanted if b not in band_names]
    if unknown:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'unknown band(s) {", ".join(repr(b) for b in unknown)}; this rig '
                         f'has {", ".join(band_names)}')
    if len(set(wanted)) != len(wanted):
        raise SweepError(SweepError.INVALID_GOAL, f'band listed twice in {list(wanted)}')
    if method not in METHOD_NAMES:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'unknown method {method}; expected 0 THRESHOLD, 1 COUNTING or '
                         '2 ADAPTIVE')
    if sweep_bias not in SWEEPABLE_BIASES:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'sweep_bias {sweep_bias!r} is not sweepable; choose one of '
                         f'{", ".join(SWEEPABLE_BIASES)}')
    spec = BIAS_SPECS[sweep_bias]
    for name, value in (('start', start), ('stop', stop)):
        if not spec.min_value <= int(value) <= spec.max_value:
            raise SweepError(SweepError.INVALID_GOAL,
                             f'{name} = {value} outside the {sweep_bias} range '
                             f'[{spec.min_value}, {spec.max_value}]')
    flashes_per_step = int(flashes_per_step)
    if not 1 <= flashes_per_step <= MAX_FLASHES_PER_STEP:
        raise SweepError(SweepError.INVALID_GOAL,
                         f'flashes_per_step must be in [1, {MAX_FLASHES_PER_STEP}], got '
                         f'{flashes_per_step}')
    steps = int(steps)
    if method == METHOD_COUNTING:
        levels = (int(start),)
        steps = max(steps, 1)
    else:
        if steps == 0:
            raise SweepError(SweepError.INVALID_GOAL, 'steps is 0; a sweep needs >= 2 steps')
        if steps > MAX_STEPS:
            raise SweepError(SweepError.INVALID_GOAL,
                             f'steps must be <= {MAX_STEPS}, got {steps}')
        if int(start) == int(stop):
            raise SweepError(SweepError.INVALID_GOAL,
                             f'start and stop are both {start}: nothing to sweep')
        levels = tuple(int(v) for v in uniform_levels(start, stop, steps))
    operating = {k: int(v) for k, v in dict(operating_biases or {}).items()
                 if k != sweep_bias}
    base = dict(biases or {n: s.default for n, s in BIAS_SPECS.items()})
    try:
        held = apply_biases(base, operating)
    except BiasError as error:
        raise SweepError(SweepError.INVALID_GOAL, f'operating biases refused: {error}') \
            from None
    for level in sorted({levels[0], levels[-1], min(levels), max(levels)}):
        try:
            apply_biases(held, {sweep_bias: level})
        except BiasError as error:
            raise SweepError(SweepError.INVALID_GOAL,
                             f'{sweep_bias} = {level} cannot be applied: {error}') from None
    return SweepGoal(bands=wanted, sweep_bias=sweep_bias, start=int(start), stop=int(stop),
                     steps=steps, flashes_per_step=flashes_per_step, method=int(method),
                     levels=levels, operating_biases=operating)


def hardness(levels, sweep_bias):
    """Map bias levels to a hardness coordinate [codes]: larger = harder to fire (float64)."""
    values = np.asarray(levels, dtype=np.float64)
    return values if HARDER_WHEN_HIGHER[sweep_bias] else -values


def level_from_hardness(h, sweep_bias):
    """Inverse of :func:`hardness`."""
    values = np.asarray(h, dtype=np.float64)
    return values if HARDER_WHEN_HIGHER[sweep_bias] else -values


def response_from_level(level, sweep_bias, codes_per_decade=None, bias_diff=BIAS_DIFF):
    """Light-proportional response of a pixel whose hardest firing level is ``level``.

    ``bias_diff_on``: ``level − bias_diff`` [codes] (∝ peak log swing);
    ``bias_pr`` / ``bias_fo``: ``10^(−(level − 1000) / cpd)`` (∝ photocurrent), ``cpd`` from
    ``codes_per_decade`` (dict) or :data:`CODES_PER_DECADE`. NaN stays NaN. float64 array.
    """
    values = np.asarray(level, dtype=np.float64)
    if sweep_bias == 'bias_diff_on':
        return np.maximum(values - float(bias_diff), 0.0)
    if sweep_bias not in CODES_PER_DECADE:
        raise SweepError(SweepError.INVALID_GOAL, f'no response law for {sweep_bias!r}')
    cpd = float((codes_per_decade or {}).get(sweep_bias, CODES_PER_DECADE[sweep_bias]))
    return 10.0 ** (-(values - 1000.0) / cpd)


def level_offset_for_ratio(ratio, sweep_bias, reference_level, codes_per_decade=None,
                           bias_diff=BIAS_DIFF):
    """Level at which a pixel with ``ratio`` × the reference response fires (inverse law)."""
    ratio = np.asarray(ratio, dtype=np.float64)
    if sweep_bias == 'bias_diff_on':
        return bias_diff + ratio * (np.asarray(reference_level, np.float64) - bias_diff)
    cpd = float((codes_per_decade or {}).get(sweep_bias, CODES_PER_DECADE[sweep_bias]))
    return np.asarray(reference_level, np.float64) - cpd * np.log10(ratio)
