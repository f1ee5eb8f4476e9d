"""Core unit tests with analytic answers: geometry, time map, decode, refinement, backends."""

import numpy as np
import pytest
from depth_test_helpers import depth_both_ways, plane_time_map

from evspec_depth.core import geometry as geo
from evspec_depth.core import latency_field as lf
from evspec_depth.core import lines as ln
from evspec_depth.core.pipeline import DepthConfig, DepthConfigError, DepthEstimator
from evspec_depth.core.time_map import TimeMapError, build_time_map
from evspec_driver.core.events import EVENT_DTYPE

BACKENDS = ('numpy', 'numba')


def test_triangulating_the_line_of_a_plane_gives_its_depth(calib, estimator):
    line = geo.line_from_depth(calib, np.full((480, 640), 0.8))
    z = geo.depth_from_line(estimator.geometry, line)
    assert np.nanmax(np.abs(z - 0.8)) < 1e-5
    for backend in BACKENDS:
        est = DepthEstimator(calib, DepthConfig(backend=backend))
        np.testing.assert_allclose(est.triangulate(line), 0.8, atol=1e-5)


def test_light_plane_table_matches_the_closed_form(calib, estimator):
    g = estimator.geometry
    line = np.linspace(0.0, 719.0, 480 * 640).reshape(480, 640)
    closed = geo.depth_from_line(g, line)
    table = geo.depth_from_line(g.__class__(**{**g.__dict__, 'analytic': False}), line)
    ok = np.isfinite(closed) & (closed < 5)
    assert np.nanmax(np.abs(closed[ok] - table[ok]) / closed[ok]) < 1e-6


def _events(records):
    ev = np.zeros(len(records), EVENT_DTYPE)
    for i, (t, x, y, p) in enumerate(records):
        ev[i] = (t, x, y, p)
    return ev


@pytest.mark.parametrize('backend', BACKENDS)
def test_time_map_statistics(backend):
    origin = 1000
    ev = _events([(1010, 1, 0, 1), (1012, 1, 0, 1), (1013, 1, 0, 0), (1040, 1, 0, 1),
                  (1020, 2, 0, 1), (1005, 3, 0, 0), (1030, 700, 0, 1), (999, 4, 0, 1),
                  (1100, 0, 1, 1)])
    expect = {'first': 10.0, 'last': 40.0, 'mean': (10 + 12 + 40) / 3,
              'robust_mean': 11.0}
    for name, value in expect.items():
        tm = build_time_map(ev, origin, 1000.0, 8, 2, name, cluster_us=14.0, backend=backend)
        assert tm.time_us[0, 1] == pytest.approx(value), name
        assert tm.time_us[0, 2] == 20.0 and tm.time_us[1, 0] == 100.0
        assert np.isnan(tm.time_us[0, 3]) and np.isnan(tm.time_us[0, 4])  # OFF only / early
        assert tm.on_count[0, 1] == 3 and tm.out_of_bounds == 1 and tm.outside_window == 1
    with pytest.raises(TimeMapError):
        build_time_map(ev, origin, 1000.0, 8, 2, 'median')


@pytest.mark.parametrize('backend', BACKENDS)
def test_exact_times_decode_to_the_rounded_line(calib, estimator, backend):
    g = estimator.geometry
    tmap, truth = plane_time_map(calib, 0.9, latency_us=7.0)
    latency = np.full(tmap.shape, 7.0, np.float32)
    line, resid, depth = ln.decode_lines(tmap, latency, g, backend=backend)
    valid = line >= 0
    assert valid.mean() > 0.999
    np.testing.assert_array_equal(line[valid], np.rint(truth[valid]))
    assert np.nanmax(np.abs(resid)) < 0.1   # phase tables at the nominal 1 m: ~0.03 us
    assert np.nanmax(np.abs(depth[valid] - 0.9)) < 0.03   # the integer line's depth


def test_refinement_recovers_the_fraction_of_a_rounded_ramp():
    rows = np.arange(480, dtype=np.float64)[:, None]
    true = 40.0 + 1.13 * rows + np.linspace(0, 0.7, 640)[None, :]
    integer = np.rint(true).astype(np.int32)
    integer[240, 320] += 1                         # an off-by-one decode is corrected
    for backend in BACKENDS:
        fit = ln.refine_lines(integer, half_window=8, backend=backend)
        err = (fit - true)[8:-8]
        assert np.sqrt(np.mean(err ** 2)) < 0.06
        assert abs(fit[240, 320] - true[240, 320]) < 0.15
    assert np.sqrt(np.mean((integer - true) ** 2)) > 0.25


