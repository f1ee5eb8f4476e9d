"""Tests of the virtual rig's scenes and ground truth (evspec_driver.core.scenes)."""

import math

import numpy as np
import pytest

from evspec_driver.core import calibration as cal
from evspec_driver.core import scenes
from evspec_driver.core import spectra
from evspec_driver.core.scenes import SceneError


@pytest.fixture(scope='module')
def portable():
    return cal.load_calibration('portable')


@pytest.fixture(scope='module')
def lab():
    return cal.load_calibration('lab')


def _pixel_of(calib, point):
    u, v = cal.project_points(calib.camera, np.asarray(point, dtype=np.float64))
    return int(round(float(v))), int(round(float(u)))


# --- analytic geometry -------------------------------------------------------------------


@pytest.mark.parametrize('distance_m', [0.3, 0.6, 1.5])
def test_plane_depth_is_distance_everywhere(portable, distance_m):
    r = scenes.make_scene('plane', distance_m=distance_m).render(portable)
    assert r.depth.shape == (480, 640) and r.depth.dtype == np.float32
    assert np.all(np.isfinite(r.depth))
    assert np.abs(r.depth - distance_m).max() < 1e-5
    assert np.allclose(r.normal.reshape(-1, 3), [0.0, 0.0, -1.0], atol=1e-6)
    assert np.all(r.material_id == spectra.material_id('plaster'))
    assert np.all(r.label == scenes.LABEL_BACKGROUND)
    # the portable projector covers the whole view over 0.3-1.5 m
    assert r.lit.mean() > 0.999


def test_tilted_plane_depth_is_analytic(portable):
    d, tilt = 0.8, 30.0
    r = scenes.make_scene('plane', distance_m=d, tilt_deg=tilt).render(portable)
    a = math.radians(tilt)
    n = np.array([0.0, math.sin(a), math.cos(a)])
    rays = cal.pixel_rays(portable.camera)
    expected = (d * math.cos(a) / (rays @ n)) * rays[..., 2]
    assert np.abs(r.depth - expected).max() < 1e-5
    lit = r.lit
    cos_expected = np.abs((portable.extrinsics.T - r.points[lit]) @ n) / r.projector_distance[lit]
    assert np.allclose(r.cos_incidence[lit], cos_expected, atol=1e-5)


def test_pose_moves_the_scene(portable):
    d, tilt = 0.6, 20.0
    plane = scenes.make_scene('plane', distance_m=d)
    shifted = plane.render(portable, pose=np.array([[1, 0, 0, 0], [0, 1, 0, 0],
                                                    [0, 0, 1, 0.2], [0, 0, 0, 1.0]]))
    assert np.abs(shifted.depth - (d + 0.2)).max() < 1e-5
    # a rotation about the camera x axis through (0, 0, d) equals the tilted plane
    a = math.radians(-tilt)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    pose = np.eye(4)
    pose[:3, :3] = rx
    pose[:3, 3] = np.array([0.0, 0.0, d]) - rx @ np.array([0.0, 0.0, d])
    rotated = plane.render(portable, pose=pose)
    tilted = scenes.make_scene('plane', distance_m=d, tilt_deg=tilt).render(portable)
    assert np.abs(rotated.depth - tilted.depth).max() < 1e-5
    assert np.allclose(rotated.normal, tilted.normal, atol=1e-5)
    assert np.array_equal(rotated.lit, tilted.lit)
    with pytest.raises(SceneError):
        plane.render(portable, pose=np.eye(3))


