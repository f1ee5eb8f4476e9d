"""Lower-envelope re-decode and nearer-layer choice: synthetic surfaces with late flanks."""

import numpy as np
import pytest

from evspec_depth.core import latency_field as lf
from evspec_depth.core import lines as ln
from evspec_depth.core import surface_envelope as se

BACKENDS = ('numpy', 'numba')
OFFSET_US = 5.0


def _patch(g, depth_m, latency_us, late_lines, rows=slice(200, 260), cols=slice(300, 340),
           flank=slice(318, 321)):
    """Plane patch decoded right except a vertical flank decoded ``late_lines`` too high.

    Returns ``(line, depth, tmap, true_line, flank_mask)``; the flank fired
    ``late_lines`` line periods late (grazing incidence), the rest at ``latency_us``.
    """
    shape = g.shape
    true = np.full(shape, -1, np.int64)
    truef = se.line_at_depth(g, np.full(shape, depth_m))
    true[rows, cols] = np.floor(truef[rows, cols] + 0.5).astype(np.int64)
    valid = true >= 0
    flank_cols = flank
    flank = np.zeros(shape, bool)
    flank[rows, flank_cols] = True
    tmap = np.full(shape, np.nan, np.float32)
    v, u = np.nonzero(valid)
    passes = se._pass_time_numpy(g, true[v, u], (v, u))
    late = flank[v, u] * late_lines * g.line_period_us
    tmap[v, u] = passes + latency_us + late
    line = np.where(valid, true + np.where(flank, late_lines, 0), -1).astype(np.int32)
    depth = np.full(shape, np.nan, np.float32)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    return line, depth, tmap, true, flank


@pytest.mark.parametrize('backend', BACKENDS)
def test_dark_grazing_flank_is_pulled_back_to_its_surface(estimator, backend):
    g = estimator.geometry
    line, depth, tmap, true, flank = _patch(g, 1.0, 30.0, 3)
    assert np.all(line[flank] - true[flank] == 3)
    moved = se.envelope_redecode(line, depth, tmap, g, OFFSET_US, backend=backend)
    assert moved > 0
    assert np.all(np.abs(line[flank] - true[flank]) <= 1)
    rest = (true >= 0) & ~flank
    assert np.count_nonzero(line[rest] != true[rest]) <= 0.01 * np.count_nonzero(rest)
    np.testing.assert_allclose(depth[flank], ln._line_depth_numpy(line[flank], g,
                                                                  np.nonzero(flank)),
                               rtol=1e-6)


@pytest.mark.parametrize('backend', BACKENDS)
def test_bright_surface_cannot_move_three_lines(estimator, backend):
    """A bright wire (9 µs latency) cannot be 3 lines late: the physics gate refuses."""
    g = estimator.geometry
    line, depth, tmap, true, flank = _patch(g, 1.0, 9.0, 3)
    before = line.copy()
    se.envelope_redecode(line, depth, tmap, g, OFFSET_US, backend=backend)
    np.testing.assert_array_equal(line[flank], before[flank])


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_dark_flank_one_line_late_moves_under_the_near_rule_a_bright_one_does_not(
        estimator, backend):
    """1.0–1.2 lines over the reference: dark layer pixels move (law at cos 0.3), no other.

    A flank decoded one line late lies 0.5–1.5 lines above its neighbours' lines (theirs
    and its own rounding), so the far rule alone moves only a part of it. With the patch
    as the near mask (the layer's pixels) the near rule moves more of a dark flank
    (30 µs: ≈ 25 µs of excess at the late line passes the near gate), as many as a near
    gate as loose as the far one would; of a bright flank (9 µs: ≈ 4 µs) none more than
    the far rule. Without the mask every pixel is tested as by the far rule alone.
    """
    g = estimator.geometry
    for latency_us in (30.0, 9.0):
        line, depth, tmap, true, flank = _patch(g, 1.0, latency_us, 1,
                                                flank=slice(310, 330))
        layer = (true >= 0).astype(np.uint8)
        out, fixed = {}, {}
        for rule, kw in (('far only', {'near_threshold': se.THRESHOLD_LINES,
                                       'near_mask': layer}),
                         ('no mask', {}),
                         ('near', {'near_mask': layer}),
                         ('loose near gate', {'near_mask': layer,
                                              'near_cos_min': se.COS_MIN})):
            lc, dc = line.copy(), depth.copy()
            se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, backend=backend, **kw)
            rest = (true >= 0) & ~flank
            assert np.array_equal(lc[rest], true[rest])         # nothing else moves
            assert np.all(np.abs(lc[flank] - true[flank]) <= 1)    # none far off
            out[rule] = lc
            fixed[rule] = np.count_nonzero(lc[flank] == true[flank])
        np.testing.assert_array_equal(out['no mask'], out['far only'])
        if latency_us == 30.0:
            assert fixed['near'] == fixed['loose near gate'] > 2 * fixed['far only'] > 0
        else:
            np.testing.assert_array_equal(out['near'], out['far only'])
            assert fixed['loose near gate'] > fixed['near']


def _flank_left_early(g, latency_us, excess_us, late_lines):
    """Return a patch at ``latency_us`` whose 1 px flank fired ``excess_us`` after the offset.

    The outermost pixel of a round surface (in a wider flank its own kind would fill a
    quarter of the window and set the surface gate's quantile), decoded ``late_lines``
    too high, where its excess at that line is small (the decode's rounding: what the
    pixel's own latency leaves the gate).
    """
    line, depth, tmap, true, flank = _patch(g, 1.0, latency_us, 0, flank=slice(318, 319))
    v, u = np.nonzero(flank)
    tmap[v, u] = se._pass_time_numpy(g, true[v, u], (v, u)) + OFFSET_US + excess_us
    line[v, u] = true[v, u] + late_lines
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    return line, depth, tmap, true, flank, (v, u)


