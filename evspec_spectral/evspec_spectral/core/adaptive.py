"""Adaptive sweep: place the bias steps only where this band's pixels can be.

A plain sweep spreads ``steps`` levels uniformly over the goal's whole range, which must
cover every band and every reflectance; in one band the pixels sit in a fraction of it. The
adaptive sweep of one band:

1. **Range** — with a reference map (the 99 % panel's hardest levels, the one-off
   flat-field calibration) the informative range of the band is known before any flash:
   from the panel's own level (reflectance 0.99, as hard as a diffuse surface gets) to the
   level of a surface of ``min_reflectance`` (bias law of :mod:`.sweep`), plus a margin,
   clipped to the goal's range. Without a reference it is the goal's range.
2. **Coarse levels** — ``ceil(coarse_fraction · steps)`` levels uniform over that range.
3. **Refinement** (when ``coarse_fraction < 1``) — each remaining level goes to the midpoint
   of the interval between used levels holding the most undecided pixel-codes
   (``pixels in it × its width``): a flash there halves the uncertainty of every pixel
   inside, so this greedily minimises the summed bracket width. Pixel positions come from
   the threshold estimator on the levels flashed so far.

Measured on the colour chart (README): the range step alone is what pays — 8 steps × 1 flash
per band reach the full sweep's ΔE (30 × 2); the data-driven refinement *lost* accuracy at
full frame, because the board and the wall, not the patches, hold most undecided pixels. The
default is therefore ``coarse_fraction = 1`` (range only); the refinement stays selectable.

Sub-step precision comes from the estimator (firing fractions next to the boundary) and from
the pixel-to-pixel spread of thresholds inside a region, which dithers the quantisation of
region means. Pure numpy.
"""

import math
from dataclasses import dataclass

import numpy as np

from .sweep import hardness, level_from_hardness, level_offset_for_ratio


@dataclass(frozen=True)
class AdaptiveSettings:
    """Knobs of the adaptive sweep (see the module docstring).

    ``coarse_fraction``: share of the step budget spent on the uniform coarse levels
    (1.0 = range adaptation only); ``min_reflectance``: darkest reflectance the range must
    reach; ``margin_fraction``: range margin on each side; ``batch``: refinement levels
    chosen per round (fewer rounds = fewer pauses to analyse).
    """

    coarse_fraction: float = 1.0
    min_reflectance: float = 0.02
    margin_fraction: float = 0.04
    batch: int = 1

    def __post_init__(self):
        if not 0.0 < self.coarse_fraction <= 1.0:
            raise ValueError(f'coarse_fraction must be in (0, 1], got {self.coarse_fraction}')
        if not 0.0 < self.min_reflectance < 0.99:
            raise ValueError(f'min_reflectance must be in (0, 0.99), got {self.min_reflectance}')
        if self.batch < 1:
            raise ValueError(f'batch must be >= 1, got {self.batch}')


def informative_range(start, stop, sweep_bias, reference_level=None, settings=None,
                      codes_per_decade=None):
    """Return (easiest, hardest) levels [codes] worth flashing for one band.

    ``reference_level``: (H, W) hardest firing levels of the 99 % panel, or None (then the
    goal's range). The result is clipped to the goal's range.
    """
    settings = settings or AdaptiveSettings()
    h_start, h_stop = sorted(hardness([start, stop], sweep_bias))
    if reference_level is None:
        return tuple(int(round(v)) for v in level_from_hardness([h_start, h_stop], sweep_bias))
    ref = np.asarray(reference_level, dtype=np.float64)
    ref = ref[np.isfinite(ref)]
    if ref.size == 0:
        return tuple(int(round(v)) for v in level_from_hardness([h_start, h_stop], sweep_bias))
    lo_ref, hi_ref = np.percentile(ref, [1.0, 99.0])
    dark = level_offset_for_ratio(settings.min_reflectance / 0.99, sweep_bias,
                                  np.array([lo_ref, hi_ref]), codes_per_decade)
    candidates = hardness(np.concatenate([[lo_ref, hi_ref], dark]), sweep_bias)
    h_lo, h_hi = float(candidates.min()), float(candidates.max())
    margin = settings.margin_fraction * (h_hi - h_lo)
    h_lo, h_hi = max(h_start, h_lo - margin), min(h_stop, h_hi + margin)
    if h_hi - h_lo < 1.0:
        h_lo, h_hi = h_start, h_stop
    lo, hi = level_from_hardness([h_lo, h_hi], sweep_bias)
    return int(round(lo)), int(round(hi))


def coarse_levels(easiest, hardest, steps, settings=None):
    """Uniform coarse levels (int list) of the adaptive budget ``steps`` over the range."""
    settings = settings or AdaptiveSettings()
    count = max(2, int(math.ceil(settings.coarse_fraction * steps)))
    count = min(count, steps, abs(hardest - easiest) + 1)
    return [int(v) for v in np.unique(np.round(np.linspace(easiest, hardest, count)))]


def refinement_levels(used_levels, estimates, count, sweep_bias, exclude=()):
    """Choose ``count`` new levels where undecided pixels lie (module docstring, phase 3).

    ``used_levels``: levels flashed so far; ``estimates``: per-pixel hardest firing levels
    from them (any shape, NaN = none); returns sorted-by-choice int list (may be shorter when
    every interval is down to one code).
    """
    used = sorted(set(int(v) for v in used_levels) | set(int(v) for v in exclude))
    h_used = np.sort(hardness(used, sweep_bias))
    values = hardness(np.asarray(estimates, np.float64).ravel(), sweep_bias)
    values = values[np.isfinite(values)]
    counts = np.histogram(values, bins=h_used)[0].astype(np.float64) if h_used.size > 1 \
        else np.zeros(0)
    chosen = []
    edges = list(h_used)
    counts = list(counts)
    for _ in range(int(count)):
        widths = np.diff(edges)
        score = np.asarray(counts) * widths
        score[widths < 2.0] = -1.0
        if score.size == 0 or score.max() <= 0:
            break
        j = int(np.argmax(score))
        mid = float(np.floor(0.5 * (edges[j] + edges[j + 1])))
        level = int(round(float(level_from_hardness(mid, sweep_bias))))
        chosen.append(level)
        # assume half the pixels fall on each side until the flash says otherwise
        edges.insert(j + 1, mid)
        half = counts[j] / 2.0
        counts[j:j + 1] = [half, half]
    return chosen
