"""Latency (time-map) calibration from scans of a plane at a known distance.

Event latency grows as light drops: ``latency(I) = a + Σ_i c_i I^-(i+1)`` with ``I`` the
photocurrent relative to the 99 % panel at 1 m, normal incidence, full band power (the
calibration's ``scan.time_map``). With a plane of known pose and reflectance in view,
every lit pixel gives one sample of that law:

- its surface point (camera ray ∩ plane) → projector ``(line, sample)`` → the time the
  beam passes it, ``scan_time_us`` (no latency);
- ``I = power · reflectance · cosθ / d²`` from the same point (θ: incidence angle from the
  projector, ``d``: distance to the projector centre);
- its measured time minus the beam time = its latency.

Scans at several distances / projector powers spread ``1/I``; the law is fitted by linear
least squares on the median latency of bins of ``1/I`` (robust to jitter and stray
events). ``fit_line_offsets`` also fits the per-line start offsets
(``line_time_offsets_us``) as the median residual of each line. :func:`apply_time_map`
returns the calibration with the fitted time map, ready for ``save_calibration``.
"""

from dataclasses import dataclass, field, replace

import numpy as np

from evspec_driver.core import calibration as cal

from .geometry import build_geometry


class CalibrationFitError(ValueError):
    """Too few usable samples, or inconsistent inputs, for a latency fit."""


@dataclass
class PlaneScan:
    """One scan of a known plane: its time map and the plane.

    ``time_us`` (H, W) float32 [µs since the frame origin] (NaN = no event); the plane is
    ``normal · X = offset_m`` in the camera frame (a frontal plane at ``Z = D`` is
    ``normal = (0, 0, 1)``, ``offset_m = D``); ``reflectance``: relative to the 99 % panel
    (1.0 for the panel itself); ``power``: projector power 0–1.
    """

    time_us: np.ndarray
    offset_m: float
    normal: tuple = (0.0, 0.0, 1.0)
    reflectance: float = 1.0
    power: float = 1.0


@dataclass
class LatencySamples:
    """Per-pixel samples: ``inverse_current`` (1/I), ``latency_us``, ``line`` (integer)."""

    inverse_current: np.ndarray
    latency_us: np.ndarray
    line: np.ndarray


@dataclass
class TimeMapFit:
    """Result of :func:`fit_time_map`.

    ``time_map``: the fitted :class:`calibration.TimeMap`; ``rmse_us``: RMS of the binned
    medians about the law; ``residual_mad_us``: robust spread of all samples about it;
    ``samples``: pixels used; ``bins``: ``(inverse_current, median latency, count)``.
    """

    time_map: cal.TimeMap
    rmse_us: float
    residual_mad_us: float
    samples: int
    bins: tuple = field(default=(), repr=False)

    def as_dict(self):
        tm = self.time_map
        return {'latency_offset_us': tm.latency_offset_us,
                'latency_coeffs': list(tm.latency_coeffs),
                'line_time_offsets': len(tm.line_time_offsets_us),
                'rmse_us': self.rmse_us, 'residual_mad_us': self.residual_mad_us,
                'samples': self.samples}


