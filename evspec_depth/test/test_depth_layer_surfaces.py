"""The layer's latency decided per connected surface (``latency_field.resolve_layer_surfaces``).

A thin dark object near the camera's centre column ties ``L`` with ``L + T`` in every
block; the row-parity roughness of the implied latency tells them apart over a surface.
"""

import numpy as np
import pytest

from evspec_depth.core import latency_field as lf
from evspec_depth.core import lines as ln
from evspec_depth.core import surface_envelope as se

BACKENDS = ('numpy', 'numba')


def _numba_or_skip():
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable')


@pytest.mark.parametrize('backend', BACKENDS)
def test_surfaces_link_8_neighbours_of_one_depth_only(backend):
    if backend == 'numba':
        _numba_or_skip()
    valid = np.zeros((6, 8), bool)
    bins = np.zeros((6, 8), np.int32)
    valid[0:2, 0:2] = True
    bins[0:2, 0:2] = 20                  # surface A
    valid[2, 2] = True
    bins[2, 2] = 22                      # diagonal neighbour of A, 2 bins off: still A
    valid[3, 3] = True
    bins[3, 3] = 30                      # diagonal neighbour, 8 bins off: its own surface
    valid[0, 6:8] = True
    bins[0, 6:8] = 20                    # same depth as A, not connected: another surface
    labels, count = lf.layer_surfaces(valid, bins, tolerance=3, backend=backend)
    assert count == 3
    assert np.all(labels[0:2, 0:2] == labels[0, 0]) and labels[2, 2] == labels[0, 0]
    assert len({labels[0, 0], labels[3, 3], labels[0, 6]}) == 3
    assert labels[0, 7] == labels[0, 6]
    assert np.all(labels[~valid] == -1)


def test_surface_labels_backends_agree_on_random_grids():
    _numba_or_skip()
    rng = np.random.default_rng(3)
    for _ in range(20):
        valid = rng.random((30, 40)) < 0.4
        bins = rng.integers(10, 30, (30, 40)).astype(np.int32)
        a, na = lf.layer_surfaces(valid, bins, backend='numpy')
        b, nb = lf.layer_surfaces(valid, bins, backend='numba')
        assert na == nb
        np.testing.assert_array_equal(a, b)


