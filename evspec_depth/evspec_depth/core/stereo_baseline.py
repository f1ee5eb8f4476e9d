"""Passive-stereo baseline: a rendered, rectified grey stereo pair and OpenCV StereoSGBM.

The pair has the rig's baseline length (``|T|`` of the calibration, 10 cm on the
portable rig) laid horizontally, as SGBM needs: the left camera is the event camera's
intrinsics as an ideal pinhole at the camera origin (same optical frame, no distortion),
the right one the same pinhole ``baseline`` to the right. Both views are ray cast in the
scene with Open3D (:meth:`Scene.cast`).

Shading (:func:`shade`): albedo (mean band reflectance of the material under the rig's
bands) × a seeded solid value-noise texture on the 3-D surface point (identical in both
views; 4 mm cells, 3 octaves, 0.55–1.45) × Lambert from a light at the projector's
position (0.25 ambient + 0.75 cosθ), auto-exposed to a mean grey of 110, then Gaussian
sensor noise ``σ = 1 + 30 / sqrt(ambient_lux)`` grey levels (dim light → more gain, more
noise) and 8-bit rounding.

:data:`SGBM_PARAMS` are tuned for thin structures (small block, 8-path HH mode, no
speckle filter that would erase wires); they are listed in the README.
"""

from dataclasses import dataclass

import numpy as np

SGBM_PARAMS = {
    'minDisparity': 0, 'numDisparities': 192, 'blockSize': 3, 'P1': 8 * 3 * 3,
    'P2': 32 * 3 * 3, 'disp12MaxDiff': 1, 'uniquenessRatio': 5, 'speckleWindowSize': 0,
    'speckleRange': 1, 'preFilterCap': 31, 'mode': 'MODE_HH',
}
TEXTURE_CELL_M = 0.004
MEAN_GREY = 110.0


@dataclass
class StereoView:
    """One ray-cast pinhole view.

    Depth (H, W) [m] (NaN = none), points / normals (H, W, 3) [m] in the *left* camera
    frame, material ids (H, W).
    """

    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    material: np.ndarray


@dataclass
class StereoResult:
    """SGBM depth (H, W) [m] of the left view, its ground truth and the rendered pair."""

    depth: np.ndarray
    left: StereoView
    right: StereoView
    left_image: np.ndarray
    right_image: np.ndarray
    visible_both: np.ndarray
    ray_x: np.ndarray
    ray_y: np.ndarray
    baseline_m: float
    focal_px: float
    ms: float


