"""Relative reflectance from hardest firing levels, normalised by the 99 % reference panel.

The hardest firing level of a pixel maps to a light-proportional response through the bias
law of the swept bias (:func:`.sweep.response_from_level`). The same sweep on a flat 99 %
reference panel placed where the scene is (a flat field, captured once per rig set-up)
gives the response of a known reflectance at every pixel, so

    reflectance = 0.99 · response(level) / response(reference_level)

cancels what is common to both captures at that pixel: projector power and fall-off
(cos θ / d²), flash dwell time, threshold mismatch, optics. What remains is the shape of
the pixel's response (compressive near saturation), which the per-channel curve of
:mod:`.colour_correction` linearises.

:class:`ReferenceMap` holds that flat field per band; it is saved as ``.npz`` next to the
colour calibration YAML. Without a reference each band is scaled to its own maximum
(``reference = 'band_max'``). Pure numpy.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .sweep import SWEEPABLE_BIASES, response_from_level

PANEL_REFLECTANCE = 0.99
REFERENCE_PANEL = 'panel_99'
REFERENCE_BAND_MAX = 'band_max'


class ReferenceError(ValueError):
    """A reference map that cannot be read or does not fit the cube."""


@dataclass
class ReferenceMap:
    """Per-pixel hardest firing level on the reference panel.

    ``level``: float32 (B, H, W) [codes], NaN where the panel gave no estimate;
    ``band_names``: one per plane; ``sweep_bias``: the bias swept; ``operating_biases``:
    the other biases held while it was captured; ``panel_reflectance``: e.g. 0.99.
    """

    sweep_bias: str
    band_names: tuple
    level: np.ndarray
    panel_reflectance: float = PANEL_REFLECTANCE
    operating_biases: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.sweep_bias not in SWEEPABLE_BIASES:
            raise ReferenceError(f'reference sweep_bias {self.sweep_bias!r} is not one of '
                                 f'{SWEEPABLE_BIASES}')
        self.band_names = tuple(str(b) for b in self.band_names)
        self.level = np.asarray(self.level, dtype=np.float32)
        if self.level.ndim != 3 or self.level.shape[0] != len(self.band_names):
            raise ReferenceError(f'reference level must be (bands, H, W) with '
                                 f'{len(self.band_names)} bands, got {self.level.shape}')

    def band_level(self, band_name, shape=None):
        """Return the (H, W) reference level of a band, NaN holes filled with its median.

        Raises :class:`ReferenceError` when the band is missing or the size differs.
        """
        if band_name not in self.band_names:
            raise ReferenceError(f'reference has no band {band_name!r} (has '
                                 f'{", ".join(self.band_names)})')
        plane = self.level[self.band_names.index(band_name)]
        if shape is not None and tuple(plane.shape) != tuple(shape):
            raise ReferenceError(f'reference is {plane.shape[1]}x{plane.shape[0]}, cube is '
                                 f'{shape[1]}x{shape[0]}')
        finite = np.isfinite(plane)
        if not finite.any():
            raise ReferenceError(f'reference band {band_name!r} holds no estimate')
        if finite.all():
            return plane
        return np.where(finite, plane, np.float32(np.median(plane[finite])))

    def save(self, path):
        """Write the map to ``path`` (``.npz``, compressed)."""
        np.savez_compressed(path, level=self.level.astype(np.float32),
                            band_names=np.array(self.band_names),
                            sweep_bias=np.array(self.sweep_bias),
                            panel_reflectance=np.array(self.panel_reflectance),
                            operating_names=np.array(sorted(self.operating_biases)),
                            operating_values=np.array([self.operating_biases[k] for k in
                                                       sorted(self.operating_biases)],
                                                      np.int64))

    @classmethod
    def load(cls, path):
        """Read a map written by :meth:`save`; :class:`ReferenceError` names the file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                names = [str(n) for n in data['operating_names']]
                values = [int(v) for v in data['operating_values']]
                return cls(sweep_bias=str(data['sweep_bias']),
                           band_names=tuple(str(b) for b in data['band_names']),
                           level=data['level'],
                           panel_reflectance=float(data['panel_reflectance']),
                           operating_biases=dict(zip(names, values)))
        except (OSError, KeyError, ValueError) as error:
            raise ReferenceError(f'reference file {str(path)!r}: {error}') from None


def relative_reflectance(level, sweep_bias, reference_level=None,
                         panel_reflectance=PANEL_REFLECTANCE, codes_per_decade=None):
    """Relative reflectance (H, W) float32 from hardest firing levels (module docstring).

    ``level``: (H, W) [codes], NaN = no estimate (stays NaN); ``reference_level``: the
    panel's (H, W) level, or None to scale by the band's maximum response (99.9th
    percentile of the pixels with an estimate, so one hot pixel does not set the scale).
    """
    response = response_from_level(level, sweep_bias, codes_per_decade)
    if reference_level is None:
        finite = response[np.isfinite(response)]
        scale = float(np.percentile(finite, 99.9)) if finite.size else 1.0
        return (response / max(scale, 1e-30)).astype(np.float32)
    reference = response_from_level(reference_level, sweep_bias, codes_per_decade)
    with np.errstate(divide='ignore', invalid='ignore'):
        out = panel_reflectance * response / reference
    return np.where(np.isfinite(out), out, np.nan).astype(np.float32)


def counting_response(on_counts, flashes, shape):
    """Event-counting baseline (Bajestani & Beltrame, WACV 2023) for one band.

    ON events per pixel per flash at a fixed bias, scaled by the band's own maximum:
    ``on_counts`` (H·W,) ON events over ``flashes`` flashes → (H, W) float32 in [0, 1].
    """
    counts = np.asarray(on_counts, dtype=np.float64).reshape(shape) / max(int(flashes), 1)
    peak = float(counts.max()) if counts.size else 0.0
    return (counts / peak if peak > 0 else counts).astype(np.float32)
