"""Outlier filter, second test: a pixel needs a neighbour on its own surface."""

import numpy as np
import pytest

from evspec_depth.core import lines as ln
from evspec_depth.core import surface_envelope as se
from evspec_depth.core.pipeline import DepthConfig, DepthConfigError, DepthEstimator

BACKENDS = ('numpy', 'numba')


def _frontal(g, depth_m, rows, cols):
    """Fractional lines and depths of a frontal patch at ``depth_m`` (NaN outside)."""
    line = np.full(g.shape, np.nan, np.float32)
    true = se.line_at_depth(g, np.full(g.shape, depth_m)).astype(np.float32)
    line[rows, cols] = true[rows, cols]
    depth = np.where(np.isfinite(line), np.float32(depth_m), np.nan).astype(np.float32)
    return line, depth


def _vertical_wire(g, line, depth, wire_m, col, rows):
    """Put a 1 px vertical wire at ``wire_m`` in front of the patch; return its lines."""
    true = se.line_at_depth(g, np.full(g.shape, wire_m)).astype(np.float32)
    line[rows, col] = true[rows, col]
    depth[rows, col] = wire_m
    return true[:, col]


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_wire_pixel_decoded_lines_late_loses_its_support(estimator, backend):
    g = estimator.geometry
    slope = ln.line_row_slope(g)
    line, depth = _frontal(g, 1.1, slice(150, 330), slice(250, 390))
    _vertical_wire(g, line, depth, 0.95, 320, slice(160, 320))
    # three lines late at one wire pixel: the old test (integer lines within 3 of a
    # neighbour's) still finds the wire pixel below it, 1.9 lines off
    line[240, 320] += 3.0
    depth[240, 320] = ln._line_depth_numpy(np.array([line[240, 320]]), g,
                                           (np.array([240]), np.array([320])))[0]
    want = np.isfinite(line)
    want[240, 320] = False
    dropped = ln.surface_support_filter(line, depth, slope, 1.0, 1, backend)
    assert dropped == 1
    np.testing.assert_array_equal(np.isfinite(line), want)
    np.testing.assert_array_equal(np.isfinite(depth), want)


@pytest.mark.parametrize('backend', BACKENDS)
def test_surfaces_keep_their_pixels_frontal_tilted_and_thin(estimator, backend):
    g = estimator.geometry
    slope = ln.line_row_slope(g)
    line, depth = _frontal(g, 0.8, slice(100, 200), slice(100, 300))
    wire = _vertical_wire(g, line, depth, 0.6, 400, slice(100, 300))    # alone, 1 px
    assert np.all(np.abs(np.diff(wire[100:300])) > 0.9)    # neighbours ≥ 0.9 lines apart
    # a floor receding from the camera: + 0.8 line per column, + 2 per row
    v, u = np.mgrid[300:400, 100:300]
    line[300:400, 100:300] = 150.0 + 0.8 * (u - 100) + 2.0 * (v - 300)
    depth[300:400, 100:300] = 1.0
    before = np.isfinite(line).sum()
    assert ln.surface_support_filter(line, depth, slope, 1.0, 1, backend) == 0
    assert np.isfinite(line).sum() == before


@pytest.mark.parametrize('min_support', [1, 2, 3])
def test_backends_drop_the_same_pixels_of_a_rig_scan(calib, plane_frames, min_support):
    frames, _ = plane_frames
    f = frames[1]
    est = DepthEstimator(calib, DepthConfig(surface_support_lines=0.0))
    res = est.depth_from_events(f.events, int(f.triggers['t'][0]))
    line, depth = res.line.copy(), res.depth.copy()
    rng = np.random.default_rng(3)     # background activity: random lines anywhere
    v, u = np.nonzero(np.isfinite(line))
    pick = rng.choice(v.size, 300, replace=False)
    line[v[pick], u[pick]] += rng.uniform(-40, 40, 300).astype(np.float32)
    slope = ln.line_row_slope(est.geometry)
    out = {}
    for backend in BACKENDS:
        arrays = (line.copy(), depth.copy())
        out[backend] = (ln.surface_support_filter(*arrays, slope, 1.0, min_support,
                                                  backend), arrays)
    assert out['numba'][0] == out['numpy'][0] >= 250
    for a, b in zip(out['numba'][1], out['numpy'][1]):
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))


def test_the_test_is_a_depth_config_setting(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    origin = int(f.triggers['t'][0])
    off = DepthEstimator(calib, DepthConfig(surface_support_lines=0.0))
    on = DepthEstimator(calib, DepthConfig(surface_support_lines=0.2))
    a = off.depth_from_events(f.events, origin)
    b = on.depth_from_events(f.events, origin)
    assert a.stats['rejected_surface'] == 0 < b.stats['rejected_surface']
    assert b.stats['valid'] == a.stats['valid'] - b.stats['rejected_surface']
    assert b.stats['valid'] == np.count_nonzero(np.isfinite(b.depth))
    no_filter = DepthEstimator(calib, DepthConfig(surface_support_lines=0.2,
                                                  outlier_filter=False))
    assert no_filter.depth_from_events(f.events, origin).stats['rejected_surface'] == 0
    with pytest.raises(DepthConfigError, match='surface_support_lines'):
        DepthConfig(surface_support_lines=-1.0).validated()
