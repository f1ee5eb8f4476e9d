"""Metric tests: the bounded ICP cannot slide along a thin structure's null space."""

import numpy as np
import pytest

from evspec_depth.core import metrics

o3d = pytest.importorskip('open3d')


def _cylinder_scene(radius_m=0.004, length_m=0.6, depth_m=1.0):
    """Build a thin horizontal cylinder (a twig) at ``depth_m``: raycaster, points, normals."""
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius_m, height=length_m,
                                                     resolution=32, split=1)
    mesh.rotate(mesh.get_rotation_matrix_from_xyz((0.0, np.pi / 2, 0.0)), center=(0, 0, 0))
    mesh.translate((0.0, 0.0, depth_m))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.25, 0.25, 3000)
    phi = rng.uniform(np.pi * 0.6, np.pi * 1.4, 3000)     # the half facing the camera
    normals = np.stack([np.zeros_like(x), np.sin(phi), np.cos(phi)], axis=1)
    points = np.stack([x, radius_m * np.sin(phi), depth_m + radius_m * np.cos(phi)], axis=1)
    return scene, points, normals


def test_bounded_icp_does_not_slide_along_a_cylinder_and_never_worsens_the_rms():
    scene, gt, gtn = _cylinder_scene()
    rng = np.random.default_rng(1)
    # the estimate: noisy points on the surface, decoded 3 mm too far (a line off)
    est = gt + rng.normal(0.0, 0.002, gt.shape) + np.array([0.0, 0.0, 0.003])
    before = float(np.sqrt(np.mean(metrics.mesh_distances(scene, est) ** 2)))
    info = {}
    transform = metrics.icp_transform(est, gt, gtn, raycaster=scene, info=info)
    after_points = est @ transform[:3, :3].T + transform[:3, 3]
    after = float(np.sqrt(np.mean(metrics.mesh_distances(scene, after_points) ** 2)))
    assert after <= before
    shift, angle = metrics._motion(transform, est.mean(axis=0))
    assert shift <= metrics.ICP_MAX_TRANSLATION_M + 1e-9
    assert angle <= metrics.ICP_MAX_ROTATION_DEG + 1e-9
    assert info['stop'] in ('converged', 'bound', 'max_iterations')
    assert info['rms_end'] == pytest.approx(after, rel=1e-6)


def test_bounded_icp_recovers_a_small_offset_of_a_plane():
    rng = np.random.default_rng(2)
    mesh = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.01)
    mesh.translate((-0.2, -0.2, 1.0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    xy = rng.uniform(-0.15, 0.15, (2000, 2))
    gt = np.column_stack([xy, np.full(len(xy), 1.0)])
    gtn = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    est = gt + np.array([0.0, 0.0, 0.002])          # 2 mm too far
    transform = metrics.icp_transform(est, gt, gtn, raycaster=scene)
    assert transform[2, 3] == pytest.approx(-0.002, abs=2e-4)


def test_evaluate_reports_after_icp_no_worse_than_unaligned():
    scene, gt, gtn = _cylinder_scene()
    rng = np.random.default_rng(3)
    est = gt + rng.normal(0.0, 0.003, gt.shape)
    z = est[:, 2]
    # one "pixel" per point: ray (x/z, y/z), depth z; ground truth from the same rays
    shape = (1, len(gt))
    out = metrics.evaluate(z.reshape(shape), gt[:, 2].reshape(shape),
                           gt.reshape(shape + (3,)), gtn.reshape(shape + (3,)),
                           (est[:, 0] / z).reshape(shape), (est[:, 1] / z).reshape(shape),
                           np.ones(shape, bool), scene, thin_mask=np.zeros(shape, bool))
    assert out['rmse_cm'] <= out['rmse_unaligned_cm'] + 1e-9
    assert out['icp_shift_mm'] <= 1e3 * metrics.ICP_MAX_TRANSLATION_M + 1e-6
    assert out['icp_rotation_deg'] <= metrics.ICP_MAX_ROTATION_DEG + 1e-6