def test_support_filter_counts_agreeing_neighbours():
    line = np.full((5, 5), 100, np.int32)
    line[2, 2] = 400          # an isolated outlier
    line[0, 0] = -1
    for backend in BACKENDS:
        support = ln.support_count(line, 3, backend)
        assert support[2, 2] == 0 and support[2, 1] == 7 and support[4, 4] == 3
        assert support[0, 0] == 0 and support[1, 1] == 6


@pytest.mark.parametrize('latency', [6.0, 20.0, 30.0])
def test_latency_field_recovers_a_constant_latency(calib, estimator, latency):
    tmap, _ = plane_time_map(calib, 0.8, latency, jitter_us=1.0, seed=3)
    fld = estimator.latency_field(tmap)
    assert np.median(np.abs(fld.pixel_us - latency)) < 0.5
    assert np.percentile(np.abs(fld.pixel_us - latency), 99) < 2.0
    assert fld.ambiguous.any()            # the centre columns tie L with L + T ...
    assert np.all(np.abs(fld.block_us[fld.ambiguous] - latency) < 2.0)   # ... resolved


def test_block_resolution_numba_equals_numpy_bit_for_bit(calib, estimator, plane_frames):
    """The one-kernel block resolution (peaks, floor rule, neighbours) vs the numpy path."""
    frames, _ = plane_frames
    g = estimator.geometry
    model = estimator.block_model
    nby, nbx = model.shape
    period = 2.0 * g.line_period_us
    rng = np.random.default_rng(5)
    f = frames[1]
    base = estimator.time_map(f.events, int(f.triggers['t'][0])).time_us
    ambiguous_seen = 0
    for trial in range(6):
        tmap = base + np.float32(rng.uniform(0.0, 40.0))
        tmap[rng.random(tmap.shape) < 0.3 * (trial % 3)] = np.nan    # sparse / empty blocks
        hist, tsum, tcount = lf.block_hough(tmap, g, 16, row_step=4)
        if trial == 5:
            hist = rng.integers(0, 6, hist.shape).astype(np.float32)  # many ties
        votes = tcount.reshape(nby, nbx)
        tmean = np.where(votes > 0, tsum.reshape(nby, nbx) / np.maximum(votes, 1), 0.0)
        d2 = rng.uniform(0.1, 4.0, (nby, nbx))
        for radius, offset in ((3, 0.0), (2, -5.0), (0, 3.7)):
            for kwargs in ({'block_time_us': tmean}, {'distance2_m2': d2}):
                got = [lf.resolve_blocks(hist, votes, None, model, estimator.prior, period, 2,
                                         0.7, radius, offset, backend, **kwargs)
                       for backend in BACKENDS]
                np.testing.assert_array_equal(got[0][0], got[1][0])
                np.testing.assert_array_equal(got[0][1], got[1][1])
                ambiguous_seen += int(got[0][1].sum())
        fields = [DepthEstimator(calib, DepthConfig(backend=b)).latency_field(tmap)
                  for b in BACKENDS]
        for name in ('pixel_us', 'block_us', 'ambiguous', 'inverse_reflectance'):
            np.testing.assert_array_equal(getattr(fields[0], name), getattr(fields[1], name))
    assert ambiguous_seen > 100


