"""Depth accuracy metrics against a scene's ground truth (numpy + Open3D, no ROS).

Conventions (also in the README):

- **evaluation pixels**: pixels whose ground-truth surface is the *object* (not the
  background wall) and that the method can see — lit by the projector (structured light)
  or visible from both cameras (stereo); the same metrics on every surface in view carry
  the suffix ``_full``;
- ``fill_rate``: evaluation pixels with a depth / evaluation pixels;
- ``rmse_cm``: RMS point-to-mesh distance of the estimated points after rigid ICP
  (Open3D, point-to-plane, to the ground-truth points of the evaluation pixels, 2 cm
  correspondence radius); ``rmse_unaligned_cm``: the same without ICP; ``depth_rmse_cm``:
  RMS of the per-pixel depth error ``Z − Z_gt`` (no alignment);
- ``chamfer_cm``: the **mean of the two directed mean nearest-neighbour distances**
  (estimate → ground-truth points, ground-truth points → estimate) after ICP;
  ``chamfer_unaligned_cm`` without;
- ``wire_completeness``: thin-structure pixels (evaluation pixels that a 5 × 5
  morphological opening of the object mask removes: wires, twigs, silhouettes) with a
  depth error below 1 cm, over all thin-structure pixels (None without any).
"""

import numpy as np

THIN_KERNEL_PX = 5
COMPLETENESS_TOLERANCE_M = 0.01
ICP_RADIUS_M = 0.02


def thin_structure_mask(object_mask, kernel_px=THIN_KERNEL_PX):
    """Object pixels removed by a ``kernel_px`` square opening (structures thinner than it)."""
    import cv2
    mask = np.asarray(object_mask, np.uint8)
    kernel = np.ones((kernel_px, kernel_px), np.uint8)
    opened = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    return (mask > 0) & (opened == 0)


def _cloud(points, normals=None):
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc


def icp_transform(points, gt_points, gt_normals, radius_m=ICP_RADIUS_M, iterations=30):
    """Rigid transform (4, 4) aligning ``points`` to the ground truth (point-to-plane ICP)."""
    import open3d as o3d
    if len(points) < 10 or len(gt_points) < 10:
        return np.eye(4)
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        _cloud(points), _cloud(gt_points, gt_normals), radius_m, np.eye(4),
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=iterations))
    return np.asarray(result.transformation)


def nearest_distances(source, target):
    """Distance [m] from every ``source`` point to its nearest ``target`` point."""
    if not len(source):
        return np.zeros(0)
    if not len(target):
        return np.full(len(source), np.inf)
    return np.asarray(_cloud(source).compute_point_cloud_distance(_cloud(target)))


def mesh_distances(raycaster, points):
    """Unsigned distance [m] of points (N, 3) to the scene mesh (Open3D RaycastingScene)."""
    import open3d as o3d
    if not len(points):
        return np.zeros(0)
    query = o3d.core.Tensor(np.asarray(points, np.float32))
    return raycaster.compute_distance(query).numpy().astype(np.float64)


def _apply(transform, points):
    return points @ transform[:3, :3].T + transform[:3, 3]


def _rms(values):
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else None


def evaluate(depth, gt_depth, gt_points, gt_normals, ray_x, ray_y, eval_mask, raycaster,
             thin_mask=None, align=True):
    """Metrics (dict, lengths in cm) of a depth image on the evaluation pixels.

    ``depth``, ``gt_depth`` (H, W) [m] (NaN = none); ``gt_points`` / ``gt_normals``
    (H, W, 3) of the ground truth; ``ray_x`` / ``ray_y`` (H, W) the rays of the depth
    image's camera at z = 1; ``eval_mask`` (H, W) bool; ``raycaster``: the scene's
    RaycastingScene; ``thin_mask``: thin-structure pixels (default: from ``eval_mask``).
    """
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(eval_mask, bool) & np.isfinite(gt_depth)
    have = mask & np.isfinite(depth)
    n_eval = int(np.count_nonzero(mask))
    out = {'pixels': n_eval, 'fill_rate': (np.count_nonzero(have) / n_eval) if n_eval else None}
    z = depth[have]
    est = np.stack([z * ray_x[have], z * ray_y[have], z], axis=1)
    gt = np.asarray(gt_points, np.float64)[mask]
    gtn = np.asarray(gt_normals, np.float64)[mask]
    out['depth_rmse_cm'] = _scale(_rms(depth[have] - gt_depth[have]))
    out['rmse_unaligned_cm'] = _scale(_rms(mesh_distances(raycaster, est)))
    chamfer_raw = _chamfer(est, gt)
    out['chamfer_unaligned_cm'] = _scale(chamfer_raw)
    if align and len(est) >= 10:
        transform = icp_transform(est, gt, gtn)
        aligned = _apply(transform, est)
        out['rmse_cm'] = _scale(_rms(mesh_distances(raycaster, aligned)))
        out['chamfer_cm'] = _scale(_chamfer(aligned, gt))
        out['icp_translation_mm'] = float(1e3 * np.linalg.norm(transform[:3, 3]))
    else:
        out['rmse_cm'] = out['rmse_unaligned_cm']
        out['chamfer_cm'] = out['chamfer_unaligned_cm']
        out['icp_translation_mm'] = 0.0
    thin = thin_structure_mask(mask) if thin_mask is None else (thin_mask & mask)
    n_thin = int(np.count_nonzero(thin))
    if n_thin:
        err = np.abs(depth[thin] - gt_depth[thin])
        good = np.isfinite(err) & (err < COMPLETENESS_TOLERANCE_M)
        out['wire_completeness'] = float(np.count_nonzero(good) / n_thin)
    else:
        out['wire_completeness'] = None
    out['thin_pixels'] = n_thin
    return out


def _chamfer(est, gt):
    if not len(est) or not len(gt):
        return None
    return 0.5 * (float(np.mean(nearest_distances(est, gt)))
                  + float(np.mean(nearest_distances(gt, est))))


def _scale(metres):
    return None if metres is None else 100.0 * metres