def pinhole_rays(camera):
    """Rays at z = 1 of the camera's ideal pinhole (no distortion): (ray_x, ray_y) (H, W)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    return ((u - camera.cx) / camera.fx).astype(np.float32), \
        ((v - camera.cy) / camera.fy).astype(np.float32)


def render_view(scene, camera, origin_m):
    """Ray cast a pinhole view at ``origin_m`` (camera frame, axes of the camera)."""
    rx, ry = pinhole_rays(camera)
    dirs = np.stack([rx, ry, np.ones_like(rx)], axis=-1).astype(np.float64)
    norm = np.linalg.norm(dirs, axis=-1, keepdims=True)
    unit = (dirs / norm).astype(np.float32)
    origin = np.asarray(origin_m, np.float32)
    t, prim, _, normal = scene.cast(origin, unit)
    hit = prim >= 0
    points = origin + unit * np.where(hit, t, np.nan)[..., None]
    depth = np.where(hit, points[..., 2] - origin[2], np.nan).astype(np.float32)
    material = np.where(hit, scene.mesh.triangle_material[np.maximum(prim, 0)], 0)
    normal = np.where(hit[..., None], normal, np.nan)
    facing = np.sum(normal * unit, axis=-1) > 0          # face normals towards the camera
    normal = np.where(facing[..., None], -normal, normal)
    return StereoView(depth, points.astype(np.float32), normal.astype(np.float32),
                      material.astype(np.uint16))


def _value_noise(points, cell_m, seed):
    """Seeded trilinear value noise in [0, 1] at 3-D points (..., 3)."""
    p = np.nan_to_num(np.asarray(points, np.float64)) / cell_m
    base = np.floor(p).astype(np.int64)
    frac = p - base
    frac = frac * frac * (3 - 2 * frac)
    out = np.zeros(p.shape[:-1])
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corner = base + np.array([dx, dy, dz])
                h = (corner[..., 0] * 73856093) ^ (corner[..., 1] * 19349663) ^ \
                    (corner[..., 2] * 83492791) ^ (seed * 2654435761)
                h = (h ^ (h >> 13)) * 1274126177
                value = ((h ^ (h >> 16)) & 0xFFFF) / 65535.0
                w = (frac[..., 0] if dx else 1 - frac[..., 0]) * \
                    (frac[..., 1] if dy else 1 - frac[..., 1]) * \
                    (frac[..., 2] if dz else 1 - frac[..., 2])
                out += w * value
    return out


def shade(view, calib, light_m, ambient_lux, seed, rng):
    """Grey image (H, W) uint8 of a view (see the module docstring)."""
    from evspec_driver.core import spectra
    table = spectra.material_band_table(calib.bands, 'reflectance')
    albedo = table[view.material].mean(axis=-1)
    texture = np.zeros(view.depth.shape)
    for octave, weight in ((1, 0.55), (2, 0.3), (4, 0.15)):
        texture += weight * _value_noise(view.points, TEXTURE_CELL_M / octave, seed + octave)
    texture = 0.55 + 0.9 * texture
    to_light = np.asarray(light_m, np.float64) - view.points
    to_light /= np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.clip(np.sum(view.normals * to_light, axis=-1), 0, 1)
    radiance = np.where(np.isfinite(view.depth), albedo * texture * (0.25 + 0.75 * lambert),
                        0.0)
    valid = np.isfinite(view.depth)
    scale = MEAN_GREY / max(float(np.mean(radiance[valid])) if valid.any() else 1.0, 1e-6)
    sigma = 1.0 + 30.0 / np.sqrt(max(float(ambient_lux), 1e-3))
    image = radiance * scale + rng.normal(0.0, sigma, radiance.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def visible_from_right(left, right, camera, baseline_m, tolerance_m=0.003):
    """Left pixels whose surface point the right camera sees (not occluded, in view)."""
    p = left.points.astype(np.float64)
    x = p[..., 0] - baseline_m
    with np.errstate(invalid='ignore', divide='ignore'):
        u = camera.fx * x / p[..., 2] + camera.cx
        v = camera.fy * p[..., 1] / p[..., 2] + camera.cy
    inside = np.isfinite(u) & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & \
        (v <= camera.height - 1)
    ui = np.clip(np.rint(np.nan_to_num(u)), 0, camera.width - 1).astype(np.int64)
    vi = np.clip(np.rint(np.nan_to_num(v)), 0, camera.height - 1).astype(np.int64)
    seen = right.depth[vi, ui]
    return inside & np.isfinite(left.depth) & (np.abs(seen - p[..., 2]) < tolerance_m
                                               + 0.01 * p[..., 2])


def sgbm_depth(left_image, right_image, focal_px, baseline_m, params=None):
    """Depth (H, W) float32 [m] of the left image from OpenCV StereoSGBM (NaN = none)."""
    import cv2
    p = dict(SGBM_PARAMS if params is None else params)
    mode = getattr(cv2, f'STEREO_SGBM_{p.pop("mode")}')
    matcher = cv2.StereoSGBM_create(mode=mode, **p)
    disparity = matcher.compute(left_image, right_image).astype(np.float32) / 16.0
    with np.errstate(divide='ignore'):
        depth = np.where(disparity > 0.5, focal_px * baseline_m / disparity, np.nan)
    return depth.astype(np.float32)


def stereo_baseline(scene, calib, ambient_lux=300.0, seed=0, params=None):
    """Render the pair, run SGBM → :class:`StereoResult`."""
    import time
    t0 = time.perf_counter()
    cam = calib.camera
    baseline = float(np.linalg.norm(calib.extrinsics.T))
    left = render_view(scene, cam, (0.0, 0.0, 0.0))
    right_cam_view = render_view(scene, cam, (baseline, 0.0, 0.0))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    light = calib.extrinsics.T
    left_image = shade(left, calib, light, ambient_lux, seed, rng)
    right_image = shade(right_cam_view, calib, light, ambient_lux, seed, rng)
    depth = sgbm_depth(left_image, right_image, cam.fx, baseline, params)
    visible = visible_from_right(left, right_cam_view, cam, baseline)
    rx, ry = pinhole_rays(cam)
    return StereoResult(depth, left, right_cam_view, left_image, right_image, visible, rx, ry,
                        baseline, float(cam.fx), 1e3 * (time.perf_counter() - t0))
