"""Helpers of the evspec_depth tests (analytic scan times, pipeline switches)."""

import numpy as np


def plane_time_map(calib, depth_m, latency_us, jitter_us=0.0, seed=0):
    """Exact scan times [µs after the trigger] of a frontal plane + latency (+ jitter)."""
    from evspec_driver.core import calibration as cal
    g_rays = cal.pixel_rays(calib.camera)
    rays = g_rays / g_rays[..., 2:3]
    line, sample = cal.project_to_projector(calib, rays * depth_m)
    t = cal.scan_time_us(calib.scan, line, sample) + latency_us
    if jitter_us:
        t = t + np.random.default_rng(seed).normal(0.0, jitter_us, t.shape)
    return t.astype(np.float32), line


def depth_both_ways(calib, plane_frames, switch, power, monkeypatch):
    """Depth of a plane frame with a ``DepthEstimator`` switch on and off (numba path).

    Asserts both give the same depth, lines and stats; returns ``(on, estimator, events,
    origin_us)``. Skips without numba.
    """
    import pytest

    from evspec_depth.core.backend import numba_kernels
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    frames, _ = plane_frames
    f = frames[1]
    origin = int(f.triggers['t'][0])
    est = DepthEstimator(calib, DepthConfig(backend='numba'))
    out = {}
    for on in (True, False):
        monkeypatch.setattr(DepthEstimator, switch, on)
        out[on] = est.depth_from_events(f.events, origin, power=power)
    a, b = out[True], out[False]
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.line_integer, b.line_integer)
    assert a.stats == b.stats
    return a, est, f.events, origin
