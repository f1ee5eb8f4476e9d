"""Shared fixtures of the evspec_depth tests: the portable estimator and small rig scans."""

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