@pytest.mark.parametrize('backend', BACKENDS)
def test_the_surface_gate_lets_a_dark_flank_move_that_its_own_latency_refuses(
        estimator, backend):
    """Own excess 1–3 µs at its line, 92 µs at the true one: only the surface opens it.

    The dark surface's pixels fire 25 µs after the offset: 92 · cos_min ≤ 25, so the
    flank (cos θ ≈ 0.27) moves back to its line with the surface gate and stays without
    it. A bright surface (4 µs) keeps the flank either way: 92 · 0.15 > 4.
    """
    g = estimator.geometry
    for latency_us, opens in ((30.0, True), (9.0, False)):
        line, depth, tmap, true, flank, (v, u) = _flank_left_early(g, latency_us, 92.0, 5)
        excess_now = tmap[v, u] - se._pass_time_numpy(g, line[v, u], (v, u)) - OFFSET_US
        assert np.all((excess_now > 0) & (92.0 * se.COS_MIN > excess_now))
        out = {}
        for name, q in (('surface', se.SURFACE_QUANTILE), ('own', None)):
            lc, dc = line.copy(), depth.copy()
            se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, backend=backend,
                                 surface_quantile=q)
            rest = (true >= 0) & ~flank
            assert np.array_equal(lc[rest], true[rest])
            out[name] = lc
        np.testing.assert_array_equal(out['own'][flank], line[flank])
        if opens:
            assert np.all(np.abs(out['surface'][flank] - true[flank]) <= 1)
            assert np.count_nonzero(out['surface'][flank] == true[flank]) > 0.5 * flank.sum()
        else:
            np.testing.assert_array_equal(out['surface'][flank], line[flank])


@pytest.mark.parametrize('backend', BACKENDS)
def test_both_late_edges_of_a_thin_twig_move_by_the_pixels_they_join(estimator, backend):
    """A twig 3 px wide whose two edge columns fired 92 µs after the offset, 5 lines high.

    The late edges are two thirds of each edge pixel's window on the twig, so the whole
    window's 25th percentile is a late edge's excess and refuses the move; the pixels the
    move joins (the centre column, at or below the new line) show the twig's 25 µs.
    Without ``SURFACE_JOIN_MIN`` met (a join minimum above the window) nothing moves.
    """
    g = estimator.geometry
    line, depth, tmap, true, _ = _patch(g, 1.0, 30.0, 0, cols=slice(318, 321))
    edges = np.zeros(true.shape, bool)
    edges[200:260, 318] = edges[200:260, 320] = True
    v, u = np.nonzero(edges)
    tmap[v, u] = se._pass_time_numpy(g, true[v, u], (v, u)) + OFFSET_US + 92.0
    line[v, u] = true[v, u] + 5
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    out = {}
    for join_min in (se.SURFACE_JOIN_MIN, 49):
        lc, dc = line.copy(), depth.copy()
        old = se.SURFACE_JOIN_MIN
        se.SURFACE_JOIN_MIN = join_min
        try:
            se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, backend=backend)
        finally:
            se.SURFACE_JOIN_MIN = old
        centre = (true >= 0) & ~edges
        assert np.array_equal(lc[centre], true[centre])
        out[join_min] = lc
    assert np.all(np.abs(out[se.SURFACE_JOIN_MIN][edges] - true[edges]) <= 1)
    np.testing.assert_array_equal(out[49][edges], line[edges])


@pytest.mark.parametrize('backend', BACKENDS)
def test_the_edge_screen_visits_a_staircase_flank_the_neighbour_test_misses(estimator,
                                                                            backend):
    """A flank climbing one line per pixel: the edge column two lines late, the next one.

    Where the edge pixel's 8-neighbours say at most one line below (not the 1.2 of the
    neighbour test; in some rows their rounding says more), its window two: only the
    edge screen has it visited, and it moves back. No pixel ends farther from its line.
    """
    g = estimator.geometry
    line, depth, tmap, true, edge = _patch(g, 1.0, 30.0, 2, flank=slice(339, 340))
    v, u = np.nonzero((true >= 0) & (np.arange(true.shape[1]) == 338)[None, :])
    line[v, u] += 1
    tmap[v, u] += np.float32(g.line_period_us)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    out = {}
    for screen in (se.EDGE_SCREEN_LINES, None):
        lc, dc = line.copy(), depth.copy()
        se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, backend=backend, edge_screen=screen)
        out[screen] = lc
    fixed = {k: np.count_nonzero(np.abs(o[edge] - true[edge]) <= 1) for k, o in out.items()}
    assert fixed[None] < 0.8 * edge.sum()
    assert fixed[se.EDGE_SCREEN_LINES] == edge.sum()
    lit = true >= 0
    for o in out.values():
        assert np.all(np.abs(o[lit] - true[lit]) <= np.abs(line[lit] - true[lit]))