def test_lit_points_lie_on_the_light_plane_of_their_line(portable):
    r = scenes.make_scene('statue', distance_m=0.5).render(portable)
    lit = r.lit
    assert lit.sum() > 100000
    pts = r.points[lit].astype(np.float64)
    n, d = cal.light_plane(portable, r.projector_line[lit].astype(np.float64))
    assert np.abs(np.sum(n * pts, axis=1) - d).max() < 2e-5
    # ray ∩ light plane recovers the depth: what the depth pipeline will do
    rays = cal.pixel_rays(portable.camera)[lit]
    z = d / np.sum(n * rays, axis=1) * rays[:, 2]
    assert np.abs(z - r.depth[lit]).max() < 5e-5
    # and the projector coordinates are the projection of the surface point
    ln, sm = cal.project_to_projector(portable, pts)
    assert np.allclose(ln, r.projector_line[lit], atol=1e-3)
    assert np.allclose(sm, r.projector_sample[lit], atol=1e-3)
    dist = np.linalg.norm(pts - portable.extrinsics.T, axis=1)
    assert np.allclose(dist, r.projector_distance[lit], atol=1e-5)
    assert np.all((r.cos_incidence[lit] > 0) & (r.cos_incidence[lit] <= 1.0 + 1e-6))
    # unlit pixels carry NaN projector data
    assert np.all(np.isnan(r.projector_line[~lit])) and np.all(np.isnan(r.cos_incidence[~lit]))


# --- shadows -----------------------------------------------------------------------------


def _segment_hits_box(p, c, lo, hi):
    """Return whether each segment p → c (p (N, 3), c (3,)) crosses the box [lo, hi]."""
    d = c[None] - p
    with np.errstate(divide='ignore', invalid='ignore'):
        t1 = (lo[None] - p) / d
        t2 = (hi[None] - p) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return (tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)


def test_shadow_of_an_occluder_is_exact(portable):
    b = scenes.MeshBuilder()
    scenes.add_quad(b, [0, 0, 1.0], [2.0, 0, 0], [0, 2.0, 0], 'plaster')
    centre, half = np.array([0.02, 0.03, 0.55]), np.array([0.05, 0.04, 0.02])
    scenes.add_box(b, centre, half, 'wood')
    scene = scenes.Scene('occluder', b.build())
    r = scene.render(portable)
    on_plane = r.material_id == spectra.material_id('plaster')
    p = r.points[on_plane].astype(np.float64)
    c = portable.extrinsics.T
    eps = 2e-4
    outer = _segment_hits_box(p, c, centre - half - eps, centre + half + eps)
    inner = _segment_hits_box(p, c, centre - half + eps, centre + half - eps)
    sure = outer == inner
    assert inner.sum() > 2000  # a real shadow, not an empty test
    assert np.array_equal(r.lit[on_plane][sure], ~inner[sure])
    assert (~sure).sum() < 0.01 * on_plane.sum()
    # the occluder's front face is lit, and the shadow lies below it (projector above)
    box = r.material_id == spectra.material_id('wood')
    assert r.lit[box].mean() > 0.95
    rows_shadow = np.nonzero(on_plane & ~r.lit)[0]
    rows_box = np.nonzero(box)[0]
    assert np.median(rows_shadow) > np.median(rows_box)


@pytest.mark.parametrize('y0, lit_expected', [(-0.05, False), (0.05, True)])
def test_thin_sheet_lit_from_behind_is_dark(portable, y0, lit_expected):
    # a sheet in the plane y = y0 + 0.3 z; with y0 = -0.05 it separates the camera
    # (y = 0) from the projector (y = -0.1): the projector lights its back face only
    k = 0.3
    b = scenes.MeshBuilder()
    zc = 0.4
    hv = 0.2 * np.array([0.0, k, 1.0]) / math.hypot(k, 1.0)
    scenes.add_quad(b, [0.0, y0 + k * zc, zc], [0.1, 0.0, 0.0], hv, 'leaf')
    r = scenes.Scene('sheet', b.build()).render(portable)
    seen = r.hit
    assert seen.sum() > 2000
    if lit_expected:
        assert r.lit[seen].mean() > 0.99
    else:
        assert not r.lit.any()


# --- materials, labels, reflectance ------------------------------------------------------


