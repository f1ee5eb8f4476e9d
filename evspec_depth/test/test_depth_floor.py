"""Per-pixel latency floor: a pixel decoded a pass too late goes back to its line."""

import numpy as np
import pytest
from depth_test_helpers import depth_both_ways

from evspec_depth.core import lines as ln
from evspec_depth.core import surface_envelope as se
from evspec_depth.core.pipeline import DepthConfig, DepthConfigError, DepthEstimator

BACKENDS = ('numpy', 'numba')
ROWS, COLS = slice(200, 260), slice(280, 360)


def _plane_patch(g, prior, depth_m, excess_us):
    """Build a frontal patch decoded right, firing ``excess_us`` above its latency floor.

    Returns ``(line int32, depth float32, tmap float32, resid float32)``, -1 / NaN outside.
    """
    shape = g.shape
    line = np.full(shape, -1, np.int32)
    true = se.line_at_depth(g, np.full(shape, depth_m))
    line[ROWS, COLS] = np.floor(true[ROWS, COLS] + 0.5)
    v, u = np.nonzero(line >= 0)
    depth = np.full(shape, np.nan, np.float32)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    z = depth[v, u].astype(np.float64)
    d2 = z * z * g.ray_norm2[v, u] - 2.0 * z * g.ray_dot_centre[v, u] + g.centre_norm2
    latency = prior.floor_us(d2) + excess_us
    tmap = np.full(shape, np.nan, np.float32)
    tmap[v, u] = se._pass_time_numpy(g, line[v, u], (v, u)) + latency
    resid = np.full(shape, np.nan, np.float32)
    resid[v, u] = 0.0
    return line, depth, tmap, resid


def _late_by_one_pass(g, line, depth, tmap, resid, every=7):
    """Decode every ``every``-th patch pixel one line too high (the pass after its own)."""
    late = np.zeros(line.shape, bool)
    v, u = np.nonzero(line >= 0)
    late[v[::every], u[::every]] = True
    v, u = np.nonzero(late)
    own = se._pass_time_numpy(g, line[v, u], (v, u))
    line[v, u] += 1
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    resid[v, u] -= se._pass_time_numpy(g, line[v, u], (v, u)) - own     # t − L − pass
    return late


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_pass_too_late_for_the_floor_goes_back_to_its_line(estimator, backend):
    g, prior = estimator.geometry, estimator.prior
    line, depth, tmap, resid = _plane_patch(g, prior, 0.9, 1.0)
    want_line, want_depth = line.copy(), depth.copy()
    late = _late_by_one_pass(g, line, depth, tmap, resid)
    gate = np.zeros(g.shape, np.uint8)
    moved = ln.enforce_latency_floor(tmap, line, resid, depth, g, prior, 2.0, gate, backend)
    assert moved == late.sum() > 100
    np.testing.assert_array_equal(line, want_line)
    np.testing.assert_allclose(depth, want_depth, rtol=1e-6)
    np.testing.assert_array_equal(gate, late.astype(np.uint8))
    np.testing.assert_allclose(resid[late], 0.0, atol=1e-3)   # its own pass again


@pytest.mark.parametrize('backend', BACKENDS)
def test_pixels_within_the_tolerance_below_the_floor_stay(estimator, backend):
    g, prior = estimator.geometry, estimator.prior
    for excess_us in (-1.5, 0.0, 25.0):      # jitter below the floor; a dark surface
        line, depth, tmap, resid = _plane_patch(g, prior, 0.9, excess_us)
        before = line.copy()
        assert ln.enforce_latency_floor(tmap, line, resid, depth, g, prior, 2.0,
                                        backend=backend) == 0
        np.testing.assert_array_equal(line, before)
    line, depth, tmap, resid = _plane_patch(g, prior, 0.9, -3.0)
    assert ln.enforce_latency_floor(tmap, line, resid, depth, g, prior, 2.0,
                                    backend=backend) == np.count_nonzero(line >= 1)


def test_backends_move_the_same_pixels_of_a_rig_scan(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    est = DepthEstimator(calib, DepthConfig(pixel_floor=False))
    tmap = est.time_map(f.events, int(f.triggers['t'][0])).time_us
    field = est.latency_field(tmap)
    line, resid, depth = ln.decode_lines(tmap, field.pixel_us, est.geometry,
                                         field.inverse_reflectance, est.prior, 'numpy')
    # a latency floor 3 µs above the calibration's: a few thousand pixels fail it
    prior = est.prior_for(0.5)
    out = {}
    for backend in BACKENDS:
        arrays = [a.copy() for a in (line, resid, depth)]
        n = ln.enforce_latency_floor(tmap, arrays[0], arrays[1], arrays[2], est.geometry,
                                     prior, 2.0, backend=backend)
        out[backend] = (n, arrays)
    assert out['numba'][0] == out['numpy'][0] > 100
    np.testing.assert_array_equal(out['numba'][1][0], out['numpy'][1][0])
    np.testing.assert_allclose(out['numba'][1][2], out['numpy'][1][2], rtol=1e-5)


def test_the_floor_is_a_depth_config_switch(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    origin = int(f.triggers['t'][0])
    off = DepthEstimator(calib, DepthConfig(pixel_floor=False))
    assert off.depth_from_events(f.events, origin).stats['floor_moved'] == 0
    on = DepthEstimator(calib, DepthConfig()).depth_from_events(f.events, origin, power=0.5)
    assert on.stats['floor_moved'] > 0
    with pytest.raises(DepthConfigError, match='pixel_floor_tolerance_us'):
        DepthConfig(pixel_floor_tolerance_us=-1.0).validated()


@pytest.mark.parametrize('power', [1.0, 0.5])
def test_the_decodes_floor_screen_gives_the_floors_own_result(calib, plane_frames, power,
                                                              monkeypatch):
    """The floor screened in the decode's rows (numba) moves the pixels its own screen does.

    The floor moves pixels of this scan at full power and more at half power (the floor
    3 µs higher); the depth, lines and stats are the same with the screen made by the
    decode or by the floor kernel.
    """
    a, _, _, _ = depth_both_ways(calib, plane_frames, 'fuse_floor_screen', power, monkeypatch)
    assert a.stats['floor_moved'] > (200 if power < 1.0 else 50)