@pytest.mark.parametrize('quantile', [0.0, 0.25, 0.5, 1.0])
def test_the_surface_excess_is_the_same_on_both_backends(estimator, quantile):
    """The window's same-surface latency quantile: numba = numpy, bit for bit.

    Noisy lines and depths (holes, another surface 10 % deeper beside the patch,
    windows clipped at the image edge), every pixel of the patch and the corners, each
    with a new line 0–5 below its own: edge pixels with enough neighbours at or below it
    take those alone (both kinds occur), the others the whole window.
    """
    kernels = _numba_or_skip()
    g = estimator.geometry
    rng = np.random.default_rng(11)
    line, depth, tmap, true, flank = _patch(g, 0.9, 28.0, 3, rows=slice(0, 60),
                                            cols=slice(0, 80))
    noisy = (true >= 0) & (rng.random(true.shape) < 0.2)
    line[noisy] += rng.integers(-2, 5, np.count_nonzero(noisy)).astype(np.int32)
    line[(true >= 0) & (rng.random(true.shape) < 0.05)] = -1
    v, u = np.nonzero(line >= 0)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    depth[:, 40:44] *= np.float32(1.1)
    tmap[v, u] += rng.normal(0.0, 3.0, v.size).astype(np.float32)
    vi, ui = np.nonzero(true >= 0)
    zi = depth[vi, ui].astype(np.float64)
    new = np.maximum(line[vi, ui], true[vi, ui]) - rng.integers(0, 6, vi.size)
    edge = np.array([kernels._is_edge(line, depth, int(a), int(b), float(z), se.REL_TOL)
                     for a, b, z in zip(vi, ui, zi)])
    assert 0 < edge.sum() < edge.size
    # the edge is the numpy pass's: an 8-neighbour outside, undecoded or off the surface
    z = np.where((line >= 0) & np.isfinite(depth) & (depth > 0), depth, np.nan)
    pad = np.pad(z.astype(np.float64), 1, constant_values=np.nan)
    edge_numpy = np.zeros(vi.size, bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                edge_numpy |= ~se._same_surface(zi, pad[vi + 1 + dv, ui + 1 + du], se.REL_TOL)
    np.testing.assert_array_equal(edge, edge_numpy)
    want = se._surface_excess_numpy(line, depth, tmap, g, vi, ui, zi, new, edge, 3,
                                    se.REL_TOL, OFFSET_US, quantile)
    every, joined = np.empty(49), np.empty(49)
    got = np.array([kernels._surface_excess(
        line, depth, tmap, g.phase_even_us, g.phase_odd_us, g.line_start_us, OFFSET_US,
        int(a), int(b), int(k), bool(e), 3, float(z), se.REL_TOL, quantile,
        se.SURFACE_JOIN_MIN, float(g.ray_a[a, b]), float(g.ray_b[a, b]), g.line_centre,
        g.line_focal, g.coef_alpha, g.coef_beta, every, joined)
        for a, b, k, e, z in zip(vi, ui, new, edge, zi)])
    assert np.isfinite(want).sum() > 0.9 * want.size
    np.testing.assert_array_equal(got, want)
    # both rules occur: some pixels differ from the whole window's quantile
    whole = se._surface_excess_numpy(line, depth, tmap, g, vi, ui, zi, new,
                                     np.zeros(vi.size, bool), 3, se.REL_TOL, OFFSET_US,
                                     quantile)
    assert 0 < np.count_nonzero(whole != want) < want.size


@pytest.mark.parametrize('radius, cols', [(3, slice(300, 340)), (5, slice(300, 340)),
                                          (3, slice(180, 460))])
def test_envelope_numpy_and_numba_agree(estimator, radius, cols):
    """Both backends, the exact test and the shortcut, with and without a near mask.

    The wide patch (280 px) sends its rows through the numba path's dense-row screen,
    whose threshold is per pixel with a near mask.
    """
    g = estimator.geometry
    rng = np.random.default_rng(3)
    line, depth, tmap, true, flank = _patch(g, 0.9, 28.0, 4, cols=cols)
    noisy = (true >= 0) & (rng.random(true.shape) < 0.1)
    line[noisy] += rng.integers(0, 5, np.count_nonzero(noisy)).astype(np.int32)
    v, u = np.nonzero(true >= 0)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    assert se.line_depth_monotonicity(g) != 0         # the portable rig takes the shortcut
    near = np.zeros(true.shape, np.uint8)
    near[:, 310:] = 1                          # the near rule on part of the patch
    for mask in (None, near):
        out = {}
        for backend, monotone in (('numpy', None), ('numba', None), ('numba_exact', 0)):
            lc, dc = line.copy(), depth.copy()
            n = se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, radius=radius,
                                     backend=backend[:5], monotone=monotone,
                                     near_mask=mask)
            out[backend] = (n, lc, dc)
        for other in ('numba', 'numba_exact'):
            assert out['numpy'][0] == out[other][0] > 0
            np.testing.assert_array_equal(out['numpy'][1], out[other][1])
            np.testing.assert_allclose(out['numpy'][2], out[other][2], rtol=1e-6,
                                       equal_nan=True)


def test_later_envelope_passes_near_moves_only_equal_full_passes(estimator):
    """Passes after the first visit only pixels near a move: the same as full passes."""
    g = estimator.geometry
    rng = np.random.default_rng(7)
    line, depth, tmap, true, flank = _patch(g, 0.9, 28.0, 5, flank=slice(312, 327))
    noisy = (true >= 0) & (rng.random(true.shape) < 0.05)
    line[noisy] += rng.integers(1, 4, np.count_nonzero(noisy)).astype(np.int32)
    v, u = np.nonzero(true >= 0)
    depth[v, u] = ln._line_depth_numpy(line[v, u], g, (v, u))
    counts = {}
    for iterations in (1, 4):
        out = {}
        for backend in BACKENDS:
            lc, dc = line.copy(), depth.copy()
            n = se.envelope_redecode(lc, dc, tmap, g, OFFSET_US, backend=backend,
                                     iterations=iterations)
            out[backend] = (n, lc)
        assert out['numpy'][0] == out['numba'][0]
        np.testing.assert_array_equal(out['numpy'][1], out['numba'][1])
        counts[iterations] = out['numpy'][0]
    assert counts[4] > counts[1] > 0          # later passes move pixels too


