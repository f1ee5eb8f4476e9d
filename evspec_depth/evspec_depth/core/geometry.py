"""Per-rig lookup tables for depth from a laser raster scan (pure numpy, no ROS).

Everything the per-scan pipeline needs that depends only on the calibration is computed
once here (:class:`ScanGeometry`):

- ``ray_x``, ``ray_y`` (H, W) float32: undistorted camera rays scaled to ``z = 1``, so a
  point at depth ``Z`` [m] is ``Z · (ray_x, ray_y, 1)`` in the camera optical frame;
- ``phase_even_us`` / ``phase_odd_us`` (H, W) float32 [µs]: the time after the start of an
  even / odd projector line at which the beam passes the pixel's epipolar sample. With the
  baseline along the projector's slow axis the epipolar curve of a camera pixel runs across
  lines at an almost constant sample, so one table per parity at a nominal depth is exact
  to ≈ 0.1 µs over 0.3–3 m (the rest is absorbed by the latency field);
- ``line_start_us`` (lines,) float64: start of every line after the frame trigger
  (``scan_start_us + k · line_period_us + line_time_offsets_us[k]``);
- ``plane_normal`` / ``plane_offset``: the light planes ``n · X = d`` (camera frame) of the
  fractional lines ``0, 1/S, 2/S, …`` (``S = plane_table_steps``), interpolated linearly
  (used when the projector has lens distortion: its "planes" are then least-squares
  planes of a cone);
- without projector distortion the light plane of fractional line ``ℓ`` is exactly
  ``n = −R[:, j] + b R[:, 2]``, ``d = n · T`` with ``b = (ℓ − c)/f`` (``j``, ``c``, ``f``
  of the slow axis), so depth has the closed form ``Z = (α + β b) / (A + B b)`` with
  per-pixel ``A = −R[:, j] · r``, ``B = R[:, 2] · r`` (``ray_a``, ``ray_b``) and
  ``α = −R[:, j] · T``, ``β = R[:, 2] · T`` — two multiply-adds and a division per pixel;
- ``ray_norm2`` = ``|r|²`` and ``ray_dot_centre`` = ``r · T`` (H, W) float32, so the squared
  distance of a pixel's point to the projector centre is ``Z² |r|² − 2 Z r·T + |T|²``.

:func:`depth_from_line` triangulates a camera ray with the light plane of a fractional
line: ``Z = d(ℓ) / (n(ℓ) · (x, y, 1))`` — depth along the camera's optical axis in the
(unrectified) camera optical frame [m].
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from evspec_driver.core import calibration as cal

__all__ = ['ScanGeometry', 'GeometryError', 'build_geometry', 'depth_from_line',
           'line_from_depth', 'NOMINAL_DEPTH_M']

NOMINAL_DEPTH_M = 1.0
"""Depth [m] at which the epipolar sample of every pixel is evaluated for the phase tables."""


class GeometryError(ValueError):
    """A calibration that the depth pipeline cannot use (no scan, unknown slow axis...)."""


@dataclass(frozen=True)
class ScanGeometry:
    """Calibration-derived tables of the depth pipeline (see the module docstring)."""

    width: int
    height: int
    lines: int
    line_period_us: float
    scan_start_us: float
    active_scan_us: float
    frame_period_us: float
    ray_x: np.ndarray
    ray_y: np.ndarray
    phase_even_us: np.ndarray
    phase_odd_us: np.ndarray
    line_start_us: np.ndarray
    plane_table_steps: int
    plane_normal: np.ndarray
    plane_offset: np.ndarray
    bidirectional: bool
    analytic: bool
    line_centre: float
    line_focal: float
    coef_alpha: float
    coef_beta: float
    ray_a: np.ndarray
    ray_b: np.ndarray
    ray_norm2: np.ndarray
    ray_dot_centre: np.ndarray
    centre: np.ndarray
    centre_norm2: float

    @property
    def shape(self):
        return (self.height, self.width)

    @cached_property
    def uniform_starts(self):
        """Tell whether line ``k`` starts at ``scan_start_us + k · line_period_us`` (±1e-6 µs).

        The fast kernels need it; computed once per geometry (an ``allclose`` over the
        line table per call cost ≈ 0.1 ms a scan).
        """
        nominal = self.scan_start_us + np.arange(self.lines) * self.line_period_us
        return bool(np.allclose(self.line_start_us, nominal, atol=1e-6))


def build_geometry(calib, plane_table_steps=16, nominal_depth_m=NOMINAL_DEPTH_M):
    """Build the :class:`ScanGeometry` of a :class:`~calibration.Calibration`.

    ``plane_table_steps``: light planes per line in the interpolation table (16 → the
    interpolation error is < 1e-7 m at 1 m). Raises :class:`GeometryError` for a rig without
    a usable scan model.
    """
    scan = calib.scan
    if scan.lines < 2 or scan.line_period_us <= 0:
        raise GeometryError(f"calibration '{calib.name}': scan needs >= 2 lines and a positive "
                            'active_scan_us')
    if 'SCAN' not in calib.projector_modes:
        raise GeometryError(f"calibration '{calib.name}' has no SCAN projector mode: depth "
                            'needs a raster scan')
    cam = calib.camera
    rays = cal.pixel_rays(cam)
    rz = rays[..., 2]
    ray_x = (rays[..., 0] / rz).astype(np.float32)
    ray_y = (rays[..., 1] / rz).astype(np.float32)
    points = np.stack([ray_x, ray_y, np.ones_like(ray_x)], axis=-1) * float(nominal_depth_m)
    _, sample = cal.project_to_projector(calib, points)
    sample = np.clip(np.nan_to_num(sample, nan=0.5 * scan.samples_per_line),
                     -0.5, scan.samples_per_line - 0.5)
    starts = np.asarray(cal.line_start_time_us(scan, np.arange(scan.lines)), np.float64)
    phase_even = cal.scan_time_us(scan, np.zeros_like(sample), sample) - starts[0]
    phase_odd = cal.scan_time_us(scan, np.ones_like(sample), sample) - starts[1]
    steps = int(plane_table_steps)
    grid = np.arange(0, (scan.lines - 1) * steps + 1) / steps
    normal, offset = cal.light_plane(calib, grid)
    proj = calib.projector
    R, T = calib.extrinsics.R, calib.extrinsics.T
    if scan.slow_axis == 'y':
        j, centre_px, focal = 1, proj.cy, proj.fy
    else:
        j, centre_px, focal = 0, proj.cx, proj.fx
    rays1 = np.stack([ray_x, ray_y, np.ones_like(ray_x)], axis=-1).astype(np.float64)
    ray_a = (rays1 @ -R[:, j]).astype(np.float32)
    ray_b = (rays1 @ R[:, 2]).astype(np.float32)
    ray_norm2 = np.sum(rays1 * rays1, axis=-1).astype(np.float32)
    ray_dot_centre = (rays1 @ T).astype(np.float32)
    for array in (ray_x, ray_y, ray_a, ray_b, ray_norm2, ray_dot_centre):
        array.setflags(write=False)
    return ScanGeometry(
        width=int(cam.width), height=int(cam.height), lines=int(scan.lines),
        line_period_us=float(scan.line_period_us), scan_start_us=float(scan.scan_start_us),
        active_scan_us=float(scan.active_scan_us), frame_period_us=float(scan.frame_period_us),
        ray_x=ray_x, ray_y=ray_y,
        phase_even_us=phase_even.astype(np.float32), phase_odd_us=phase_odd.astype(np.float32),
        line_start_us=starts, plane_table_steps=steps,
        plane_normal=np.ascontiguousarray(normal, np.float64),
        plane_offset=np.ascontiguousarray(offset, np.float64),
        bidirectional=bool(scan.bidirectional), analytic=not proj.has_distortion,
        line_centre=float(centre_px), line_focal=float(focal),
        coef_alpha=float(-R[:, j] @ T), coef_beta=float(R[:, 2] @ T),
        ray_a=ray_a, ray_b=ray_b, ray_norm2=ray_norm2, ray_dot_centre=ray_dot_centre,
        centre=np.asarray(T, np.float64), centre_norm2=float(T @ T))


def _plane_at(geometry, line):
    """Interpolated light plane ``(n (..., 3), d (...))`` of fractional ``line`` (array)."""
    s = geometry.plane_table_steps
    pos = np.clip(np.asarray(line, np.float64) * s, 0, geometry.plane_offset.size - 1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), geometry.plane_offset.size - 2)
    w = (pos - i0)[..., None]
    n = geometry.plane_normal[i0] * (1 - w) + geometry.plane_normal[i0 + 1] * w
    d = geometry.plane_offset[i0] * (1 - w[..., 0]) + geometry.plane_offset[i0 + 1] * w[..., 0]
    return n, d


def depth_from_line(geometry, line, rows=None, cols=None):
    """Depth Z [m] of camera pixels lit by fractional projector ``line``.

    ``line``: (H, W) float array (NaN = none) when ``rows``/``cols`` are None, else an array
    of lines for the pixels ``(rows, cols)``. Returns float32 of the same shape, NaN where the
    line is NaN or outside ``[0, lines - 1]`` or the ray is parallel to the plane.
    """
    line = np.asarray(line, np.float64)
    g = geometry
    sel = (slice(None),) if rows is None else (rows, cols)
    finite = np.isfinite(line) & (line >= 0) & (line <= g.lines - 1)
    safe = np.where(finite, line, 0.0)
    with np.errstate(divide='ignore', invalid='ignore'):
        if g.analytic:
            b = (safe - g.line_centre) / g.line_focal
            z = (g.coef_alpha + g.coef_beta * b) / (g.ray_a[sel] + g.ray_b[sel] * b)
        else:
            n, d = _plane_at(g, safe)
            z = d / (n[..., 0] * g.ray_x[sel] + n[..., 1] * g.ray_y[sel] + n[..., 2])
    return np.where(finite & (z > 0), z, np.nan).astype(np.float32)


def line_from_depth(calib, depth):
    """Fractional projector line lighting each camera pixel at ``depth`` (H, W) [m].

    The inverse of :func:`depth_from_line` through the calibration (NaN where depth is NaN);
    used by the calibration fit and by tests.
    """
    geometry_rays = cal.pixel_rays(calib.camera)
    rays = geometry_rays / geometry_rays[..., 2:3]
    points = rays * np.asarray(depth, np.float64)[..., None]
    line, _ = cal.project_to_projector(calib, points)
    return line