def _centre_patch(g, depth_m, latency_us, jitter_us, seed=0, cols=slice(288, 352),
                  rows=slice(192, 256)):
    """Time map of a plane patch at the centre columns.

    Every pixel fires ``latency_us`` (+ Gaussian jitter) after the beam; returns
    ``(tmap, depth, layer_bin)`` for 16 px blocks.
    """
    rng = np.random.default_rng(seed)
    shape = g.shape
    true = np.full(shape, -1, np.int64)
    truef = se.line_at_depth(g, np.full(shape, depth_m))
    true[rows, cols] = np.floor(truef[rows, cols] + 0.5).astype(np.int64)
    v, u = np.nonzero(true >= 0)
    tmap = np.full(shape, np.nan, np.float32)
    tmap[v, u] = (se._pass_time_numpy(g, true[v, u], (v, u)) + latency_us
                  + jitter_us * rng.standard_normal(v.size))
    depth = np.full(shape, np.nan, np.float32)
    depth[v, u] = ln._line_depth_numpy(true[v, u].astype(np.int32), g, (v, u))
    nbx, nby = -(-g.width // 16), -(-g.height // 16)
    layer_bin = np.full(nby * nbx, -1, np.int32)
    b = np.unique((v // 16) * nbx + u // 16)
    layer_bin[b] = int((1.0 / depth_m) / lf.INVERSE_DEPTH_BIN)
    return tmap, depth, layer_bin


@pytest.mark.parametrize('backend', BACKENDS)
def test_true_latency_is_smoother_than_its_alias_at_the_centre(estimator, backend):
    """At phase ≈ ½ the histogram ties; the row-to-row jumps do not (summed over a patch)."""
    if backend == 'numba':
        _numba_or_skip()
    g = estimator.geometry
    latency = 30.0
    # measured ratios (3 seeds): 0.976-0.980 over the centre 64 columns, 0.915-0.927 over
    # the centre 128 (the alias's roughness grows with |2φ - 1|)
    for cols, ratio in ((slice(288, 352), 0.99), (slice(256, 384), 0.95)):
        tmap, depth, layer_bin = _centre_patch(g, 1.0, latency, jitter_us=3.5, cols=cols)
        hyp = np.where(layer_bin >= 0, latency, np.nan)
        rough, rough_alias, pairs = lf.parity_roughness(tmap, depth, g, 16, layer_bin, hyp,
                                                        backend=backend)
        used = layer_bin >= 0
        assert pairs[used].sum() > 3000 and np.all(pairs[~used] == 0)
        assert rough[used].sum() < ratio * rough_alias[used].sum()
    # and the roughness sees the shift only modulo 2T: L + 2T reads like L
    hyp2 = hyp + 2.0 * g.line_period_us
    r2, _, _ = lf.parity_roughness(tmap, depth, g, 16, layer_bin, hyp2, backend=backend)
    np.testing.assert_allclose(r2[used].sum(), rough[used].sum(), rtol=1e-9)


def test_parity_roughness_backends_agree(estimator):
    _numba_or_skip()
    g = estimator.geometry
    tmap, depth, layer_bin = _centre_patch(g, 0.8, 22.0, jitter_us=2.0, seed=4,
                                           cols=slice(100, 400), rows=slice(50, 300))
    hyp = np.where(layer_bin >= 0, 20.0 + np.arange(layer_bin.size) % 7, np.nan)
    a = lf.parity_roughness(tmap, depth, g, 16, layer_bin, hyp, backend='numpy')
    b = lf.parity_roughness(tmap, depth, g, 16, layer_bin, hyp, backend='numba')
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_centre_surface_takes_its_true_latency_not_the_floor_choice(estimator, backend):
    """A dark patch at the centre column, every block tied, takes its true latency.

    The floor rule takes ``L − T`` there (a line too far); the surface decision ``L``.
    """
    if backend == 'numba':
        _numba_or_skip()
    g = estimator.geometry
    latency = 30.0                     # dark bark at 1 m; the floor is ≈ 7 µs
    tmap, depth, layer_bin = _centre_patch(g, 1.0, latency, jitter_us=3.5, seed=2)
    model, prior = estimator.block_model, estimator.prior
    nby, nbx = model.shape
    # what the floor rule gives a tied block: the lower of L and L - T
    start = np.where(layer_bin >= 0, latency - g.line_period_us, np.nan).reshape(nby, nbx)
    hist, _ = lf.layer_hough(tmap, depth, g, 16, nbx, layer_bin, backend)
    z = 1.0 / ((np.maximum(layer_bin, 0) + 0.5) * lf.INVERSE_DEPTH_BIN)
    d2 = model.distance2_at_depth(z.reshape(nby, nbx))
    out = lf.resolve_layer_surfaces(start, layer_bin.reshape(nby, nbx), hist, d2, tmap,
                                    depth, g, prior, 16, backend)
    used = layer_bin.reshape(nby, nbx) >= 0
    assert used.sum() >= lf.SURFACE_MIN_BLOCKS
    np.testing.assert_allclose(out[used], latency, atol=0.5 * g.line_period_us)
    assert np.all(np.isnan(out[~used]))


def test_branch_at_1m_is_decoded_on_its_line_with_surface_decisions(calib):
    """Rendered dark branch at 1 m: per-surface decisions remove the line-too-far decode."""
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    from evspec_driver.core import calibration as cal
    from evspec_driver.core.virtual_rig import VirtualRig
    rig = VirtualRig('branch', 'portable', seed=0, scene_params={'distance_m': 1.0},
                     encode=False)
    frame = rig.frame()
    origin = int(frame.triggers['t'][0])
    render = rig.render
    from evspec_driver.core import spectra
    objects = (render.material_id != 0) & (render.material_id != spectra.material_id('wall'))
    true_line = np.round(cal.project_to_projector(calib, render.points)[0])
    share = {}
    for surfaces in (False, True):
        est = DepthEstimator(calib, DepthConfig(layer_surfaces=surfaces))
        res = est.depth_from_events(frame.events, origin)
        ok = objects & render.lit & (res.line_integer >= 0)
        share[surfaces] = np.mean(res.line_integer[ok] == true_line[ok])
    # measured (seed 0): 0.43 of the branch's pixels on their line without, 0.70 with
    assert share[True] > 0.6 and share[True] > share[False] + 0.2


def _branch_scan_at_1m(calib, seed):
    """Return ``(events, origin_us)`` of the branch's first rendered scan at 1 m (numba)."""
    _numba_or_skip()
    from evspec_driver.core.virtual_rig import VirtualRig
    rig = VirtualRig('branch', calib, seed=seed, scene_params={'distance_m': 1.0},
                     encode=False)
    frame = rig.frame()
    return frame.events, int(frame.triggers['t'][0])


def test_the_layers_pixels_are_marked_on_both_backends_and_only_they_take_the_near_rule(
        calib, monkeypatch):
    """The branch at 1 m: ``redecode_layer`` marks its pixels (the envelope's near mask).

    Both backends mark the same pixels (their decodes differ in float precision only),
    and the near rule moves integer lines of marked pixels only: the wall keeps the
    lines the far rule alone gives it. (With the surface gate off: through it a pixel
    the near rule moved in the first pass can open the gate of an unmarked neighbour in
    the second.)
    """
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    events, origin = _branch_scan_at_1m(calib, seed=3)
    seen = {}
    redecode = se.envelope_redecode

    def spy(line, *args, near_mask=None, **kwargs):
        if seen.get('no near'):
            near_mask = None
        moved = redecode(line, *args, near_mask=near_mask, **kwargs)
        seen['mask'] = None if near_mask is None else near_mask.copy()
        seen['line'] = line.copy()
        return moved

    monkeypatch.setattr(se, 'envelope_redecode', spy)
    out = {}
    for name, backend, near in (('numba', 'numba', True), ('numpy', 'numpy', True),
                                ('numba far only', 'numba', False)):
        seen['no near'] = not near
        DepthEstimator(calib, DepthConfig(backend=backend, envelope_surface_gate=False)
                       ).depth_from_events(events, origin)
        out[name] = (seen['mask'], seen['line'])
    mask, mask_numpy = out['numba'][0], out['numpy'][0]
    assert mask is not None and mask.sum() > 500
    assert np.count_nonzero(mask != mask_numpy) <= 0.005 * mask.sum()
    changed = out['numba'][1] != out['numba far only'][1]
    assert changed.any()
    assert np.all(mask[changed] == 1)
    # the switch: no near mask reaches the envelope, the far rule's lines
    seen['no near'] = False
    DepthEstimator(calib, DepthConfig(envelope_near=False, envelope_surface_gate=False)
                   ).depth_from_events(events, origin)
    assert seen['mask'] is None
    np.testing.assert_array_equal(seen['line'], out['numba far only'][1])


def test_the_branch_lends_its_layer_to_blocks_its_twigs_only_graze(calib):
    """The branch at 1 m: ``layer_extend`` adds layer blocks; off, the layer split alone."""
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    events, origin = _branch_scan_at_1m(calib, seed=0)
    blocks = {}
    for extend in (True, False):
        for backend in ('numba', 'numpy'):
            result = DepthEstimator(calib, DepthConfig(layer_extend=extend, backend=backend)
                                    ).depth_from_events(events, origin)
            blocks[extend, backend] = result.stats['layer_blocks']
    assert blocks[True, 'numba'] > blocks[False, 'numba'] > 0
    assert abs(blocks[True, 'numba'] - blocks[True, 'numpy']) <= 1
