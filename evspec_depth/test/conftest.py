"""Shared fixtures of the evspec_depth tests: the portable estimator and small rig scans."""

import numpy as np
import pytest


@pytest.fixture(scope='session')
def calib():
    from evspec_driver.core.calibration import load_calibration
    return load_calibration('portable')


@pytest.fixture(scope='session')
def estimator(calib):
    from evspec_depth.core.pipeline import DepthEstimator
    return DepthEstimator(calib)


@pytest.fixture(scope='session')
def plane_frames():
    """Two rig frames (ROI 320 x 240 in the centre) of the plaster plane at 0.7 m."""
    from evspec_driver.core.virtual_rig import VirtualRig
    rig = VirtualRig('plane', 'portable', seed=1, scene_params={'distance_m': 0.7},
                     encode=True, roi=(160, 120, 320, 240), start_time_us=5000)
    frames = [rig.frame(), rig.frame()]
    return frames, rig.ground_truth()


def plane_time_map(calib, depth_m, latency_us, jitter_us=0.0, seed=0):
    """Exact scan times [µs after the trigger] of a frontal plane + latency (+ jitter)."""
    from evspec_depth.core.geometry import line_from_depth
    from evspec_driver.core import calibration as cal
    g_rays = cal.pixel_rays(calib.camera)
    rays = g_rays / g_rays[..., 2:3]
    line, sample = cal.project_to_projector(calib, rays * depth_m)
    t = cal.scan_time_us(calib.scan, line, sample) + latency_us
    if jitter_us:
        t = t + np.random.default_rng(seed).normal(0.0, jitter_us, t.shape)
    del line_from_depth
    return t.astype(np.float32), line