@pytest.mark.parametrize('shape, block', [((480, 640), 16), ((100, 70), 8), ((37, 5), 12)])
def test_block_upsampling_is_opencvs_bilinear_rule_on_both_backends(shape, block):
    import cv2
    cells = (-(-shape[0] // block), -(-shape[1] // block))
    values = np.random.default_rng(2).uniform(0.0, 60.0, cells)
    expected = cv2.resize(values.astype(np.float32), (cells[1] * block, cells[0] * block),
                          interpolation=cv2.INTER_LINEAR)[:shape[0], :shape[1]]
    got = [lf.upsample_blocks(values, shape, block, backend) for backend in BACKENDS]
    np.testing.assert_array_equal(got[0], got[1])
    assert got[0].shape == shape and got[0].dtype == np.float32
    np.testing.assert_allclose(got[0], expected, rtol=0, atol=1e-4)
    assert got[0][0, 0] == np.float32(values[0, 0])       # the edges hold the edge cells


def test_filling_missing_blocks_is_the_same_on_both_backends():
    """Random grids with holes (NaN, inf, none valid, an ROI's ring): the same bits."""
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    rng = np.random.default_rng(5)
    grids = []
    for trial in range(60):
        grid = rng.normal(10.0, 3.0, (rng.integers(1, 31), rng.integers(1, 41)))
        grid[rng.random(grid.shape) < rng.random()] = np.nan
        grid[rng.random(grid.shape) < 0.05] = np.inf
        grids.append(grid)
    roi = np.full((30, 40), np.nan)
    roi[8:22, 10:30] = rng.normal(10.0, 1.0, (14, 20))
    grids += [roi, np.full((4, 5), np.nan)]
    for grid in grids:
        want = lf._fill_missing(grid, 'numpy')
        got = lf._fill_missing(grid, 'numba')
        np.testing.assert_array_equal(got.view(np.uint64), want.view(np.uint64))
        assert np.isfinite(got).all()


def test_latency_floor_picks_the_multiple_of_two_line_periods(calib):
    prior = lf.LatencyPrior(5.0, (2.0,), reflectance_max=1.0, tolerance_us=4.0)
    assert prior.floor_us(np.array(1.0)) == pytest.approx(7.0)
    np.testing.assert_allclose(prior.inverse_current(prior.law_us(np.array([0.5, 3.0]))),
                               [0.5, 3.0])
    period = 2 * calib.scan.line_period_us
    got = lf.unwrap_to_floor(np.array([1.0, 20.0]), lambda lat: np.array([1.0, 1.0]),
                             prior, period)
    np.testing.assert_allclose(got, [1.0 + period, 20.0])


@pytest.mark.parametrize('backend', BACKENDS)
def test_pipeline_on_an_exact_plane(calib, backend):
    tmap, _ = plane_time_map(calib, 0.9, 7.5, jitter_us=0.5, seed=1)
    est = DepthEstimator(calib, DepthConfig(backend=backend))
    result = est.depth_from_time_map(tmap)
    valid = np.isfinite(result.depth)
    assert valid.mean() > 0.99
    err = result.depth[valid] - 0.9
    assert np.sqrt(np.mean(err ** 2)) < 0.002
    unrefined = DepthEstimator(calib, DepthConfig(backend=backend, refine=False))
    err0 = unrefined.depth_from_time_map(tmap).depth - 0.9
    assert np.sqrt(np.nanmean(err0 ** 2)) > 2 * np.sqrt(np.mean(err ** 2))


def test_backends_agree_on_a_rig_scan(calib, plane_frames):
    frames, _ = plane_frames
    f = frames[1]
    origin = int(f.triggers['t'][0])
    a = DepthEstimator(calib, DepthConfig(backend='numba')).depth_from_events(f.events, origin)
    b = DepthEstimator(calib, DepthConfig(backend='numpy')).depth_from_events(f.events, origin)
    both = np.isfinite(a.depth) & np.isfinite(b.depth)
    assert np.count_nonzero(np.isfinite(a.depth) ^ np.isfinite(b.depth)) <= 0.002 * both.sum()
    assert np.mean(np.abs(a.depth[both] - b.depth[both]) < 1e-4) > 0.998


def _noisy_ramp_lines(seed):
    """Integer lines of a tilted plane with off-by-one decodes, holes, jumps and outliers."""
    rng = np.random.default_rng(seed)
    rows = np.arange(480, dtype=np.float64)[:, None]
    true = 40.0 + 1.13 * rows + np.linspace(0, 0.7, 640)[None, :]
    line = np.rint(true).astype(np.int32)
    off = rng.random(line.shape) < 0.01
    line[off] += rng.choice([-2, -1, 1, 2], off.sum())
    line[rng.random(line.shape) < 0.02] = -1
    line[rng.random(line.shape) < 0.002] = rng.integers(0, 720, 1)   # background events
    line[200:203, 100:300] += 40                                      # a short second layer
    return line


@pytest.mark.parametrize('refine', [True, False])
def test_fused_refine_and_finish_agrees_with_the_numpy_stages(calib, refine):
    """The numba fused kernel vs numpy refine_lines + support filter + triangulation."""
    config = DepthConfig(refine=refine, refine_half_window=5)
    fused = DepthEstimator(calib, config.with_changes(backend='numba'))
    staged = DepthEstimator(calib, config.with_changes(backend='numpy'))
    for seed in range(2):
        line = _noisy_ramp_lines(seed)
        got_line, got_depth, got_rejected, got_valid, got_decoded, _ = \
            fused.refine_finish(line, 1)
        fit = ln.refine_lines(line, 5, 3, 0.75, 'numpy') if refine else None
        want_line, want_depth, want_rejected = staged.finalize(line, fit, 1)
        assert got_rejected == want_rejected > 0
        assert got_valid == np.count_nonzero(np.isfinite(got_depth))
        assert got_decoded == np.count_nonzero(line >= 0)
        np.testing.assert_array_equal(np.isfinite(got_depth), np.isfinite(want_depth))
        have = np.isfinite(got_depth)
        np.testing.assert_allclose(got_line[have], want_line[have], atol=1e-4)
        np.testing.assert_allclose(got_depth[have], want_depth[have], rtol=1e-5)
        # bit for bit the staged numba kernels (refine_columns, support_count, finalize)
        fit = ln.refine_lines(line, 5, 3, 0.75, 'numba') if refine else None
        old_line, old_depth, old_rejected = fused.finalize(line, fit, 1)
        np.testing.assert_array_equal(got_line, old_line)
        np.testing.assert_array_equal(got_depth, old_depth)
        if refine:     # off-by-one decodes are refitted without themselves
            true = 40.0 + 1.13 * np.arange(480)[:, None] + np.linspace(0, 0.7, 640)
            err = np.abs(got_line - true)[5:-5][have[5:-5] & (line[5:-5] >= 0)]
            assert np.percentile(err, 99) < 0.5 and np.median(err) < 0.06


def _clipped_windows_per_row(line, half=5, jump=3):
    """Count per row the decoded pixels whose ±half window leaves their run (numpy)."""
    height = line.shape[0]
    start = np.zeros_like(line)
    for r in range(1, height):
        same = (line[r] >= 0) & (line[r - 1] >= 0) & (np.abs(line[r] - line[r - 1]) <= jump)
        start[r] = np.where(same, start[r - 1], r)
    end = np.full_like(line, height - 1)
    for r in range(height - 2, -1, -1):
        end[r] = np.where(start[r + 1] == start[r], end[r + 1], r)
    rows = np.arange(height)[:, None]
    clipped = (line >= 0) & ((start > rows - half) | (end < rows + half))
    return clipped.sum(axis=1)


@pytest.mark.parametrize('hole_fraction', [0.001, 0.3])
def test_fused_refine_fits_clipped_windows_as_the_staged_kernels(calib, hole_fraction):
    """Clipped refine windows, one by one or vectorised, give the staged kernels' bits.

    Few per row (a plane) take the scalar path, many (the canopy's short runs) the
    vector loops.
    """
    from evspec_depth.core import _kernels_numba as kernels
    fused = DepthEstimator(calib, DepthConfig(backend='numba', refine_half_window=5))
    rng = np.random.default_rng(7)
    rows = np.arange(480, dtype=np.float64)[:, None]
    line = np.rint(40.0 + 1.13 * rows + np.linspace(0, 0.7, 640)[None, :]).astype(np.int32)
    off = rng.random(line.shape) < 0.01
    line[off] += rng.choice([-1, 1], off.sum())
    line[rng.random(line.shape) < hole_fraction] = -1
    dense = _clipped_windows_per_row(line) * kernels.CLIPPED_DENSE_DIVISOR > line.shape[1]
    # (the top and bottom rows' windows all meet the image edge: dense on any scene)
    assert dense.all() if hole_fraction > 0.1 else not dense[5:-5].any()
    got_line, got_depth, _, _, _, _ = fused.refine_finish(line, 1)
    fit = ln.refine_lines(line, 5, 3, 0.75, 'numba')
    old_line, old_depth, _ = fused.finalize(line, fit, 1)
    np.testing.assert_array_equal(got_line, old_line)
    np.testing.assert_array_equal(got_depth, old_depth)


@pytest.mark.parametrize('refine, min_support', [(True, 1), (True, 0), (False, 1)])
def test_the_fused_finish_resumed_between_row_steps_equals_one_whole_run(calib, refine,
                                                                         min_support):
    """``refine_finish_rows`` over consecutive step ranges: one whole run, bit for bit."""
    from evspec_depth.core.backend import numba_kernels
    kernels = numba_kernels()
    if kernels is None:
        pytest.skip('numba not importable')
    fused = DepthEstimator(calib, DepthConfig(backend='numba', refine=refine))
    b = fused._buffers()
    rng = np.random.default_rng(7)
    lag = fused.config.refine_half_window if refine else 0
    for seed in range(3):
        line = _noisy_ramp_lines(seed)
        line[rng.random(line.shape) < 0.05] = -1
        whole = fused.refine_finish(line, min_support)
        height = line.shape[0]
        for _ in range(4):
            cuts = sorted(int(c) for c in rng.integers(1, height + lag, rng.integers(1, 6)))
            out_line = np.empty(line.shape, np.float32)
            out_depth = np.empty(line.shape, np.float32)
            for start, stop in zip([0] + cuts, cuts + [height + lag]):
                counts = fused._refine_rows(line, min_support, out_line, out_depth, start,
                                            stop)
            assert tuple(int(c) for c in counts) == (whole[2], whole[3], counts[2],
                                                     whole[4])
            np.testing.assert_array_equal(out_line, whole[0])
            np.testing.assert_array_equal(out_depth, whole[1])
            assert not b['off_mask'].any() and fused._open_off_pixels == 0
    assert kernels.REFINE_STATE_SIZE == b['refine_state'].size


def test_fused_support_filter_equals_the_staged_kernels_at_every_threshold(calib):
    """The pairwise support count of the fused kernel vs ``support_count`` (1–8 needed)."""
    fused = DepthEstimator(calib, DepthConfig(backend='numba', refine=False))
    line = _noisy_ramp_lines(2)
    line[0, :50] = 100          # borders: a jump along the top row, holes down one side
    line[:, -1] = -1
    for min_support in range(1, 9):
        got = fused.refine_finish(line, min_support)
        want = fused.finalize(line, None, min_support)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[2] == want[2] > 0


def test_rig_scan_depth_matches_the_ground_truth(calib, estimator, plane_frames):
    frames, gt = plane_frames
    f = frames[1]
    result = estimator.depth_from_events(f.events, int(f.triggers['t'][0]))
    lit = gt['lit'] & np.isfinite(gt['depth'])
    roi = np.zeros(lit.shape, bool)
    roi[120:360, 160:480] = True
    have = lit & roi & np.isfinite(result.depth)
    assert have.sum() / (lit & roi).sum() > 0.99
    err = result.depth[have] - gt['depth'][have]
    assert np.sqrt(np.mean(err ** 2)) < 0.002


def test_config_errors_name_the_field():
    with pytest.raises(DepthConfigError, match='min_support'):
        DepthConfig(min_support=12).validated()
    with pytest.raises(DepthConfigError, match='time_statistic'):
        DepthConfig(time_statistic='median').validated()
    with pytest.raises(DepthConfigError, match='min_depth_m'):
        DepthConfig(min_depth_m=2.0, max_depth_m=1.0).validated()
    for radius in (0, 11, 2.5):
        with pytest.raises(DepthConfigError, match='envelope_radius_px'):
            DepthConfig(envelope_radius_px=radius).validated()


WARM_UP_PROBE = """
import json, numba, numpy as np
from std_msgs.msg import Header
from evspec_depth import conversions as conv
from evspec_depth.core.backend import numba_kernels
from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
from evspec_driver.core.virtual_rig import VirtualRig
kernels = numba_kernels()
est = DepthEstimator('portable', DepthConfig(reflectance_max=0.15))
warm = est.warm_up()
conv.pointcloud_msg(warm.depth, est.geometry.ray_x, est.geometry.ray_y, Header())
dispatchers = {n: f for n, f in vars(kernels).items()
               if isinstance(f, numba.core.registry.CPUDispatcher)}
before = {n: len(f.signatures) for n, f in dispatchers.items()}
frame = VirtualRig('canopy', 'portable', seed=0, scene_params={'distance_m': 0.8},
                   encode=False).frame()
partial = est.open_time_map(int(frame.triggers['t'][0]))
for chunk in np.array_split(frame.events, 13):
    partial.add(chunk)
result = est.depth_from_partial(partial, power=0.8)
conv.depth_image_msg(result.depth, Header())
conv.pointcloud_msg(result.depth, est.geometry.ray_x, est.geometry.ray_y, Header())
print(json.dumps({'stats': result.stats, 'grown': sorted(
    n for n, f in dispatchers.items() if len(f.signatures) != before[n])}))
"""


def test_warm_up_compiles_every_kernel_a_scan_and_its_messages_use():
    """After ``warm_up`` a real scan (envelope moves, layers, floor) compiles nothing new.

    In a fresh process: here earlier tests may have compiled the kernels already. With a
    cold numba cache a kernel first compiled on a live scan holds the GIL for seconds.
    """
    import json
    import subprocess
    import sys

    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba is not installed: the numpy paths compile nothing')
    run = subprocess.run([sys.executable, '-c', WARM_UP_PROBE], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    stats = out['stats']
    assert stats['envelope_moved'] and stats['layer_blocks'] and stats['floor_moved']
    assert out['grown'] == []


def test_one_event_scans_and_packets_compile_nothing_after_the_warm_up():
    # a 1-record field view is contiguous (numba layout C): without the padding a one-event
    # scan compiled a second time_map_first in the depth worker at run time
    from evspec_depth.core.backend import numba_kernels
    estimator = DepthEstimator('portable', DepthConfig(backend='numba'))
    estimator.warm_up()
    k = numba_kernels()
    kernels = (k.time_map_first, k.time_map_first_add_votes)
    before = [len(f.signatures) for f in kernels]
    one = np.zeros(1, EVENT_DTYPE)
    one['t'], one['x'], one['y'], one['p'] = 2000, 5, 7, 1
    result = estimator.depth_from_events(one, 0)
    assert result.stats['events_used'] == 1 and result.stats['pixels_with_events'] == 1
    partial = estimator.open_time_map(0)
    partial.add(one)
    assert partial.used == 1 and partial.pixels == 1
    assert [len(f.signatures) for f in kernels] == before
    # the other statistics' kernel: one version for 0, 1 and many events
    robust = DepthEstimator('portable', DepthConfig(backend='numba', time_statistic='mean'))
    assert robust.time_map(np.repeat(one, 5), 0).used == 5
    versions = len(k.time_map.signatures)
    assert robust.time_map(one, 0).used == 1 and robust.time_map(one[:0], 0).used == 0
    assert len(k.time_map.signatures) == versions


@pytest.mark.parametrize('power', [1.0, 0.5])
def test_the_decode_interpolates_the_latency_rows_as_the_upsampled_maps(calib, plane_frames,
                                                                        power, monkeypatch):
    """The field's rows blended in the decode (numba) give what the (H, W) maps give.

    Depth, lines and stats are the same either way — and the decode's lines, residuals and
    depths — and the field's lazy per-pixel map is the bilinear upsampling of its filled
    block grid.
    """
    a, est, events, origin = depth_both_ways(calib, plane_frames, 'field_rows_in_decode',
                                             power, monkeypatch)
    assert a.stats['valid'] > 50000
    field = a.latency_field
    assert field.corrects_distance
    np.testing.assert_array_equal(
        a.latency_us, lf.upsample_blocks(field.filled_us, est.shape, field.block, 'numpy'))
    # the decode itself, residuals included (they move with any latency change)
    tmap = est.time_map(events, origin).time_us
    field = est.latency_field(tmap, power=power)
    prior = est.prior_for(power)
    decoded = {}
    for rows in (True, False):
        monkeypatch.setattr(DepthEstimator, 'field_rows_in_decode', rows)
        decoded[rows] = [x.copy() for x in est._decode(tmap, field, prior)]
    for x, y in zip(decoded[True], decoded[False]):
        np.testing.assert_array_equal(x, y)
