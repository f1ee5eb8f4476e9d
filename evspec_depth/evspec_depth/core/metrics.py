"""Depth accuracy metrics against a scene's ground truth (numpy + Open3D, no ROS).

Conventions (also in the README):

- **evaluation pixels**: pixels whose ground-truth surface is the *object* (not the
  background wall) and that the method can see — lit by the projector (structured light)
  or visible from both cameras (stereo); the same metrics on every surface in view carry
  the suffix ``_full``;
- ``fill_rate``: evaluation pixels with a depth / evaluation pixels;
- ``rmse_cm``: RMS point-to-mesh distance of the estimated points after rigid ICP
  (Open3D, point-to-plane, to the ground-truth points of the evaluation pixels, 2 cm
  correspondence radius), **bounded** (:func:`icp_transform`): one iteration at a time,
  the total motion (about the points' centroid) at most ``ICP_MAX_TRANSLATION_M`` (5 mm)
  and ``ICP_MAX_ROTATION_DEG`` (1°), stopped when the point-to-mesh RMS stops falling;
  the reported transform is the iterate (identity included) with the lowest
  point-to-mesh RMS — so ``rmse_cm`` is
  never above ``rmse_unaligned_cm`` and ICP cannot slide along a thin structure's null
  space (a cylinder's axis); ``rmse_unaligned_cm``: the same without ICP;
  ``depth_rmse_cm``: RMS of the per-pixel depth error ``Z − Z_gt`` (no alignment);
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
ICP_MAX_TRANSLATION_M = 0.005
ICP_MAX_ROTATION_DEG = 1.0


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


def icp_transform(points, gt_points, gt_normals, radius_m=ICP_RADIUS_M, iterations=30,
                  raycaster=None, max_translation_m=ICP_MAX_TRANSLATION_M,
                  max_rotation_deg=ICP_MAX_ROTATION_DEG, info=None):
    """Rigid transform (4, 4) aligning ``points`` to the ground truth (bounded ICP).

    Point-to-plane ICP (Open3D), one iteration at a time from the identity. Motion is
    measured about the points' centroid: its displacement and the rotation angle. An
    iterate beyond ``max_translation_m`` [m] or ``max_rotation_deg`` [°] is cut back onto
    the bound (the same fraction of its rotation and translation) and ends the iteration;
    so does an iterate whose RMS distance does not fall by at least 0.1 %. The RMS is
    point-to-mesh with ``raycaster`` (the scene's RaycastingScene), else to the nearest
    ground-truth point. Returns the iterate with the lowest RMS, the identity included.
    ``info`` (dict, optional) receives ``iterations``, ``stop`` (``converged`` / ``bound``
    / ``max_iterations``) and the
    RMS [m] before (``rms_start``) and after (``rms_end``).
    """
    import open3d as o3d
    info = {} if info is None else info
    info.update(iterations=0, stop='too_few_points', rms_start=None, rms_end=None)
    if len(points) < 10 or len(gt_points) < 10:
        return np.eye(4)
    points = np.asarray(points, np.float64)
    reg = o3d.pipelines.registration
    source = _cloud(points)
    target = _cloud(gt_points, gt_normals)
    estimation = reg.TransformationEstimationPointToPlane()
    criteria = reg.ICPConvergenceCriteria(max_iteration=1)

    def rms_of(transform):
        moved = _apply(transform, points)
        d = mesh_distances(raycaster, moved) if raycaster is not None \
            else nearest_distances(moved, gt_points)
        return _rms(d)

    centroid = points.mean(axis=0)
    best = current = np.eye(4)
    best_rms = rms_of(best)
    info.update(rms_start=best_rms, stop='max_iterations')
    for i in range(int(iterations)):
        step = np.asarray(reg.registration_icp(source, target, radius_m, current,
                                               estimation, criteria).transformation)
        bounded = _within_bounds(step, centroid, max_translation_m, max_rotation_deg)
        if not bounded:
            step = _clamped_step(current, step, centroid, max_translation_m,
                                 max_rotation_deg)
        info['iterations'] = i + 1
        rms = rms_of(step)
        falling = rms < best_rms * (1.0 - 1e-3)
        if rms < best_rms:
            best, best_rms = step, rms
        if not bounded:
            info['stop'] = 'bound'
            break
        if not falling:
            info['stop'] = 'converged'
            break
        current = step
    info['rms_end'] = best_rms
    return best


def _motion(transform, centroid):
    """Return (displacement [m] of ``centroid``, rotation [°]) of a rigid transform."""
    moved = transform[:3, :3] @ centroid + transform[:3, 3]
    return float(np.linalg.norm(moved - centroid)), _rotation_deg(transform)


def _within_bounds(transform, centroid, max_translation_m, max_rotation_deg):
    shift, angle = _motion(transform, centroid)
    return shift <= max_translation_m and angle <= max_rotation_deg


def _clamped_step(current, step, centroid, max_translation_m, max_rotation_deg):
    """Return the transform part way from ``current`` to ``step`` that ends on the bound."""
    import cv2
    delta = step @ np.linalg.inv(current)
    rvec = cv2.Rodrigues(delta[:3, :3])[0].ravel()
    lo, hi = 0.0, 1.0
    for _ in range(20):                  # bisection on the fraction of the step
        mid = 0.5 * (lo + hi)
        part = np.eye(4)
        part[:3, :3] = cv2.Rodrigues(rvec * mid)[0]
        part[:3, 3] = delta[:3, 3] * mid
        if _within_bounds(part @ current, centroid, max_translation_m, max_rotation_deg):
            lo = mid
        else:
            hi = mid
    part = np.eye(4)
    part[:3, :3] = cv2.Rodrigues(rvec * lo)[0]
    part[:3, 3] = delta[:3, 3] * lo
    return part @ current


def _rotation_deg(transform):
    """Rotation angle [°] of a rigid transform (4, 4)."""
    cos = (np.trace(transform[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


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


def pixel_depth_errors(depth, gt_depth, eval_mask):
    """Per-pixel depth error against a ground-truth depth image (no alignment), in cm.

    ``depth``, ``gt_depth`` (H, W) [m] (NaN = none); ``eval_mask`` (H, W) bool: the pixels
    that should have depth. Returns ``{pixels, fill_rate, rmse_cm, median_abs_cm,
    within_1cm}`` (the errors over the filled ones; None where nothing is filled).
    """
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(eval_mask, bool) & np.isfinite(gt_depth)
    have = mask & np.isfinite(depth)
    n_eval = int(np.count_nonzero(mask))
    err = np.abs(depth[have] - np.asarray(gt_depth, np.float64)[have])
    out = {'pixels': int(err.size),
           'fill_rate': float(err.size / n_eval) if n_eval else None,
           'rmse_cm': None, 'median_abs_cm': None, 'within_1cm': None}
    if err.size:
        out.update(rmse_cm=_scale(_rms(err)), median_abs_cm=_scale(float(np.median(err))),
                   within_1cm=float(np.count_nonzero(err < 0.01) / err.size))
    return out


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
        icp = {}
        transform = icp_transform(est, gt, gtn, raycaster=raycaster, info=icp)
        aligned = _apply(transform, est)
        out['rmse_cm'] = _scale(_rms(mesh_distances(raycaster, aligned)))
        out['chamfer_cm'] = _scale(_chamfer(aligned, gt))
        out['icp_translation_mm'] = float(1e3 * np.linalg.norm(transform[:3, 3]))
        out['icp_rotation_deg'] = _rotation_deg(transform)
        out['icp_shift_mm'] = 1e3 * _motion(transform, est.mean(axis=0))[0]
        out['icp_iterations'] = int(icp['iterations'])
        out['icp_stop'] = icp['stop']
    else:
        out['rmse_cm'] = out['rmse_unaligned_cm']
        out['chamfer_cm'] = out['chamfer_unaligned_cm']
        out['icp_translation_mm'] = 0.0
        out['icp_rotation_deg'] = 0.0
        out['icp_shift_mm'] = 0.0
        out['icp_iterations'] = 0
        out['icp_stop'] = 'off'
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
