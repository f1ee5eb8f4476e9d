"""The multispectral cube a sweep produces, and how it is built from the assembled steps.

:func:`build_cube` runs, band by band, the threshold estimator (THRESHOLD / ADAPTIVE) or the
event-counting baseline (COUNTING) on an :class:`~.assembly.SweepAssembler`, normalises to
relative reflectance (99 % reference panel when a :class:`~.normalise.ReferenceMap` is
given) and optionally applies the per-channel curve of a
:class:`~.colour_correction.ColourCalibration`. Pure numpy.
"""

from dataclasses import dataclass, field

import numpy as np

from . import normalise
from .sweep import METHOD_COUNTING, METHOD_NAMES, SweepError
from .threshold import NO_RESPONSE, estimate_threshold


@dataclass
class SpectralCube:
    """Relative reflectance per band and pixel, with how it was obtained.

    ``reflectance``: float32 (B, H, W), NaN = no estimate; ``band_names``,
    ``wavelengths_nm``, ``bandwidths_nm``: per band; ``method``: 0 threshold / 1 counting /
    2 adaptive; ``sweep_bias``; ``capture_duration_s``: sensor time of the flashes used [s];
    ``flashes``: flashes used; ``reference``: ``panel_99`` or ``band_max``; ``stage``:
    colour correction applied (``raw`` or ``curve``); ``level``: float32 (B, H, W) hardest
    firing level [codes] (NaN for counting); ``status``: uint8 (B, H, W) estimator status;
    ``levels``: per band the int levels flashed.
    """

    reflectance: np.ndarray
    band_names: tuple
    wavelengths_nm: tuple
    bandwidths_nm: tuple
    method: int
    sweep_bias: str
    capture_duration_s: float = 0.0
    flashes: int = 0
    reference: str = normalise.REFERENCE_BAND_MAX
    stage: str = 'raw'
    level: np.ndarray = None
    status: np.ndarray = None
    levels: list = field(default_factory=list)

    @property
    def height(self):
        """Image height [px]."""
        return int(self.reflectance.shape[1])

    @property
    def width(self):
        """Image width [px]."""
        return int(self.reflectance.shape[2])

    @property
    def method_name(self):
        """Return 'threshold', 'counting' or 'adaptive'."""
        return METHOD_NAMES[self.method]

    def band(self, name):
        """Return one band's (H, W) plane."""
        return self.reflectance[self.band_names.index(name)]


def band_estimate(assembler, band_index, sweep_bias, shape):
    """Threshold estimate of one band from the assembler's steps (None if no flash)."""
    steps = assembler.band_steps(band_index)
    if not steps:
        return None
    levels = [int(s.level) for s in steps]
    return estimate_threshold(levels, [s.flashes for s in steps],
                              np.stack([s.fired for s in steps]), sweep_bias, shape)


def build_cube(assembler, goal, band_info, reference=None, colour_calibration=None,
               stage='curve', codes_per_decade=None):
    """Assemble a :class:`SpectralCube` from a finished sweep.

    ``goal``: the :class:`~.sweep.SweepGoal`; ``band_info``: dict name → (wavelength_nm,
    bandwidth_nm); ``reference``: :class:`~.normalise.ReferenceMap` or None;
    ``colour_calibration``: applied at ``stage`` ('raw' = none, 'curve' = linearised).
    Raises :class:`~.sweep.SweepError` (NO_EVENTS) when a band has no usable flash or
    no pixel responded at all.
    """
    shape = (assembler.height, assembler.width)
    planes, levels_img, status_img, levels_used = [], [], [], []
    use_reference = reference is not None and reference.sweep_bias == goal.sweep_bias
    for b, name in enumerate(goal.bands):
        steps = assembler.band_steps(b)
        if not steps:
            raise SweepError(SweepError.NO_EVENTS, f'band {name!r}: no usable flash arrived '
                             '(is the projector flashing and the camera streaming?)')
        if sum(s.on_events for s in steps) == 0:
            raise SweepError(SweepError.NO_EVENTS,
                             f'band {name!r}: no ON event in {sum(s.flashes for s in steps)} '
                             'flashes (projector dark or camera blind at these biases)')
        levels_used.append([int(s.level) for s in steps])
        if goal.method == METHOD_COUNTING:
            total = np.sum([s.on_counts.astype(np.float64) for s in steps], axis=0)
            flashes = sum(s.flashes for s in steps)
            planes.append(normalise.counting_response(total, flashes, shape))
            levels_img.append(np.full(shape, np.nan, np.float32))
            status_img.append(np.where(planes[-1] > 0, 1, 0).astype(np.uint8))
            continue
        estimate = band_estimate(assembler, b, goal.sweep_bias, shape)
        ref_level = reference.band_level(name, shape) if use_reference else None
        planes.append(normalise.relative_reflectance(
            estimate.level, goal.sweep_bias, ref_level,
            reference.panel_reflectance if use_reference else normalise.PANEL_REFLECTANCE,
            codes_per_decade))
        levels_img.append(estimate.level)
        status_img.append(estimate.status)
    reflectance = np.stack(planes).astype(np.float32)
    status = np.stack(status_img)
    if goal.method != METHOD_COUNTING and not np.any(status != NO_RESPONSE):
        raise SweepError(SweepError.NO_EVENTS, 'no pixel fired at the easiest level of any '
                         'band')
    applied = 'raw'
    if colour_calibration is not None and stage != 'raw':
        reflectance = np.stack([colour_calibration.apply(name, reflectance[b], stage)
                                for b, name in enumerate(goal.bands)])
        applied = stage
    return SpectralCube(
        reflectance=reflectance, band_names=tuple(goal.bands),
        wavelengths_nm=tuple(float(band_info[n][0]) for n in goal.bands),
        bandwidths_nm=tuple(float(band_info[n][1]) for n in goal.bands),
        method=goal.method, sweep_bias=goal.sweep_bias,
        capture_duration_s=assembler.capture_span_us() * 1e-6,
        flashes=assembler.flash_count(),
        reference=normalise.REFERENCE_PANEL if use_reference and
        goal.method != METHOD_COUNTING else normalise.REFERENCE_BAND_MAX,
        stage=applied, level=np.stack(levels_img), status=status, levels=levels_used)


def srgb8(cube, rgb_indices, exposure=1.0):
    """(H, W, 3) uint8 sRGB image from three planes of linear reflectance (NaN → 0).

    Values are scaled by ``exposure``, clipped to [0, 1] and encoded with the sRGB transfer
    function (IEC 61966-2-1).
    """
    rgb = np.stack([cube.reflectance[i] for i in rgb_indices], axis=-1).astype(np.float64)
    rgb = np.clip(np.nan_to_num(rgb * exposure, nan=0.0), 0.0, 1.0)
    encoded = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return np.round(encoded * 255.0).astype(np.uint8)
