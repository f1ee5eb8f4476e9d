"""The sub-line fit across the row: each pixel's line averaged with its surface's row."""

import dataclasses

import numpy as np
import pytest

from evspec_depth.core import geometry as geo
from evspec_depth.core import lines as ln
from evspec_depth.core import surface_envelope as se
from evspec_depth.core.pipeline import DepthConfig, DepthConfigError, DepthEstimator

BACKENDS = ('numpy', 'numba')


def _patch(g, depth_m, rows, cols, seed=0, noise_lines=0.2):
    """Fractional lines (+ per-pixel noise) and their depths of a frontal patch."""
    rng = np.random.default_rng(seed)
    true = se.line_at_depth(g, np.full(g.shape, depth_m)).astype(np.float32)
    line = np.full(g.shape, np.nan, np.float32)
    line[rows, cols] = true[rows, cols]
    line[rows, cols] += rng.normal(0.0, noise_lines, line[rows, cols].shape).astype(np.float32)
    depth = geo.depth_from_line(g, line)
    return line, depth, true


@pytest.mark.parametrize('backend', BACKENDS)
def test_the_row_mean_takes_out_per_column_noise(estimator, backend):
    g = estimator.geometry
    rows, cols = slice(100, 200), slice(100, 300)
    line, depth, true = _patch(g, 0.9, rows, cols)
    before = np.sqrt(np.mean((line[rows, cols] - true[rows, cols]) ** 2))
    assert ln.lateral_refine(line, depth, g, 3, 1.5, 0.2, 3.0, backend) == 0
    inner = (slice(100, 200), slice(103, 297))     # full windows: 7 columns
    after = np.sqrt(np.mean((line[inner] - true[inner]) ** 2))
    assert after < 0.45 * before                    # 1 / sqrt(7) = 0.38
    np.testing.assert_allclose(depth[inner], geo.depth_from_line(g, line)[inner], rtol=1e-5)
    assert np.isnan(line[99]).all() and np.isnan(depth[:, 300]).all()    # none made


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_wire_and_a_step_are_not_averaged_into_their_background(estimator, backend):
    g = estimator.geometry
    line, depth, _ = _patch(g, 1.0, slice(100, 200), slice(100, 300), noise_lines=0.0)
    wire = se.line_at_depth(g, np.full(g.shape, 0.9)).astype(np.float32)   # ≈ 5 lines off
    line[100:200, 200] = wire[100:200, 200]
    depth[100:200, 200] = geo.depth_from_line(g, line)[100:200, 200]
    nearer = se.line_at_depth(g, np.full(g.shape, 0.95)).astype(np.float32)
    line[150:200, 250:300] = nearer[150:200, 250:300]          # a step 2.5 lines nearer
    depth[150:200, 250:300] = geo.depth_from_line(g, line)[150:200, 250:300]
    want = line.copy()
    ln.lateral_refine(line, depth, g, 3, 1.5, 0.2, 3.0, backend)
    # the rows' lines climb < 0.03 lines per column: each pixel keeps its surface's line
    np.testing.assert_allclose(line[100:200, 200], want[100:200, 200], atol=1e-6)
    np.testing.assert_allclose(line[150:200, 247:253], want[150:200, 247:253], atol=0.05)
    assert np.abs(depth[100:200, 200] - 0.9).max() < 2e-3


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_pixel_the_mean_takes_out_of_the_depth_range_is_dropped_and_counted(
        estimator, backend):
    g = estimator.geometry
    line, depth, _ = _patch(g, 1.0, slice(100, 101), slice(100, 107), noise_lines=0.0)
    flat = float(depth[100, 103])
    line[100, 100:103] += np.float32(1.0)      # its left neighbours one line further
    depth[:] = geo.depth_from_line(g, line)
    if depth[100, 100] > flat:                 # the range ends just beyond pixel 103
        limits = (0.2, flat + 1e-4)
    else:
        limits = (flat - 1e-4, 3.0)
    assert ln.lateral_refine(line, depth, g, 3, 1.5, *limits, backend) >= 1
    assert np.isnan(line[100, 103]) and np.isnan(depth[100, 103])
    assert np.array_equal(np.isnan(line), np.isnan(depth))