def test_color_chart_patches(portable):
    scene = scenes.make_scene('color_chart', distance_m=0.5)
    r = scene.render(portable)
    ids = set(np.unique(r.material_id).tolist())
    checker_ids = {spectra.CHECKER_ID_BASE + i for i in range(1, 25)}
    assert checker_ids <= ids
    table = spectra.material_band_table(portable.bands)
    for i, centre in enumerate(scene.params['patch_centres_m'], start=1):
        row, col = _pixel_of(portable, centre)
        assert r.material_id[row, col] == spectra.CHECKER_ID_BASE + i
        assert np.allclose(r.reflectance[row, col], table[spectra.CHECKER_ID_BASE + i])
    # top-left patch is dark skin, bottom-left is white
    row, col = _pixel_of(portable, scene.params['patch_centres_m'][0])
    assert row < 240 and col < 320
    assert spectra.material(int(r.material_id[row, col])).description.endswith('dark skin')


def test_material_panels_labels_and_reflectance(lab):
    scene = scenes.make_scene('material_panels', distance_m=0.7)
    r = scene.render(lab)
    assert r.reflectance.shape == (480, 640, 6) and r.band_names[0] == 'NIR650'
    for name, centre in zip(scene.params['materials'], scene.params['panel_centres_m']):
        row, col = _pixel_of(lab, centre)
        m = spectra.material(name)
        assert r.material_id[row, col] == m.id
        assert r.label[row, col] == m.label
        expected = [spectra.band_reflectance(name, b.wavelength_nm, b.bandwidth_nm)
                    for b in lab.bands]
        assert np.allclose(r.reflectance[row, col], expected, atol=1e-6)
        assert np.all(r.response[row, col] > 0)
    assert {0, 1, 2} == set(np.unique(r.label).tolist())
    # the leaf panel's NIR step is visible in the ground truth
    row, col = _pixel_of(lab, scene.params['panel_centres_m'][1])
    assert r.reflectance[row, col, 3] > 3 * r.reflectance[row, col, 2] * 0.9


def test_wires_are_hit_at_lab_distances(portable):
    metal = spectra.material_id('metal')
    counts = {}
    for d in (0.5, 1.0):
        r = scenes.make_scene('wire_globe', distance_m=d, background_m=None).render(portable)
        counts[d] = int(np.count_nonzero(r.material_id == metal))
    # 1.5 mm wires: ~1.7 px wide at 0.5 m, ~0.8 px at 1 m — thinner, but still hit
    assert counts[1.0] > 1000 and counts[0.5] > 1.5 * counts[1.0]


def test_every_scene_builds_and_renders(portable):
    for name in scenes.SCENE_NAMES:
        scene = scenes.make_scene(name)
        r = scene.render(portable)
        assert r.scene_name == name and r.shape == (480, 640)
        assert r.hit.mean() > 0.5, name
        assert set(np.unique(r.label).tolist()) <= {0, 1, 2}
        for mid in np.unique(r.material_id):
            if mid:
                spectra.material(int(mid))
        assert np.all(r.reflectance[~r.hit] == 0)
        assert r.points.dtype == np.float32 and r.material_id.dtype == np.uint16
        assert r.label.dtype == np.uint8 and r.lit.dtype == bool
        assert r.reflectance.dtype == np.float32 and r.response.dtype == np.float32
        g = r.irradiance_geometry()
        assert np.all(g[~r.lit] == 0) and np.all(g[r.lit] > 0)


def test_scene_registry_errors():
    with pytest.raises(SceneError, match='unknown scene'):
        scenes.make_scene('teapot')
    with pytest.raises(SceneError, match='distance_m'):
        scenes.make_scene('plane', distance_m=0.05)
    with pytest.raises(SceneError, match='no parameter'):
        scenes.make_scene('plane', colour='red')
    with pytest.raises(SceneError, match='behind'):
        scenes.make_scene('statue', distance_m=0.8, background_m=0.5)


