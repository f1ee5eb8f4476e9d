"""Prophesee Gen3.1 bias names, defaults, ranges and cross-rules (pure, no ROS).

Values are the integers a Gen3.1 sensor takes (OpenEB's Gen3.1 conventions). ``bias_diff``
is the reference of the change detector and read only; the ON/OFF contrast thresholds
are set by the distance of ``bias_diff_on`` / ``bias_diff_off`` from it.

Cross-rules (checked by :func:`check_biases`):

- ``bias_diff_on >= bias_diff + 75`` (``+ 95`` when ``bias_fo < 1350``)
- ``bias_diff_off <= bias_diff - 65`` (``- 85`` when ``bias_fo < 1350``)
- ``bias_refr <= 1350`` when ``bias_fo < 1400``
"""

from dataclasses import dataclass

BIAS_DIFF = 299


@dataclass(frozen=True)
class BiasSpec:
    """Range and default of one bias [sensor units]."""

    name: str
    default: int
    min_value: int
    max_value: int
    read_only: bool
    description: str


BIAS_SPECS = {
    spec.name: spec
    for spec in (
        BiasSpec('bias_diff', BIAS_DIFF, BIAS_DIFF, BIAS_DIFF, True,
                 'change-detector reference level (read only)'),
        BiasSpec('bias_diff_on', 384, BIAS_DIFF + 75, 1800, False,
                 'ON contrast threshold level; threshold grows with bias_diff_on - bias_diff'),
        BiasSpec('bias_diff_off', 221, 0, BIAS_DIFF - 65, False,
                 'OFF contrast threshold level; threshold grows with bias_diff - bias_diff_off'),
        BiasSpec('bias_fo', 1477, 1250, 1800, False,
                 'source-follower (low-pass) bias; higher = wider photoreceptor bandwidth'),
        BiasSpec('bias_hpf', 1499, 900, 1800, False,
                 'high-pass filter bias; higher = more low-frequency rejection'),
        BiasSpec('bias_pr', 1250, 975, 1800, False,
                 'photoreceptor bias; higher = faster photoreceptor (more bandwidth)'),
        BiasSpec('bias_refr', 1500, 1300, 1800, False,
                 'refractory-period bias; higher = shorter refractory period'),
    )
}

DEFAULT_BIASES = {name: spec.default for name, spec in BIAS_SPECS.items()}
DENSE_SCENE_BIAS_DIFF_OFF = 150
"""``bias_diff_off`` for depth scans of a dense scene (a canopy): the Gen3.1 default (221)
lets the OFF events saturate the 50 Mev/s readout and delay the ON events
(evspec_depth/doc/measurements.md, "Readout saturation"); 150 halves the OFF events. Used
by the canopy sample bag, the demo's live canopy and recommended by the stack launch file."""


class BiasError(ValueError):
    """A bias request that cannot be applied; ``code`` says why."""

    UNKNOWN_BIAS = 'UNKNOWN_BIAS'
    OUT_OF_RANGE = 'OUT_OF_RANGE'
    RULE_VIOLATION = 'RULE_VIOLATION'
    READ_ONLY = 'READ_ONLY'

    def __init__(self, code, message):
        super().__init__(message)
        self.code = code


def rule_violations(biases):
    """Return the cross-rule violations of a full bias set as a list of sentences."""
    diff = biases['bias_diff']
    slow_fo = biases['bias_fo'] < 1350
    on_margin = 95 if slow_fo else 75
    off_margin = 85 if slow_fo else 65
    problems = []
    if biases['bias_diff_on'] < diff + on_margin:
        problems.append(
            f'bias_diff_on must be >= bias_diff + {on_margin} = {diff + on_margin}'
            f'{" (bias_fo < 1350)" if slow_fo else ""}, got {biases["bias_diff_on"]}')
    if biases['bias_diff_off'] > diff - off_margin:
        problems.append(
            f'bias_diff_off must be <= bias_diff - {off_margin} = {diff - off_margin}'
            f'{" (bias_fo < 1350)" if slow_fo else ""}, got {biases["bias_diff_off"]}')
    if biases['bias_fo'] < 1400 and biases['bias_refr'] > 1350:
        problems.append(
            f'bias_refr must be <= 1350 while bias_fo < 1400 (bias_fo = {biases["bias_fo"]}), '
            f'got {biases["bias_refr"]}')
    return problems


def apply_biases(current, changes):
    """Return ``current`` with ``changes`` (dict name -> int) applied, checked as a whole.

    Raises :class:`BiasError` with the code the ``SetBias`` service answers: an unknown
    bias, a non-integer or out-of-range value, writing a read-only bias with a value other
    than the one it has, or a cross-rule the resulting set breaks. ``current`` is not
    modified.
    """
    updated = dict(current)
    for name, value in changes.items():
        spec = BIAS_SPECS.get(name)
        if spec is None:
            raise BiasError(BiasError.UNKNOWN_BIAS,
                            f'unknown bias {name!r}; known: {", ".join(BIAS_SPECS)}')
        if isinstance(value, bool) or int(value) != value:
            raise BiasError(BiasError.OUT_OF_RANGE, f'{name} must be an integer, got {value!r}')
        value = int(value)
        if spec.read_only:
            if value != updated.get(name, spec.default):
                raise BiasError(BiasError.READ_ONLY,
                                f'{name} is read only (fixed at {spec.default})')
            continue
        if not spec.min_value <= value <= spec.max_value:
            raise BiasError(BiasError.OUT_OF_RANGE,
                            f'{name} = {value} outside the allowed range '
                            f'[{spec.min_value}, {spec.max_value}]')
        updated[name] = value
    problems = rule_violations(updated)
    if problems:
        raise BiasError(BiasError.RULE_VIOLATION, '; '.join(problems))
    return updated


def apply_bias(biases, name, value):
    """Return a new bias dict with ``name`` set to ``value``, or raise :class:`BiasError`."""
    return apply_biases(biases, {name: value})
