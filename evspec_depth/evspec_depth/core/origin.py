"""Frame origin of a scan without a trigger (gap mode, nothing to phase lock to).

Without the projector's vsync the sensor time of line 0 is unknown. Two parts of it are
recoverable from the scan itself:

- the *fine* part, modulo two line periods: the latency votes of every block
  (:mod:`.latency_field`) cluster at ``L + δ`` for an origin error ``δ``; taking the
  brightest plausible latency (the law's floor + ``expected_excess_us``) for the blocks
  that vote unambiguously gives ``δ`` modulo ``2T``;
- the *coarse* part from the earliest-firing pixels: they see the first lit line, which
  is predicted for a scene at ``nominal_depth_m``.

An error of the coarse part by ``m · 2T`` shifts every decoded line by ``2m`` — a depth
scale error that nothing in one scan reveals (an unknown time offset is an unknown
projector pitch). So trigger-less depth is exact only when the stream was phase locked
to triggers before, or the scene's first lit row lies at the nominal depth; the README
says so.
"""

from dataclasses import dataclass

import numpy as np

from . import latency_field as lf
from .geometry import line_from_depth


@dataclass
class OriginEstimate:
    """Estimated frame origin of a trigger-less scan.

    ``origin_us``: estimated frame start [µs]; ``coarse_us``: before the fine step;
    ``blocks``: unambiguous blocks used for the fine step.
    """

    origin_us: int
    coarse_us: int
    blocks: int


def refine_origin(estimator, events, first_active_us, nominal_depth_m=1.0,
                  expected_excess_us=1.0):
    """Estimate the frame origin of a trigger-less scan (:class:`OriginEstimate`).

    ``estimator``: :class:`~.pipeline.DepthEstimator`; ``first_active_us``: start of the
    scan's first active bin [µs].
    """
    g = estimator.geometry
    calib = estimator.calibration
    lead_us = g.frame_period_us - g.active_scan_us
    coarse_origin = int(first_active_us - lead_us)
    tm = estimator.time_map(events, coarse_origin).time_us
    finite = np.isfinite(tm)
    if np.count_nonzero(finite) < 64:
        return OriginEstimate(int(first_active_us), coarse_origin, 0)
    # coarse: the earliest pixels see the first lit line, predicted at the nominal depth
    early = finite & (tm <= np.percentile(tm[finite], 0.5))
    t_early = float(np.median(tm[early]))
    plane = np.full(g.shape, float(nominal_depth_m))
    lines = line_from_depth(calib, plane)
    line0 = float(np.nanmedian(lines[early]))
    k0 = int(np.clip(round(line0), 0, g.lines - 1))
    phase = np.where(k0 % 2 == 0, g.phase_even_us, g.phase_odd_us)[early]
    d2 = float(np.median(g.ray_norm2[early])) * nominal_depth_m ** 2
    expected = g.line_start_us[k0] + float(np.median(phase)) + \
        float(estimator.prior.floor_us(np.array(d2))) + expected_excess_us
    coarse = int(round(coarse_origin + t_early - expected))
    # fine: latency votes modulo 2T against the floor of each unambiguous block
    tm = estimator.time_map(events, coarse).time_us
    hist, tsum, tcount = lf.block_hough(tm, g, estimator.config.latency_block_px,
                                        backend=estimator.backend)
    model = estimator.block_model
    nby, nbx = model.shape
    period = 2.0 * g.line_period_us
    c1, _, tie = lf._peaks(hist, period, 0.7)
    votes = tcount.reshape(nby, nbx)
    use = ((votes >= 8) & ~tie.reshape(nby, nbx)).ravel()
    if not use.any():
        return OriginEstimate(coarse, coarse, 0)
    with np.errstate(invalid='ignore', divide='ignore'):
        tmean = np.where(votes > 0, tsum.reshape(nby, nbx) / np.maximum(votes, 1), 0.0)
    c1 = c1.reshape(nby, nbx)
    floor = estimator.prior.floor_us(model.distance2(tmean, c1)) + expected_excess_us
    delta = (c1 - floor).ravel()[use]
    angle = 2 * np.pi * delta / period
    mean = np.arctan2(np.sin(angle).sum(), np.cos(angle).sum())
    fine = mean / (2 * np.pi) * period          # in (-T, T]
    return OriginEstimate(int(round(coarse + fine)), coarse, int(np.count_nonzero(use)))