@pytest.mark.parametrize('backend', BACKENDS)
def test_layer_of_a_block_is_the_nearer_surface(backend):
    hist = np.zeros((2, lf.INVERSE_DEPTH_BINS), np.int32)
    blob = np.array([1, 2, 1])
    hist[0, 11:14] = 25 * blob     # wall dominant, twig second
    hist[0, 19:22] = 5 * blob
    hist[1, 19:22] = 25 * blob     # twig dominant, wall second
    hist[1, 11:14] = 5 * blob
    assert list(lf.second_layer(hist, 5, backend=backend)) == [20, 20]
    assert list(lf.second_layer(hist, 5, nearer=False, backend=backend)) == [20, 12]
    assert list(lf.second_layer(hist, 30, backend=backend)) == [-1, -1]


def test_second_layer_backends_agree_on_random_histograms():
    rng = np.random.default_rng(4)
    hist = rng.poisson(rng.uniform(0.0, 3.0, (500, 1)), (500, lf.INVERSE_DEPTH_BINS))
    hist[::7] = 0
    hist[1::5, rng.integers(0, lf.INVERSE_DEPTH_BINS)] += 40
    hist = hist.astype(np.int32)
    for nearer in (True, False):
        for min_votes in (2, 5, 12):
            np.testing.assert_array_equal(
                lf.second_layer(hist, min_votes, nearer, backend='numpy'),
                lf.second_layer(hist, min_votes, nearer, backend='numba'))


