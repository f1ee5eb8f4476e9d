"""Helpers of the evspec_depth tests (analytic scan times)."""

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