def test_the_backends_agree_bit_for_bit_on_the_lines_of_a_rig_scan(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    est = DepthEstimator(calib, DepthConfig(refine_lateral_px=0))
    res = est.depth_from_events(f.events, int(f.triggers['t'][0]))
    line = res.line.copy()
    rng = np.random.default_rng(5)      # off-by-one decodes and outliers among them
    v, u = np.nonzero(np.isfinite(line))
    pick = rng.choice(v.size, 2000, replace=False)
    line[v[pick], u[pick]] += rng.choice([-30.0, -1.0, 1.0, 2.0], 2000).astype(np.float32)
    depth = geo.depth_from_line(est.geometry, line)
    out = {}
    for backend in BACKENDS:
        arrays = (line.copy(), depth.copy())
        out[backend] = (ln.lateral_refine(*arrays, est.geometry, 3, 1.5, 0.2, 3.0, backend),
                        arrays)
    assert out['numba'][0] == out['numpy'][0]
    np.testing.assert_array_equal(out['numba'][1][0], out['numpy'][1][0])
    have = np.isfinite(out['numpy'][1][1])
    np.testing.assert_array_equal(np.isfinite(out['numba'][1][1]), have)
    np.testing.assert_allclose(out['numba'][1][1][have], out['numpy'][1][1][have], rtol=1e-5)
    assert not np.array_equal(out['numba'][1][0], line, equal_nan=True)


def test_the_pipeline_applies_it_after_the_fit_and_counts_what_it_drops(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    origin = int(f.triggers['t'][0])
    assert DepthConfig().refine_lateral_px == 3 and DepthConfig().refine_lateral_lines == 1.5
    off = DepthEstimator(calib, DepthConfig(refine_lateral_px=0)).depth_from_events(
        f.events, origin)
    est = DepthEstimator(calib, DepthConfig())
    on = est.depth_from_events(f.events, origin)
    assert on.stats['valid'] == np.count_nonzero(np.isfinite(on.depth))
    assert on.stats['valid'] == off.stats['valid'] - on.stats['rejected_lateral']
    assert off.stats['rejected_lateral'] == 0 and 'lateral' in on.ms
    # the last stage: the fit's lines and depths, averaged along the rows
    line, depth = off.line.copy(), off.depth.copy()
    dropped = ln.lateral_refine(line, depth, est.geometry, 3, 1.5, 0.2, 3.0, 'numba')
    assert dropped == on.stats['rejected_lateral']
    np.testing.assert_array_equal(line, on.line)
    np.testing.assert_array_equal(depth, on.depth)
    assert not np.array_equal(on.line, off.line, equal_nan=True)
    no_refine = DepthEstimator(calib, DepthConfig(refine=False)).depth_from_events(
        f.events, origin)
    integer = no_refine.line[np.isfinite(no_refine.line)]
    assert np.array_equal(integer, np.round(integer))     # integer lines stay integer
    for bad in (-1, 11, 1.5):
        with pytest.raises(DepthConfigError, match='refine_lateral_px'):
            DepthConfig(refine_lateral_px=bad).validated()
    with pytest.raises(DepthConfigError, match='refine_lateral_lines'):
        DepthConfig(refine_lateral_lines=0.0).validated()


def test_the_light_plane_table_path_gives_the_closed_forms_result(estimator):
    g = estimator.geometry
    table = dataclasses.replace(g, analytic=False)      # as a rig with distortion
    line, depth, _ = _patch(g, 0.8, slice(100, 200), slice(100, 300), seed=2)
    results = {}
    for name, geometry in (('closed', g), ('table', table)):
        for backend in BACKENDS:
            arrays = (line.copy(), depth.copy())
            assert ln.lateral_refine(*arrays, geometry, 3, 1.5, 0.2, 3.0, backend) == 0
            results[name, backend] = arrays
    for key, (got_line, got_depth) in results.items():
        np.testing.assert_array_equal(got_line, results['closed', 'numpy'][0])
        have = np.isfinite(got_depth)
        np.testing.assert_array_equal(have, np.isfinite(line))
        np.testing.assert_allclose(got_depth[have], results['closed', 'numpy'][1][have],
                                   rtol=1e-5)


def test_the_filter_and_the_mean_in_one_row_loop_in_parts_give_the_twins_result(
        calib, plane_frames):
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    frames, _ = plane_frames
    f = frames[1]
    est = DepthEstimator(calib, DepthConfig(refine_lateral_px=0, surface_support_lines=0))
    res = est.depth_from_events(f.events, int(f.triggers['t'][0]))
    g = est.geometry
    line = res.line.copy()
    rng = np.random.default_rng(7)      # off-surface pixels for the filter to drop
    v, u = np.nonzero(np.isfinite(line))
    pick = rng.choice(v.size, 3000, replace=False)
    line[v[pick], u[pick]] += rng.choice([-6.0, -1.0, 1.0, 3.0], 3000).astype(np.float32)
    depth = geo.depth_from_line(g, line)
    slope = ln.line_row_slope(g)
    want_line, want_depth = line.copy(), depth.copy()      # the numpy twins in turn
    want = (ln.surface_support_filter(want_line, want_depth, slope, 1.0, 1, 'numpy'),
            ln.lateral_refine(want_line, want_depth, g, 3, 1.5, 0.2, 3.0, 'numpy'))
    assert want[0] > 100 and want[1] >= 0
    args = (g, slope, 1.0, 1, 3, 1.5, 0.2, 3.0)
    whole = (line.copy(), depth.copy())
    assert ln.surface_lateral_rows(*whole, *args) == want
    np.testing.assert_array_equal(whole[0], want_line)
    have = np.isfinite(want_depth)
    np.testing.assert_array_equal(np.isfinite(whole[1]), have)
    np.testing.assert_allclose(whole[1][have], want_depth[have], rtol=1e-5)
    # in parts into other arrays (as while a scan arrives, then at its close): the same
    height = g.shape[0]
    out = (np.empty_like(line), np.empty_like(depth))
    counts = [ln.surface_lateral_rows(line, depth, *args, out=out, rows=rows)
              for rows in ((0, 150), (150, 151), (151, height))]
    assert tuple(np.sum(counts, axis=0)) == want
    np.testing.assert_array_equal(out[0], whole[0])
    np.testing.assert_array_equal(out[1], whole[1])
    with pytest.raises(ValueError, match='row 0'):
        ln.surface_lateral_rows(line, depth, *args, rows=(10, 20))
    # the numpy path: the twins in turn, the whole image in place only
    twins = (line.copy(), depth.copy())
    assert ln.surface_lateral_rows(*twins, *args, backend='numpy') == want
    np.testing.assert_array_equal(twins[0], want_line)
    with pytest.raises(ValueError, match='whole image'):
        ln.surface_lateral_rows(line, depth, *args, rows=(0, 20), backend='numpy')