def test_fused_layer_bins_equal_histogram_then_second_layer():
    """The per-block fused kernel (numba path) vs depth_histogram → second_layer."""
    from evspec_depth.core.backend import numba_kernels
    rng = np.random.default_rng(7)
    height, width, block = 70, 90, 16          # partial blocks at the right and bottom
    nby, nbx = -(-height // block), -(-width // block)
    depth = np.full((height, width), 1.6, np.float32)          # a wall ...
    depth[10:50, 20:30] = 0.9                                  # ... a twig in front
    depth[:, 60:] = rng.uniform(0.3, 3.0, (height, width - 60))  # clutter
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[0, :5] = 0.004                                       # beyond the last bin
    for nearer in (True, False):
        for min_votes in (2, 5):
            want = lf.second_layer(lf.depth_histogram(depth, block, nbx, nby, backend='numpy'),
                                   min_votes, nearer, backend='numpy')
            got = np.empty(nby * nbx, np.int32)
            numba_kernels().layer_bins(depth, block, nbx, nby, lf.LAYER_STEP,
                                       lf.INVERSE_DEPTH_BIN, lf.INVERSE_DEPTH_BINS,
                                       float(min_votes), nearer, got)
            np.testing.assert_array_equal(got, want)
            assert (got >= 0).any()


def test_layer_bins_shortcut_on_narrow_blocks_equals_the_histogram():
    """Blocks spanning 1–5 adjacent bins (edge bins, inf, empty) give numpy's layer bins.

    The kernel skips the histogram of a block whose nearest and farthest depths lie
    within three bins; this draws such blocks and wider ones side by side.
    """
    from evspec_depth.core.backend import numba_kernels
    rng = np.random.default_rng(11)
    block, nby, nbx = 16, 6, 8
    nbins = lf.INVERSE_DEPTH_BINS
    depth = np.full((nby * block, nbx * block), np.nan, np.float32)
    spans = []
    for by in range(nby):
        for bx in range(nbx):
            span = int(rng.integers(0, 6))          # 0: an empty block
            spans.append(span)
            if span == 0:
                continue
            first = int(rng.choice([0, nbins - span, int(rng.integers(0, nbins - span))]))
            bins = first + rng.integers(0, span, (block, block))
            bins[0, 0], bins[-2, -2] = first, first + span - 1     # both ends sampled
            z = 1.0 / ((bins + rng.uniform(0.05, 0.95, bins.shape)) * lf.INVERSE_DEPTH_BIN)
            z[bins == nbins - 1] = 0.15                 # beyond the last bin's edge
            z[(bins == 0) & (rng.random(bins.shape) < 0.5)] = np.inf
            depth[by * block:(by + 1) * block, bx * block:(bx + 1) * block] = z
    spans = np.array(spans)
    assert ((spans > 0) & (spans <= 3)).any() and (spans >= 4).any()
    for nearer in (True, False):
        for min_votes in (1, 2, 5, 20):
            want = lf.second_layer(lf.depth_histogram(depth, block, nbx, nby, backend='numpy'),
                                   min_votes, nearer, backend='numpy')
            got = np.empty(nby * nbx, np.int32)
            numba_kernels().layer_bins(depth, block, nbx, nby, lf.LAYER_STEP,
                                       lf.INVERSE_DEPTH_BIN, nbins, float(min_votes),
                                       nearer, got)
            np.testing.assert_array_equal(got, want)
            assert (want[spans >= 4] >= 0).any()        # the wide blocks find layers


def test_decode_gate_flags_do_not_change_the_envelope(calib):
    """The decode's envelope-gate flags only skip pixels the exact gate refuses."""
    from evspec_depth.core.backend import numba_kernels
    from evspec_depth.core.pipeline import DepthEstimator
    from evspec_driver.core.virtual_rig import VirtualRig
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    rig = VirtualRig('branch', 'portable', seed=0, scene_params={'distance_m': 1.0},
                     encode=False)
    frame = rig.frame()
    origin = int(frame.triggers['t'][0])
    est = DepthEstimator(calib)
    out = {}
    for use_gate in (True, False):
        est.use_envelope_gate = use_gate
        out[use_gate] = est.depth_from_events(frame.events, origin)
    assert out[True].stats['envelope_moved'] == out[False].stats['envelope_moved'] > 0
    np.testing.assert_array_equal(out[True].line_integer, out[False].line_integer)
    np.testing.assert_array_equal(out[True].depth, out[False].depth)


def _numba_or_skip():
    from evspec_depth.core.backend import numba_kernels
    kernels = numba_kernels()
    if kernels is None:
        pytest.skip('numba not importable')
    return kernels


def test_same_surface_bounds_are_exact_at_both_ends():
    """The numba shortcut's float32 bounds equal the division test of the window.

    The ends pass the float64 test, the next float32 beyond either fails it.
    """
    k = _numba_or_skip()
    rng = np.random.default_rng(11)
    zis = np.concatenate([rng.uniform(0.05, 20.0, 200), 10.0 ** rng.uniform(-30, 30, 60),
                          [1.4e-45, 3.4e38, 1.0]]).astype(np.float32)
    for tol in (0.2, 0.05, 0.5, 0.9999, 1.0, 3.0, 1e-7, 1e-9, 0.0, -1.0, 1e30, np.nan):
        def passes(zi, zj):
            return zj > 0 and not abs(zi / zj - 1.0) >= tol
        for zi32 in zis:
            zi = float(zi32)
            lo, hi = (np.float32(x) for x in k._same_surface_bounds(zi, tol))
            if not passes(zi, zi):
                assert lo > hi
                continue
            assert lo <= zi32 <= hi
            assert passes(zi, float(lo)) and passes(zi, float(hi))
            below = np.nextafter(lo, np.float32(0))
            assert below <= 0 or not passes(zi, float(below))
            if hi < np.finfo(np.float32).max:
                assert not passes(zi, float(np.nextafter(hi, np.float32(np.inf))))
            for zj in rng.uniform(float(lo), float(hi), 4).astype(np.float32):
                if lo <= zj <= hi:
                    assert passes(zi, float(zj))


def test_window_counts_from_closed_form_bounds_equal_the_exact_ones():
    """The envelope's closed-form same-surface bounds count a window as the exact ones.

    Window depths placed at the exact bounds and a few float32 ulps either side: where
    one lies within the band of a closed-form bound the kernel counts again with the
    exact bounds (``near_bound``); the counts and stored depths then always equal the
    exact bounds' own, and the exact bounds lie inside the bands.
    """
    k = _numba_or_skip()
    rng = np.random.default_rng(5)
    radius = 2
    size = 2 * radius + 1
    recounted = 0
    for tol in (0.1, 0.05, 0.2, 0.45):
        for zi32 in rng.uniform(0.1, 8.0, 150).astype(np.float32):
            zi = float(zi32)
            lo, hi = k._same_surface_bounds(zi, tol)
            quick_lo = np.float32(zi / (1.0 + tol))
            quick_hi = np.float32(zi / (1.0 - tol))
            band = k.QUICK_BOUNDS_BAND
            assert quick_lo * (1 - band) <= lo <= quick_lo * (1 + band)
            assert quick_hi * (1 - band) <= hi <= quick_hi * (1 + band)
            ends = [np.float32(lo), np.float32(hi)]
            steps = rng.integers(-3, 4, size * size)
            picks = rng.integers(0, 2, size * size)
            depth = np.array([ends[p] for p in picks], np.float32)
            for i, s in enumerate(steps):        # a few ulps off the exact bounds
                for _ in range(abs(int(s))):
                    depth[i] = np.nextafter(depth[i], np.float32(np.inf * np.sign(s)))
            depth[rng.random(depth.size) < 0.2] = zi32      # the surface itself
            depth = depth.reshape(size, size)
            line = np.where(rng.random(depth.shape) < 0.1, -1, 7).astype(np.int32)
            z_threshold = np.float32(zi * 0.97)  # the kernel's zb: max(lo, z_thr)
            exact = np.zeros(size * size, np.float32)
            n, m, near = k._window_depths(depth, line, radius, radius, radius, lo, hi,
                                          max(lo, z_threshold), hi, False, exact)
            assert not near
            quick = np.zeros(size * size, np.float32)
            qn, qm, near = k._window_depths(depth, line, radius, radius, radius, quick_lo,
                                            quick_hi, max(quick_lo, z_threshold), quick_hi,
                                            True, quick)
            if near:
                recounted += 1
                qn, qm, _ = k._window_depths(depth, line, radius, radius, radius, lo, hi,
                                             max(lo, z_threshold), hi, False, quick)
            assert (qn, qm) == (n, m)
            np.testing.assert_array_equal(quick[:m], exact[:m])
    assert recounted > 100      # the depths near the bounds did reach the exact path


def test_kth_smallest_equals_the_sorted_value():
    k = _numba_or_skip()
    rng = np.random.default_rng(12)
    for n in (1, 2, 3, 5, 17, 41, 121):
        for dtype in (np.float32, np.float64):
            for ties in (False, True):
                values = rng.uniform(0.5, 1.5, n).astype(dtype)
                if ties:
                    values = np.round(values * 4) / 4
                for rank in {0, n // 3, n // 2, n - 1}:
                    work = values.copy()
                    assert k._kth_smallest(work, n, rank) == np.sort(values)[rank]
                    np.testing.assert_array_equal(np.sort(work), np.sort(values))


def test_envelope_region_marks_suspects_near_moves_and_pixels_next_to_one():
    """Both ways of the next pass's region (few moves: per window; many: dilation)."""
    k = _numba_or_skip()
    rng = np.random.default_rng(13)
    height, width, radius = 60, 80, 5
    gate = (rng.random((height, width)) < 0.9).astype(np.uint8)
    suspects = (rng.random((height, width)) < 0.2).astype(np.uint8)
    none = np.zeros((0, 0), np.uint8)
    for count in (1, 7, 30, 400):           # 30 × 121 > 60 × 80: the dilation
        cells = rng.choice(height * width, count, replace=False)
        moves = np.stack([cells // width, cells % width, np.zeros(count, np.int64)],
                         1).astype(np.int32)
        near = np.zeros((height, width), bool)
        next_to = np.zeros((height, width), bool)
        for v, u, _ in moves:
            near[max(v - radius, 0):v + radius + 1, max(u - radius, 0):u + radius + 1] = True
            next_to[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] = True
        for g in (gate, none):
            for s in (suspects, none):
                out = np.zeros((height, width), np.uint8)
                k.envelope_region(moves, count, radius, g, s, out)
                want = near & (((s > 0) | next_to) if s.size else True)
                if g.size:
                    want &= g > 0
                np.testing.assert_array_equal(out, want.astype(np.uint8))


@pytest.mark.parametrize('surface_gate', [False, True])
@pytest.mark.parametrize('scene, distance_m', [('plane', 0.6), ('branch', 1.0)])
def test_float32_decode_gate_flags_are_conservative(calib, scene, distance_m, surface_gate):
    """Every pixel the float32 decode flags 0 fails the envelope's exact float64 gate.

    With the surface gate a neighbour's latency may open what the pixel's own refuses:
    only a non-positive excess is flagged then.
    """
    from evspec_depth.core import surface_envelope as se
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    from evspec_driver.core.virtual_rig import VirtualRig
    _numba_or_skip()
    rig = VirtualRig(scene, 'portable', seed=1, scene_params={'distance_m': distance_m},
                     encode=False)
    frame = rig.frame()
    est = DepthEstimator(calib, DepthConfig(envelope_surface_gate=surface_gate))
    tmap = est.time_map(frame.events, int(frame.triggers['t'][0])).time_us
    field_ = est.latency_field(tmap)
    line, _, _ = est._decode(tmap, field_, est.prior)
    assert est._gate_valid
    gate = est._buffers()['gate']
    g = est.geometry
    k = line.astype(np.int64)
    v, u = np.nonzero(k >= 1)
    k = k[v, u]
    t = tmap[v, u].astype(np.float64)
    odd = k % 2 == 1
    pe = g.phase_even_us[v, u].astype(np.float64)
    po = g.phase_odd_us[v, u].astype(np.float64)
    offset = est.prior.offset_us
    excess_now = t - (g.line_start_us[k] + np.where(odd, po, pe)) - offset
    excess_prev = t - (g.line_start_us[k - 1] + np.where(odd, pe, po)) - offset
    exact_pass = (excess_now > 0) & (excess_prev * se.COS_MIN <= excess_now)
    if surface_gate:
        exact_pass = excess_now > 0
    assert exact_pass.sum() > 100
    assert not np.any(exact_pass & (gate[v, u] == 0))
    # and the margin is tight: the flags skip most pixels the exact gate refuses
    assert np.count_nonzero(gate[v, u] == 0) > 0.5 * np.count_nonzero(~exact_pass)


def test_the_pipeline_passes_its_envelope_radius(calib, monkeypatch):
    """``envelope_radius_px`` reaches the envelope (default 3, the measured choice)."""
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    seen = []
    real = se.envelope_redecode

    def spy(*args, **kwargs):
        seen.append(kwargs.get('radius'))
        return real(*args, **kwargs)

    monkeypatch.setattr(se, 'envelope_redecode', spy)
    assert DepthConfig().envelope_radius_px == 3
    for radius in (1, 3, 6):
        estimator = DepthEstimator(calib, DepthConfig(envelope_radius_px=radius))
        estimator.warm_up()
        assert seen[-1] == radius


def test_the_pipeline_passes_its_envelope_passes_and_switches(calib, monkeypatch):
    """``envelope_passes`` (default 2, 1–6), the surface gate and the edge screen reach it."""
    from evspec_depth.core.pipeline import DepthConfig, DepthConfigError, DepthEstimator
    seen = []
    real = se.envelope_redecode

    def spy(*args, **kwargs):
        seen.append((kwargs.get('iterations'), kwargs.get('surface_quantile'),
                     kwargs.get('edge_screen')))
        return real(*args, **kwargs)

    monkeypatch.setattr(se, 'envelope_redecode', spy)
    assert DepthConfig().envelope_passes == se.ITERATIONS == 2
    for passes, gate, screen in ((1, True, True), (3, False, True), (6, True, False)):
        DepthEstimator(calib, DepthConfig(envelope_passes=passes, envelope_surface_gate=gate,
                                          envelope_edge_screen=screen)).warm_up()
        assert seen[-1] == (passes, se.SURFACE_QUANTILE if gate else None,
                            se.EDGE_SCREEN_LINES if screen else None)
    for bad in (0, 7, 2.5):
        with pytest.raises(DepthConfigError, match='envelope_passes'):
            DepthConfig(envelope_passes=bad).validated()


@pytest.mark.parametrize('monotone', [-1, 1])
def test_dense_row_screen_flags_every_pixel_the_scalar_screen_keeps(calib, monotone):
    """The vectorised row screen is a superset of the scalar neighbour test, and selective.

    The portable rig's line falls with depth (−1); the rising case (+1: a 3 × 3 minimum,
    neighbours nearer than the threshold depth) is checked on the same maps, odd rows with
    the near rule's 1.0 lines, even ones with 1.2.
    """
    from evspec_depth.core.pipeline import DepthEstimator
    from evspec_driver.core.virtual_rig import VirtualRig
    kernels = _numba_or_skip()
    rig = VirtualRig('branch', 'portable', seed=0, scene_params={'distance_m': 1.0},
                     encode=False)
    frame = rig.frame()
    est = DepthEstimator(calib)
    res = est.depth_from_events(frame.events, int(frame.triggers['t'][0]))
    g = est.geometry
    line, depth = res.line_integer, est._buffers()['depth0']     # integer lines, their depths
    assert se.line_depth_monotonicity(g) == -1
    h, w = line.shape
    threshold = np.where((np.arange(h) % 2 == 1)[:, None], se.NEAR_THRESHOLD_LINES,
                         se.THRESHOLD_LINES)
    bt = (line.astype(np.float64) - threshold - g.line_centre) / g.line_focal
    with np.errstate(invalid='ignore', divide='ignore'):
        z_thr = (g.coef_alpha + g.coef_beta * bt) / (g.ray_a + g.ray_b * bt)
    pad = np.pad(depth.astype(np.float64), 1, constant_values=np.nan)
    beyond = np.zeros((h, w), bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                near = pad[1 + dv:1 + dv + h, 1 + du:1 + du + w]
                with np.errstate(invalid='ignore'):
                    beyond |= (near >= z_thr * (1 - 1e-6)) if monotone < 0 else \
                        (near <= z_thr * (1 + 1e-6))
    usable = (z_thr > 0) & np.isfinite(z_thr)
    keep = (line >= 1) & (depth > 0) & (beyond | ~usable)
    # the edge screen's pixels: an 8-neighbour off the surface (exact test) and a
    # same-surface one more than 0.5 lines below (monotone −1: the portable rig's lines)
    z = np.where((line >= 0) & (depth > 0) & np.isfinite(depth), depth, np.nan)
    zpad = np.pad(z.astype(np.float64), 1, constant_values=np.nan)
    rows, cols = np.mgrid[0:h, 0:w]
    edge = np.zeros((h, w), bool)
    below = np.zeros((h, w), bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                zj = zpad[1 + dv:1 + dv + h, 1 + du:1 + du + w]
                same = se._same_surface(z.astype(np.float64), zj, se.REL_TOL)
                edge |= ~same
                with np.errstate(invalid='ignore'):
                    below |= same & (line - se.line_at_depth(g, zj, (rows, cols)) > 0.5)
    edge_keep = (line >= 1) & (depth > 0) & edge & below
    flags = np.zeros(w, np.uint8)
    extreme = np.empty(w, np.float32)
    scratch = (np.empty(w, np.float32), np.empty(w, np.float32), np.empty(w, np.uint8),
               np.empty(w, np.uint8))
    flagged_by = {}
    for edge_screen in (False, True):
        flagged = needed = 0
        want = (keep | (edge_keep if monotone < 0 else False)) if edge_screen else keep
        for v in range(1, h - 1):
            kernels._envelope_row_candidates(
                line, depth, v, float(threshold[v, 0]), g.ray_a, g.ray_b, g.line_centre,
                g.line_focal, g.coef_alpha, g.coef_beta, monotone, extreme, flags,
                edge_screen, se.REL_TOL, *scratch)
            assert np.all(flags[1:-1][want[v, 1:-1]] == 1), f'row {v}'
            flagged += int(flags[1:-1].sum())
            needed += int(want[v, 1:-1].sum())
        assert 0 < needed <= flagged
        if monotone < 0 and not edge_screen:
            assert flagged <= 2 * needed        # and it screens (5 745 of 302 k here)
        flagged_by[edge_screen] = flagged
    if monotone < 0:        # the edge screen adds the edges only (the branch: ≈ 1 %)
        assert 0 < flagged_by[True] - flagged_by[False] < 0.03 * h * w
    assert np.count_nonzero(edge_keep & ~keep) > 0    # the edge screen adds pixels


def _reference_line(k, depths, rank, li, threshold, a, b, g, monotone):
    """Return the envelope's reference as the kernel computed it before (select the depth)."""
    work = depths.copy()
    m = work.size
    z = k._kth_smallest(work, m, m - 1 - rank if monotone < 0 else rank)
    ref = k._line_at_depth(float(z), a, b, g.line_centre, g.line_focal, g.coef_alpha,
                           g.coef_beta)
    if not li - ref > threshold:
        return k.NO_LINE
    return int(np.floor(ref + 0.5))


def test_counted_reference_line_equals_selecting_the_depth(estimator):
    """Counting over the stored lines gives the selected depth's move and rounded line.

    Windows of the portable rig's pixels with distinct and tied depths, spans of rounded
    lines below and above ``COUNTED_SPAN`` (the selection fallback), first, middle and
    last rank.
    """
    k = _numba_or_skip()
    g = estimator.geometry
    monotone = se.line_depth_monotonicity(g)
    assert monotone != 0
    rng = np.random.default_rng(21)
    rounded = np.empty(64)
    counts = np.zeros(k.COUNTED_SPAN, np.int32)
    checked = moved = wide = 0
    for trial in range(400):
        v, u = int(rng.integers(0, g.height)), int(rng.integers(0, g.width))
        a, b = float(g.ray_a[v, u]), float(g.ray_b[v, u])
        z0 = rng.uniform(0.3, 2.5)
        spread = (0.002, 0.03, 0.3, 0.9)[trial % 4]
        m = int(rng.integers(1, 50))
        depths = (z0 * (1.0 + spread * rng.uniform(-1, 1, m))).astype(np.float32)
        if trial % 5 == 0:
            depths = np.round(depths * 200) / 200          # ties
        depths = depths.astype(np.float32)
        li = float(np.floor(k._line_at_depth(float(depths.min() if monotone > 0
                                                   else depths.max()), a, b,
                                             g.line_centre, g.line_focal, g.coef_alpha,
                                             g.coef_beta)) + rng.integers(0, 8))
        lines = [k._line_at_depth(float(z), a, b, g.line_centre, g.line_focal,
                                  g.coef_alpha, g.coef_beta) for z in depths]
        wide += np.ptp(np.floor(np.array(lines) + 0.5)) >= k.COUNTED_SPAN
        for rank in sorted({0, m // 3, m - 1}):
            want = _reference_line(k, depths, rank, li, se.THRESHOLD_LINES, a, b, g,
                                   monotone)
            got = k._envelope_counted_line(depths.copy(), m, rank, li, se.THRESHOLD_LINES,
                                           a, b, g.line_centre, g.line_focal, g.coef_alpha,
                                           g.coef_beta, rounded, counts)
            assert got == want, (trial, rank)
            assert not counts.any()                           # scratch left zero
            checked += 1
            moved += want != k.NO_LINE
    assert checked > 900 and 100 < moved < checked    # both answers, many times
    assert wide > 10                                  # the selection fallback too


def _twig_over_a_wall(rng=None):
    """Depth (96, 128): a wall at 1.6 m, a 2 px twig at 1.0 m crossing it diagonally.

    The twig is wide enough for a layer in most blocks; where it only grazes a block it
    leaves a few pixels there. Returns ``(depth, layer_field)`` with the layer of every
    block holding ≥ 20 twig pixels (latency 30 µs, its reflectance term 0.5).
    """
    depth = np.full((96, 128), 1.6, np.float32)
    v, u = np.mgrid[0:96, 0:128]
    twig = np.abs(u - 1.2 * v - 8) < 1.2
    depth[twig] = 1.0
    if rng is not None:
        depth[rng.random(depth.shape) < 0.05] = np.nan
    nby, nbx = 6, 8
    counts = np.zeros((nby, nbx), int)
    np.add.at(counts, (v[twig] // 16, u[twig] // 16), 1)
    has = counts >= 20
    bins = np.where(has, int(1.0 / 1.0 / lf.INVERSE_DEPTH_BIN), -1).ravel().astype(np.int32)
    latency = np.where(has, 30.0, np.nan).ravel()
    inverse = np.where(has, 0.5, np.nan).ravel()
    return depth, lf.LayerField(bins, latency, inverse), counts


@pytest.mark.parametrize('backend', BACKENDS)
def test_blocks_grazed_by_a_layered_twig_take_the_layer_of_their_neighbour(backend):
    depth, layer, counts = _twig_over_a_wall()
    extended, n = lf.extend_layers(layer, depth, 16, 6, 8, backend=backend)
    had = layer.bin >= 0
    took = (extended.bin >= 0) & ~had
    assert n == took.sum() > 0
    grazed = ((counts > 0) & (counts < 20)).ravel()
    # every block it extends to holds twig pixels (≥ 2 sampled ones) next to a layer block
    assert np.all(grazed[took])
    assert np.all(extended.latency_us[took] == 30.0) and np.all(extended.bin[took] == 20)
    np.testing.assert_array_equal(extended.bin[had], layer.bin[had])
    # a wall-only block never takes a layer, nor does anything without a layer nearby
    assert not np.any(took[(counts == 0).ravel()])
    none = lf.LayerField(np.full(48, -1, np.int32), np.full(48, np.nan), np.full(48, np.nan))
    assert lf.extend_layers(none, depth, 16, 6, 8, backend=backend)[1] == 0


def test_a_twig_at_another_depth_than_its_neighbours_layer_is_not_extended():
    depth, layer, counts = _twig_over_a_wall()
    far_layer = lf.LayerField(np.where(layer.bin >= 0, layer.bin + 6, -1).astype(np.int32),
                              layer.latency_us, layer.inverse_reflectance)
    for backend in BACKENDS:
        assert lf.extend_layers(far_layer, depth, 16, 6, 8, backend=backend)[1] == 0


def test_layer_extension_backends_agree_on_random_scenes():
    rng = np.random.default_rng(5)
    for trial in range(6):
        depth, layer, _ = _twig_over_a_wall(rng)
        depth = depth * rng.uniform(0.9, 1.1, depth.shape).astype(np.float32)
        out = {b: lf.extend_layers(layer, depth, 16, 6, 8, backend=b) for b in BACKENDS}
        assert out['numpy'][1] == out['numba'][1]
        for field in ('bin', 'latency_us', 'inverse_reflectance'):
            np.testing.assert_array_equal(getattr(out['numpy'][0], field),
                                          getattr(out['numba'][0], field))
