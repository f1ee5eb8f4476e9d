"""Latency calibration: the fit recovers the simulated law; depth improves with it."""

import numpy as np
import pytest

from evspec_depth.core import calibrate as cb
from evspec_depth.core.pipeline import DepthEstimator
from evspec_driver.core import calibration as cal
from evspec_driver.core.projector import ProjectorState
from evspec_driver.core.virtual_rig import VirtualRig

TRUE_LAW = (8.0, (3.0,))     # differs from the calibration file's prior 5 + 2 / I


@pytest.fixture(scope='module')
def fitted(calib):
    scans = cb.simulate_plane_scans(calib, (0.5, 1.1), (1.0, 0.2), roi=(240, 180, 160, 120),
                                    true_law=TRUE_LAW)
    return cb.fit_time_map([cb.plane_samples(calib, s) for s in scans])


def test_fit_recovers_the_simulated_latency_law(fitted):
    tm = fitted.time_map
    assert tm.latency_coeffs[0] == pytest.approx(3.0, rel=0.05)
    # the offset also holds the readout's queueing delay of a dense scan (< 1.5 us)
    assert 8.0 <= tm.latency_offset_us <= 9.5
    inv = np.array([0.3, 1.0, 5.0])
    truth = cal.latency_us(cal.TimeMap(*TRUE_LAW), 1 / inv)
    assert np.all(np.abs(cal.latency_us(tm, 1 / inv) - truth) < 1.5)


def test_depth_rmse_improves_with_the_fitted_law(calib, fitted, tmp_path):
    # a dim scan (12 % power at 1 m): latencies beyond two line periods (36 us) over the
    # floor of an uncalibrated (zero) law, inside the window of the fitted one
    uncalibrated = cb.apply_time_map(calib, cal.TimeMap(0.0, ()))
    path = cal.save_calibration(cb.apply_time_map(calib, fitted.time_map),
                                tmp_path / 'fitted.yaml')
    calibrated = cal.load_calibration(path)
    assert calibrated.scan.time_map == fitted.time_map
    from dataclasses import replace

    from evspec_driver.core import pixel
    params = replace(pixel.DEFAULT_PARAMS, latency_offset_us=TRUE_LAW[0],
                     latency_coeffs=TRUE_LAW[1])
    rig = VirtualRig('plane', calib, seed=2, encode=False, pixel_params=params,
                     scene_params={'distance_m': 1.0}, roi=(200, 150, 240, 180),
                     projector=ProjectorState('SCAN', power=0.12))
    frame = rig.frame()
    truth = rig.ground_truth()['depth']
    rmse = {}
    for name, c in (('without', uncalibrated), ('with', calibrated)):
        depth = DepthEstimator(c).depth_from_events(frame.events, int(frame.triggers['t'][0]),
                                                    power=0.12).depth
        have = np.isfinite(depth)
        rmse[name] = float(np.sqrt(np.mean((depth[have] - truth[have]) ** 2)))
    assert rmse['with'] < 0.004 and rmse['without'] > 3 * rmse['with'], rmse