def plane_samples(calib, scan, max_latency_us=400.0):
    """:class:`LatencySamples` of one :class:`PlaneScan` (pixels lit by the plane)."""
    calib = cal.load_calibration(calib)
    g = build_geometry(calib)
    n = np.asarray(scan.normal, np.float64)
    n = n / np.linalg.norm(n)
    rays = np.stack([g.ray_x, g.ray_y, np.ones_like(g.ray_x)], axis=-1).astype(np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        z = scan.offset_m / (rays @ n)
    points = rays * z[..., None]
    line, sample = cal.project_to_projector(calib, points)
    inside = cal.projector_frame_contains(calib, line, sample) & (z > 0)
    beam = cal.scan_time_us(calib.scan, line, sample)
    to_proj = calib.extrinsics.T - points
    dist = np.linalg.norm(to_proj, axis=-1)
    cos = np.abs(to_proj @ n) / np.where(dist > 0, dist, np.inf)
    current = scan.power * scan.reflectance * cos / dist ** 2
    t = np.asarray(scan.time_us, np.float64)
    latency = t - beam
    ok = inside & np.isfinite(latency) & (current > 0) & (latency > -5.0) & \
        (latency < max_latency_us)
    return LatencySamples(1.0 / current[ok], latency[ok], np.rint(line[ok]).astype(np.int64))


def fit_time_map(samples, order=1, bins=40, fit_line_offsets=False, lines=None,
                 min_bin_count=30):
    """Fit the latency law to :class:`LatencySamples` (one or a list) → :class:`TimeMapFit`.

    ``order``: number of coefficients ``c_i`` (1: ``a + c/I``). Bins are equal-count bins
    of ``1/I``; each contributes its median latency, weighted by its count.
    """
    if isinstance(samples, LatencySamples):
        samples = [samples]
    x = np.concatenate([s.inverse_current for s in samples])
    y = np.concatenate([s.latency_us for s in samples])
    line = np.concatenate([s.line for s in samples])
    if x.size < max(order + 1, 1) * min_bin_count:
        raise CalibrationFitError(f'{x.size} latency samples: too few for a fit of order '
                                  f'{order} (need >= {(order + 1) * min_bin_count})')
    edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    which = np.clip(np.searchsorted(edges, x, side='right') - 1, 0, edges.size - 2)
    bx, by, bc = [], [], []
    for b in range(edges.size - 1):
        sel = which == b
        if np.count_nonzero(sel) >= min_bin_count:
            bx.append(float(np.median(x[sel])))
            by.append(float(np.median(y[sel])))
            bc.append(int(np.count_nonzero(sel)))
    if len(bx) < order + 1:
        raise CalibrationFitError(f'only {len(bx)} populated bins of 1/I; scan more '
                                  'distances or projector powers')
    bx, by, bc = np.array(bx), np.array(by), np.array(bc, np.float64)
    design = np.stack([bx ** i for i in range(order + 1)], axis=1)
    w = np.sqrt(bc)
    coef, *_ = np.linalg.lstsq(design * w[:, None], by * w, rcond=None)
    offset, coeffs = float(coef[0]), tuple(float(c) for c in coef[1:])
    law = cal.TimeMap(offset, coeffs)
    predicted = cal.latency_us(law, 1.0 / x)
    residual = y - predicted
    line_offsets = ()
    if fit_line_offsets:
        if lines is None:
            raise CalibrationFitError('fit_line_offsets needs the number of lines')
        per_line = np.zeros(int(lines))
        for k in np.unique(line):
            sel = line == k
            if 0 <= k < lines and np.count_nonzero(sel) >= min_bin_count:
                per_line[k] = np.median(residual[sel])
        line_offsets = tuple(float(v) for v in per_line)
        law = cal.TimeMap(offset, coeffs, line_offsets)
    rmse = float(np.sqrt(np.average((by - design @ coef) ** 2, weights=bc)))
    mad = float(1.4826 * np.median(np.abs(residual - np.median(residual))))
    return TimeMapFit(law, rmse, mad, int(x.size), (bx, by, bc))


def apply_time_map(calib, time_map):
    """Return ``calib`` with ``scan.time_map`` replaced (for ``save_calibration``)."""
    calib = cal.load_calibration(calib)
    return replace(calib, scan=replace(calib.scan, time_map=time_map))


def simulate_plane_scans(calib, distances_m=(0.5, 0.8, 1.2), powers=(1.0, 0.3, 0.1),
                         frames=1, seed=0, material='reference_99', roi=None,
                         ambient_lux=None, true_law=None):
    """Scan a plane with the virtual rig at every (distance, power) → list of PlaneScan.

    The rig simulates the latency law ``true_law`` (``(offset_us, (c1, ...))``; None: the
    calibration's own time map) — the truth the fit must recover. ``material`` must be a
    registered material; its relative reflectance under the projector's bands is taken
    from the render.
    """
    from dataclasses import replace as dc_replace

    from evspec_driver.core import pixel
    from evspec_driver.core.projector import ProjectorState
    from evspec_driver.core.scenes import make_scene
    from evspec_driver.core.virtual_rig import VirtualRig
    from .time_map import build_time_map
    calib = cal.load_calibration(calib)
    g = build_geometry(calib)
    params = pixel.DEFAULT_PARAMS
    if true_law is not None:
        params = dc_replace(params, latency_offset_us=float(true_law[0]),
                            latency_coeffs=tuple(float(c) for c in true_law[1]))
    out = []
    for d in distances_m:
        scene = make_scene('plane', distance_m=float(d), material=material)
        render = scene.render(calib)
        rel = render.response / np.where(render.reference_response > 0,
                                         render.reference_response, np.inf)
        powers_b = np.array([b.power for b in calib.bands])
        reflectance = float(np.median((rel.reshape(-1, rel.shape[-1]) @ powers_b)
                                      [render.lit.reshape(-1)]) / powers_b.sum())
        for p in powers:
            rig = VirtualRig(scene, calib, seed=seed, encode=False, roi=roi,
                             ambient_lux=ambient_lux, pixel_params=params,
                             projector=ProjectorState('SCAN', power=float(p)))
            for _ in range(int(frames)):
                frame = rig.frame()
                origin = int(frame.triggers['t'][0]) if frame.triggers.size \
                    else frame.t_start_us
                tm = build_time_map(frame.events, origin, g.frame_period_us, g.width,
                                    g.height, 'first')
                out.append(PlaneScan(tm.time_us, float(d), (0.0, 0.0, 1.0), reflectance,
                                     float(p)))
    return out


def recording_plane_scans(calib, path, distance_m, power=1.0, reflectance=1.0, max_scans=20,
                          normal=(0.0, 0.0, 1.0)):
    """Return the PlaneScans of a recording (RAW / DAT / bag) of a known plane.

    The plane is ``normal · X = distance_m`` in the camera frame.
    """
    from .recordings import iter_recording
    from .stream import DepthStream
    calib = cal.load_calibration(calib)
    stream = DepthStream(calib)
    out = []
    for chunk in iter_recording(path, calib.camera.width, calib.camera.height):
        for t_us, mode, p in chunk.states:
            stream.timeline.add(t_us, mode, p)
        scans, _ = stream.push(chunk.events, chunk.triggers)
        for scan in scans:
            if scan.event_count and len(out) < max_scans:
                tm = stream.estimator.time_map(scan.events, scan.origin_us)
                out.append(PlaneScan(tm.time_us, float(distance_m), tuple(normal),
                                     float(reflectance), float(power)))
        if len(out) >= max_scans:
            break
    if not out:
        raise CalibrationFitError(f'{path}: no scan with events (triggers missing?)')
    return out