# --- canopy ------------------------------------------------------------------------------


@pytest.mark.parametrize('seed', [0, 1, 2, 3, 4])
def test_canopy_label_fractions(portable, seed):
    r = scenes.canopy_scene(seed).render(portable)
    f = r.label_fractions()
    assert 0.35 <= f['leaf'] <= 0.60, f
    assert 0.05 <= f['branch'] <= 0.15, f
    assert 0.25 <= f['background'] <= 0.55, f
    assert sum(f.values()) == pytest.approx(1.0)


def test_canopy_is_deterministic_for_a_seed():
    a = scenes.canopy_scene(7)
    b = scenes.make_scene('canopy', seed=7)
    c = scenes.canopy_scene(8)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.triangle_label, b.mesh.triangle_label)
    assert np.array_equal(a.mesh.triangle_material, b.mesh.triangle_material)
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or \
        not np.array_equal(a.mesh.vertices, c.mesh.vertices)


# --- caching and the projected-image hook -------------------------------------------------


def test_render_is_cached_and_read_only(portable):
    scene = scenes.make_scene('branch')
    r1 = scene.render(portable)
    assert scene.render('portable') is r1
    assert scene.render(portable, bands=('R',)).reflectance.shape == (480, 640, 1)
    with pytest.raises(ValueError):
        r1.depth[0, 0] = 1.0
    assert r1.render_ms > 0


def test_projected_image_gain(portable):
    r = scenes.make_scene('plane', distance_m=0.6).render(portable)
    lines, samples = portable.scan.lines, portable.scan.samples_per_line
    ramp = np.broadcast_to(np.arange(lines, dtype=np.float32)[:, None], (lines, samples))
    gain = scenes.projected_image_gain(r, ramp)
    lit = r.lit
    assert gain.shape == (480, 640)
    assert np.allclose(gain[lit], np.clip(r.projector_line[lit], 0, lines - 1), atol=1e-3)
    img = np.zeros((lines, samples, 3), np.float32)
    img[..., 0] = 1.0
    img[:, samples // 2:, 1] = 1.0
    g3 = scenes.projected_image_gain(r, img)
    assert g3.shape == (480, 640, 3)
    assert np.allclose(g3[lit, 0], 1.0) and np.all(g3[..., 2] == 0)
    right = lit & (r.projector_sample > samples // 2 + 1)
    left = lit & (r.projector_sample < samples // 2 - 2)
    assert np.allclose(g3[right, 1], 1.0) and np.allclose(g3[left, 1], 0.0)
    assert np.all(gain[~lit] == 0)
    with pytest.raises(SceneError):
        scenes.projected_image_gain(r, np.zeros(5))


def test_relative_photocurrent_and_footprint(portable):
    r = scenes.make_scene('plane', distance_m=1.0, material='reference_99').render(portable)
    rel = r.relative_photocurrent()
    assert rel.shape == (480, 640, 3)
    # centre pixel: point (0, 0, 1), projector at (0, -0.1, 0): cosθ = 1/√1.01, d² = 1.01
    expected = (1.0 / math.sqrt(1.01)) / 1.01
    assert np.allclose(rel[240, 320], expected, rtol=2e-3)
    assert rel.max() <= 1.0 + 1e-5
    leaf = scenes.make_scene('plane', distance_m=1.0, material='leaf').render(portable)
    ratio = leaf.relative_photocurrent()[240, 320] / rel[240, 320]
    assert np.allclose(ratio, leaf.reflectance[240, 320] / 0.99, rtol=1e-3)
    line_span, sample_span = r.projector_footprint()
    # 480 rows over 46.8° vs 720 lines over 60°: ~1.2 lines per camera pixel
    assert 1.0 < np.nanmedian(line_span) < 1.4
    assert 2.0 < np.nanmedian(sample_span) < 3.5
