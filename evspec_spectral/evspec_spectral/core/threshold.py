"""Threshold-crossing estimator: the hardest bias level at which each pixel still fires.

Input: for one band, the sweep's levels and, per level, the number of usable flashes and
how many of them made each pixel fire (:class:`~.assembly.StepData`). Levels are sorted by
hardness (:func:`.sweep.hardness`; repeated levels merged): ``h_0 < … < h_S−1``, firing
fractions ``f_k``, cells ``[e_k, e_k+1)`` around the levels (edges half-way between
neighbours, the outer cells as wide as their inner half).

1. **Highest step that still fired** — a pixel fires at every level below its threshold and
   at none above, so the boundary ``j`` (fires at ``k < j``, not at ``k ≥ j``) is chosen that
   contradicts the fewest flashes: misses below it (events the readout dropped when a flood
   flash made the whole field fire at once) plus fires above it (background activity).
   Isolated errors of either kind therefore move nothing.
2. **Sub-step precision** from the firing fractions next to the boundary:
   ``ĥ = e_j − (1 − f_j−1)·w_j−1 + f_j·w_j`` (``w`` cell widths) — the area under the
   firing-fraction curve around the boundary. A clean step gives the midpoint between
   ``h_j−1`` and ``h_j``; a pixel firing in half the flashes at ``h_j−1`` (the crossing of
   its firing probability, comparator noise σ around its threshold) gives ``h_j−1``.

Status per pixel: ``NO_RESPONSE`` (``j = 0``: no reliable firing even at the easiest level —
unlit, too dark, or outside the range; level NaN), ``VALID`` (bracketed), ``SATURATED``
(``j = S``: still fires at the hardest level; the value is a lower bound). Pure numpy.
"""

from dataclasses import dataclass

import numpy as np

from .sweep import hardness, level_from_hardness

NO_RESPONSE = 0
VALID = 1
SATURATED = 2


class EstimateError(ValueError):
    """Inputs the estimator cannot use (no levels, shapes that disagree)."""


@dataclass(frozen=True)
class ThresholdEstimate:
    """Per-pixel result of :func:`estimate_threshold` (all (H, W)).

    ``level``: float32 hardest firing bias level [codes], sub-step; NaN = no response.
    ``highest_step``: int16 index (into ``levels``, sorted easiest → hardest) of the hardest
    level that fired at least once; −1 = none. ``status``: uint8 NO_RESPONSE / VALID /
    SATURATED. ``levels``: the merged levels, easiest → hardest; ``flashes``: per level.
    """

    level: np.ndarray
    highest_step: np.ndarray
    status: np.ndarray
    levels: np.ndarray
    flashes: np.ndarray

    @property
    def valid(self):
        """Return a bool (H, W) mask: a bracketed estimate."""
        return self.status == VALID


def merge_levels(levels, flashes, fired):
    """Merge repeated levels: returns sorted unique levels, summed flashes and fired counts.

    ``levels``: (S,) ints; ``flashes``: (S,) ints; ``fired``: (S, N) counts. Levels with no
    flash are dropped.
    """
    levels = np.asarray(levels, dtype=np.float64)
    flashes = np.asarray(flashes, dtype=np.float64)
    fired = np.asarray(fired)
    if levels.ndim != 1 or levels.size != flashes.size or fired.shape[0] != levels.size:
        raise EstimateError(f'levels {levels.shape}, flashes {flashes.shape} and fired '
                            f'{fired.shape} disagree')
    keep = flashes > 0
    levels, flashes, fired = levels[keep], flashes[keep], fired[keep]
    unique, inverse = np.unique(levels, return_inverse=True)
    summed_flashes = np.zeros(unique.size)
    summed = np.zeros((unique.size,) + fired.shape[1:], np.float32)
    for row, target in enumerate(inverse):
        summed_flashes[target] += flashes[row]
        summed[target] += fired[row]
    return unique, summed_flashes, summed


def cell_edges(h):
    """Cell edges (S+1,) around sorted hardness values ``h`` (S,) (S ≥ 1)."""
    h = np.asarray(h, dtype=np.float64)
    if h.size == 1:
        return np.array([h[0] - 0.5, h[0] + 0.5])
    edges = np.empty(h.size + 1)
    edges[1:-1] = 0.5 * (h[1:] + h[:-1])
    edges[0] = h[0] - 0.5 * (h[1] - h[0])
    edges[-1] = h[-1] + 0.5 * (h[-1] - h[-2])
    return edges


def estimate_threshold(levels, flashes, fired, sweep_bias, shape):
    """Estimate the hardest firing level per pixel (see the module docstring).

    ``levels``: (S,) bias levels in any order [codes]; ``flashes``: (S,) usable flashes per
    level; ``fired``: (S, H·W) or (S, H, W) flashes in which each pixel fired;
    ``sweep_bias``: which bias; ``shape``: (H, W). Returns :class:`ThresholdEstimate`.
    """
    h_levels, n_flashes, n_fired = merge_levels(levels, flashes,
                                                np.asarray(fired).reshape(len(levels), -1))
    if h_levels.size == 0:
        raise EstimateError('no level has a usable flash')
    h = hardness(h_levels, sweep_bias)
    order = np.argsort(h)
    h, n_flashes, n_fired = h[order], n_flashes[order], n_fired[order]
    n_total = n_fired.shape[1]
    # A pixel that never fired has boundary 0 (NO_RESPONSE) whatever the levels: estimate
    # only the others (a sensor window or a dark scene leaves most of the frame silent).
    active = np.flatnonzero(n_fired.any(axis=0))
    n_fired = n_fired[:, active]
    n_levels, n_pixels = n_fired.shape
    fraction = n_fired / n_flashes[:, None].astype(np.float32)
    # boundary j: fires at levels < j, not at levels >= j; cost = flashes contradicting it
    missed = n_flashes[:, None].astype(np.float32) - n_fired
    cost = np.zeros((n_levels + 1, n_pixels), np.float32)
    cost[1:] += np.cumsum(missed, axis=0)
    cost[:-1] += np.cumsum(n_fired[::-1], axis=0)[::-1]
    boundary = np.argmin(cost, axis=0)
    edges = cell_edges(h)
    widths = np.diff(edges).astype(np.float32)
    columns = np.arange(n_pixels)
    below = np.clip(boundary - 1, 0, n_levels - 1)
    above = np.clip(boundary, 0, n_levels - 1)
    h_hat = edges[boundary].astype(np.float64)
    h_hat -= np.where(boundary > 0, (1.0 - fraction[below, columns]) * widths[below], 0.0)
    h_hat += np.where(boundary < n_levels, fraction[above, columns] * widths[above], 0.0)
    status = np.full(n_pixels, VALID, np.uint8)
    status[boundary == n_levels] = SATURATED
    no_response = boundary == 0
    status[no_response] = NO_RESPONSE
    level_active = level_from_hardness(h_hat, sweep_bias).astype(np.float32)
    level_active[no_response] = np.nan
    level = np.full(n_total, np.nan, np.float32)
    level[active] = level_active
    highest_step = np.full(n_total, -1, np.int16)
    highest_step[active] = boundary - 1
    status_all = np.full(n_total, NO_RESPONSE, np.uint8)
    status_all[active] = status
    return ThresholdEstimate(level=level.reshape(shape),
                             highest_step=highest_step.reshape(shape),
                             status=status_all.reshape(shape),
                             levels=level_from_hardness(h, sweep_bias).astype(np.int64),
                             flashes=n_flashes.astype(np.int64))
