"""Scenes of the virtual rig and their per-pixel ground truth (DESIGN §5).

A :class:`Scene` is one static triangle mesh (metres, in the **camera optical frame** at the
identity pose: x right, y down, z forward) with a material id and a label per triangle. It is
ray cast with Open3D's ``o3d.t.geometry.RaycastingScene`` from the camera and from the
projector; :func:`render_scene` (or :meth:`Scene.render`) returns a :class:`SceneRender`:
per camera pixel depth, surface normal, material, label, band reflectance and response, and
— for pixels the projector lights — the projector's fractional (line, sample), the
incidence cosine and the distance to the projector.

Shadows: a camera pixel's surface point ``P`` is *lit* only if (a) the projector ray towards
``P`` hits the scene first at ``P`` (within ``shadow_tolerance_m``), (b) the surface faces
the projector on the side the camera sees (``n · (C_proj − P) > 0``; a thin leaf lit from
behind is not lit on the camera side), and (c) ``P`` projects inside the projector frame.

Rendering is cached per scene: a static scene is ray cast once per (calibration, pose,
bands) and the (read-only) arrays are reused for every frame.

Scenes (:data:`SCENE_NAMES`, :func:`make_scene`): the paper's lab set — ``plane``,
``branch``, ``statue``, ``wire_globe``, ``wire_lamp``, ``color_chart``, ``material_panels``
— each at a configurable distance (designed for 0.3–1.5 m) in front of an optional
background wall, and the seeded forest canopy ``canopy`` (:func:`canopy_scene`).
"""

import functools
import inspect
import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from evspec_driver.core import calibration as cal
from evspec_driver.core import spectra

__all__ = [
    'SceneError', 'SceneMesh', 'MeshBuilder', 'Scene', 'SceneRender', 'SCENE_NAMES',
    'make_scene', 'render_scene', 'projected_image_gain', 'plane_scene', 'branch_scene',
    'statue_scene', 'wire_globe_scene', 'wire_lamp_scene', 'color_chart_scene',
    'material_panels_scene', 'canopy_scene', 'add_quad', 'add_box', 'add_tube',
    'add_parametric', 'add_leaf', 'LABEL_BACKGROUND', 'LABEL_LEAF', 'LABEL_BRANCH',
]

LABEL_BACKGROUND = spectra.LABEL_BACKGROUND
LABEL_LEAF = spectra.LABEL_LEAF
LABEL_BRANCH = spectra.LABEL_BRANCH

DISTANCE_RANGE_M = (0.2, 5.0)
WIRE_DIAMETER_M = 0.0015


class SceneError(ValueError):
    """Unknown scene name or an invalid scene parameter."""


def _o3d():
    import open3d as o3d  # imported lazily: it is slow to import and needs libusb
    return o3d


# ---------------------------------------------------------------------------------------
# mesh assembly


@dataclass(frozen=True)
class SceneMesh:
    """Triangle soup of a scene.

    ``vertices`` (N, 3) float32 [m]; ``normals`` (N, 3) float32 unit vertex normals used for
    shading (interpolated over each triangle; flat parts repeat the face normal);
    ``triangles`` (M, 3) uint32; ``triangle_material`` (M,) uint16 material ids
    (:mod:`spectra`); ``triangle_label`` (M,) uint8 (0 background, 1 leaf, 2 branch).
    """

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    triangle_material: np.ndarray
    triangle_label: np.ndarray

    @property
    def triangle_count(self):
        return int(self.triangles.shape[0])


class MeshBuilder:
    """Accumulates parts (vertices, triangles, normals, material, label) into a SceneMesh.

    Each part keeps its own (local) vertex numbering; :meth:`build` offsets them.
    """

    def __init__(self):
        self._parts = []

    def add(self, vertices, triangles, normals, material, label=None):
        """Add a part. ``material``: name or id; ``label`` defaults to the material's."""
        m = spectra.material(material)
        label = m.label if label is None else int(label)
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        if n.shape != v.shape:
            raise SceneError('normals must have one row per vertex')
        if len(t) and (t.min() < 0 or t.max() >= len(v)):
            raise SceneError('triangle index out of range of the part\'s vertices')
        self._parts.append((v, t, n, m.id, label))
        return self

    def extend(self, other):
        """Append all parts of another builder."""
        self._parts.extend(other._parts)
        return self

    def build(self):
        if not self._parts:
            raise SceneError('a scene needs at least one part')
        offsets = np.cumsum([0] + [len(p[0]) for p in self._parts[:-1]])
        v = np.concatenate([p[0] for p in self._parts]).astype(np.float32)
        n = np.concatenate([p[2] for p in self._parts])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        t = np.concatenate([p[1] + o for p, o in zip(self._parts, offsets)]).astype(np.uint32)
        mat = np.concatenate([np.full(len(p[1]), p[3], np.uint16) for p in self._parts])
        lab = np.concatenate([np.full(len(p[1]), p[4], np.uint8) for p in self._parts])
        return SceneMesh(v, n.astype(np.float32), t, mat, lab)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _orthonormal(axis):
    """Two unit vectors perpendicular to ``axis`` (and to each other)."""
    a = _unit(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(a, helper))
    return u, np.cross(a, u)


def add_quad(builder, centre, half_u, half_v, material, label=None):
    """Flat rectangle ``centre ± half_u ± half_v`` (vectors [m])."""
    c, hu, hv = (np.asarray(x, dtype=np.float64) for x in (centre, half_u, half_v))
    verts = [c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv]
    n = _unit(np.cross(hu, hv))
    builder.add(verts, [[0, 1, 2], [0, 2, 3]], [n] * 4, material, label)


def add_box(builder, centre, half_extents, material, label=None):
    """Axis-aligned box (six flat quads)."""
    c = np.asarray(centre, dtype=np.float64)
    e = np.asarray(half_extents, dtype=np.float64)
    ax = np.eye(3) * e
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        for s in (-1.0, 1.0):
            add_quad(builder, c + s * ax[i], ax[j] * s, ax[k], material, label)


def add_tube(builder, path, radius, material, label=None, sides=8, caps=True):
    """Tapered tube along a polyline.

    ``path`` (K, 3) [m], ``radius`` scalar or (K,) [m]. Radial vertex normals (smooth
    shading), flat end caps. Frames by parallel transport, so the tube does not twist.
    """
    p = np.asarray(path, dtype=np.float64)
    k = len(p)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (k,))
    tang = np.gradient(p, axis=0)
    tang = _unit(tang)
    n0, _ = _orthonormal(tang[0])
    normals = [n0]
    for i in range(1, k):
        n = normals[-1] - tang[i] * (normals[-1] @ tang[i])
        nn = np.linalg.norm(n)
        n = n / nn if nn > 1e-9 else _orthonormal(tang[i])[0]
        normals.append(n)
    normals = np.array(normals)
    binormals = np.cross(tang, normals)
    ang = np.arange(sides) * (2.0 * math.pi / sides)
    ca, sa = np.cos(ang), np.sin(ang)
    radial = (ca[None, :, None] * normals[:, None, :] + sa[None, :, None] * binormals[:, None, :])
    verts = (p[:, None, :] + r[:, None, None] * radial).reshape(-1, 3)
    vn = radial.reshape(-1, 3)
    i = np.arange(k - 1)[:, None]
    j = np.arange(sides)[None, :]
    a = i * sides + j
    b = i * sides + (j + 1) % sides
    c = a + sides
    d = b + sides
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    builder.add(verts, tris, vn, material, label)
    if caps:
        for end, sign in ((0, -1.0), (k - 1, 1.0)):
            ring = p[end] + r[end] * radial[end]
            cv = np.vstack([p[end][None], ring])
            ct = [[0, 1 + q, 1 + (q + 1) % sides] for q in range(sides)]
            builder.add(cv, ct, np.repeat((sign * tang[end])[None], sides + 1, 0), material,
                        label)


def add_parametric(builder, func, nu, nv, material, label=None, closed_u=True):
    """Smooth closed-ish surface ``func(u, v) → (..., 3)`` on u ∈ [0, 2π), v ∈ [0, π].

    Vertex normals from the area-weighted face normals (outward for a star-shaped body).
    """
    u = np.linspace(0.0, 2.0 * math.pi, nu, endpoint=not closed_u)
    v = np.linspace(0.0, math.pi, nv)
    uu, vv = np.meshgrid(u, v, indexing='ij')
    pts = func(uu, vv).reshape(-1, 3)
    i = np.arange(nu if closed_u else nu - 1)[:, None]
    j = np.arange(nv - 1)[None, :]
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    tris = np.concatenate([np.stack([a, b, b + 1], -1).reshape(-1, 3),
                           np.stack([a, b + 1, a + 1], -1).reshape(-1, 3)])
    builder.add(pts, tris, _vertex_normals(pts, tris), material, label)


def _vertex_normals(verts, tris):
    fn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    vn = np.zeros_like(verts)
    for c in range(3):
        np.add.at(vn, tris[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 1e-15, vn / np.maximum(norm, 1e-15), np.array([0.0, 0.0, -1.0]))


def add_leaf(builder, base, direction, normal, length, width, material='leaf',
             label=LABEL_LEAF, bend=0.15, segments=6):
    """Add a single leaf blade: pointed ellipse, slightly bent along its normal.

    ``base`` [m] start of the blade, ``direction`` midrib direction, ``normal`` approximate
    blade normal, ``length``/``width`` [m]; ``bend`` = tip sag as a fraction of length.
    """
    d = _unit(direction)
    n = _unit(np.asarray(normal, dtype=np.float64) - d * (np.asarray(normal) @ d))
    s = np.cross(n, d)
    t = np.linspace(0.0, 1.0, segments + 1)
    half = 0.5 * width * np.sin(math.pi * t) ** 0.7
    mid = (np.asarray(base)[None] + (length * t)[:, None] * d[None]
           - (bend * length * t ** 2)[:, None] * n[None])
    left = mid + half[:, None] * s[None]
    right = mid - half[:, None] * s[None]
    verts = np.vstack([mid, left[1:-1], right[1:-1]])
    m = segments + 1

    def edge(q, first):  # vertex index of the left/right edge point at t[q]
        if q == 0 or q == segments:
            return q
        return first + q - 1

    tris = []
    for first in (m, m + segments - 1):
        for q in range(segments):
            a, b_, c, e = q, q + 1, edge(q + 1, first), edge(q, first)
            for tr in ((a, b_, c), (a, c, e)):
                if len(set(tr)) == 3:
                    tris.append(tr)
    # normals: blade normal tilted with the bend (d/dt of the sag)
    tilt = (2.0 * bend * t)[:, None]
    nm = _unit(n[None] + tilt * d[None])
    vn = np.vstack([nm, nm[1:-1], nm[1:-1]])
    builder.add(verts, tris, vn, material, label)


# ---------------------------------------------------------------------------------------
# scene and render


@dataclass(frozen=True)
class SceneRender:
    """Per-camera-pixel ground truth of a scene seen by a calibrated rig.

    All images are (H, W[, k]) with H, W = camera height, width; read-only arrays.

    - ``depth``: float32 [m], Z in the camera optical frame; NaN = no surface.
    - ``points``: float32 (H, W, 3) [m] surface points in the camera optical frame; NaN.
    - ``normal``: float32 (H, W, 3) unit shading normals facing the camera; NaN.
    - ``material_id``: uint16 (:mod:`spectra` ids), 0 = no surface.
    - ``label``: uint8, 0 background (also no surface), 1 leaf, 2 branch.
    - ``lit``: bool, the projector lights this pixel's point (shadows, frame, facing).
    - ``projector_line``, ``projector_sample``: float32 fractional projector coordinates
      (see :mod:`calibration`), NaN where not lit.
    - ``cos_incidence``: float32 cosθ between the normal and the direction to the projector
      (0 < cosθ ≤ 1), NaN where not lit.
    - ``projector_distance``: float32 [m] point ↔ projector centre, NaN where not lit.
    - ``reflectance``: float32 (H, W, B) band reflectance (Gaussian band average) per band of
      ``band_names``; 0 where no surface.
    - ``response``: float32 (H, W, B) [A/W] photocurrent per watt of band power reaching the
      surface: reflectance × source-weighted QE × λ/1239.84 (``spectra.band_response``);
      0 where no surface.
    - ``reference_response``: float32 (B,) [A/W] the same for the 99 % reference panel —
      the normaliser of :meth:`relative_photocurrent` and of the calibration's latency law.
    - ``render_ms``: wall time of the ray casting [ms] (0 for a cache hit's original cost).
    """

    scene_name: str
    calibration_name: str
    band_names: tuple
    depth: np.ndarray
    points: np.ndarray
    normal: np.ndarray
    material_id: np.ndarray
    label: np.ndarray
    lit: np.ndarray
    projector_line: np.ndarray
    projector_sample: np.ndarray
    cos_incidence: np.ndarray
    projector_distance: np.ndarray
    reflectance: np.ndarray
    response: np.ndarray
    reference_response: np.ndarray
    render_ms: float = 0.0

    @property
    def shape(self):
        return self.depth.shape

    @property
    def hit(self):
        """Return a bool (H, W) mask: a surface is seen (depth is finite)."""
        return np.isfinite(self.depth)

    def irradiance_geometry(self):
        """Geometric irradiance factor cosθ / d² [1/m²] (H, W) float32, 0 where not lit.

        Projector irradiance = band power × this (× optics constant); DESIGN §5.
        """
        with np.errstate(invalid='ignore'):
            g = self.cos_incidence / self.projector_distance ** 2
        return np.where(self.lit, g, 0.0).astype(np.float32)

    def relative_photocurrent(self):
        """Return the projector-driven photocurrent relative to the 99 % panel at 1 m.

        (H, W, B) float32, dimensionless: ``response / reference_response · cosθ / d²`` —
        1.0 for the reference panel at 1 m, normal incidence, same band power; 0 where not
        lit. This is the ``I`` of ``calibration.latency_us``; multiply by the band power (and
        add ambient and dark current) for the absolute photocurrent.
        """
        with np.errstate(invalid='ignore', divide='ignore'):
            rel = self.response / np.where(self.reference_response > 0,
                                           self.reference_response, np.inf)
        return (rel * self.irradiance_geometry()[..., None]).astype(np.float32)

    def projector_footprint(self):
        """Return how many projector lines and samples one camera pixel spans.

        ``(line_span, sample_span)``, float32 (H, W): ``|∂line/∂row| + |∂line/∂col|`` (and the
        same for samples) from central differences of the projector maps; NaN where a
        neighbour is unlit (edges, shadows). With the portable rig a pixel spans ~1–2 lines:
        the scan crosses it on that many consecutive lines.
        """
        def span(a):
            a = a.astype(np.float64)
            g_row = np.full(a.shape, np.nan)
            g_col = np.full(a.shape, np.nan)
            g_row[1:-1] = 0.5 * (a[2:] - a[:-2])
            g_col[:, 1:-1] = 0.5 * (a[:, 2:] - a[:, :-2])
            return (np.abs(g_row) + np.abs(g_col)).astype(np.float32)

        return span(self.projector_line), span(self.projector_sample)

    def label_fractions(self):
        """Fractions of pixels per label: dict background / leaf / branch (sum 1)."""
        n = self.label.size
        return {'background': float(np.count_nonzero(self.label == LABEL_BACKGROUND)) / n,
                'leaf': float(np.count_nonzero(self.label == LABEL_LEAF)) / n,
                'branch': float(np.count_nonzero(self.label == LABEL_BRANCH)) / n}


class Scene:
    """A static scene: a :class:`SceneMesh` plus its name and build parameters.

    The Open3D ray-casting structure is built once, on first use; renders are cached per
    (calibration, pose, bands) — see :meth:`render`.
    """

    def __init__(self, name, mesh, params=None, description=''):
        self.name = name
        self.mesh = mesh
        self.params = dict(params or {})
        self.description = description
        self._raycaster = None
        self._tri_normals = None
        self._cache = OrderedDict()
        self.cache_size = 4

    def __repr__(self):
        return (f'Scene({self.name!r}, triangles={self.mesh.triangle_count}, '
                f'params={self.params})')

    @property
    def raycaster(self):
        """Return the ``o3d.t.geometry.RaycastingScene`` of the mesh (built once)."""
        if self._raycaster is None:
            o3d = _o3d()
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor(self.mesh.vertices),
                             o3d.core.Tensor(self.mesh.triangles))
            self._raycaster = rc
        return self._raycaster

    @property
    def triangle_vertex_normals(self):
        """(M, 3, 3) float32: the three vertex normals of every triangle (built once)."""
        if self._tri_normals is None:
            self._tri_normals = self.mesh.normals[self.mesh.triangles.astype(np.int64)]
        return self._tri_normals

    def cast(self, origins, directions):
        """Cast rays (origins, directions (..., 3) in the scene frame, unit directions).

        ``origins`` (3,) or (..., 3). Returns ``(t_hit, triangle, bary, face_normal)``:
        float32 distances [m] (inf = miss), int64 triangle indices (-1 = miss), float32
        barycentric (u, v) (..., 2) (point = (1−u−v)·V0 + u·V1 + v·V2) and float32 face
        normals (..., 3) in the scene frame.
        """
        o3d = _o3d()
        directions = np.asarray(directions)
        shape = directions.shape[:-1]
        rays = np.empty(shape + (6,), np.float32)
        rays[..., :3] = origins
        rays[..., 3:] = directions
        res = self.raycaster.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
        t = res['t_hit'].numpy().reshape(shape)
        prim = res['primitive_ids'].numpy().astype(np.int64).reshape(shape)
        prim[~np.isfinite(t)] = -1
        uv = res['primitive_uvs'].numpy().reshape(shape + (2,))
        fn = res['primitive_normals'].numpy().reshape(shape + (3,))
        return t, prim, uv, fn

    def render(self, calib, pose=None, bands=None, shadow_tolerance_m=2e-4):
        """Render with a cache: :func:`render_scene`, same arguments; arrays are read-only."""
        calib = cal.load_calibration(calib)
        pose_key = None if pose is None else np.asarray(pose, dtype=np.float64).tobytes()
        band_key = None if bands is None else tuple(bands)
        key = (calib, pose_key, band_key, float(shadow_tolerance_m))
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        out = render_scene(self, calib, pose=pose, bands=bands,
                           shadow_tolerance_m=shadow_tolerance_m)
        self._cache[key] = out
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out


@functools.lru_cache(maxsize=8)
def _camera_rays(camera):
    rays = cal.pixel_rays(camera)
    rays.setflags(write=False)
    return rays


def _freeze(a):
    a.setflags(write=False)
    return a


def render_scene(scene, calib, pose=None, bands=None, shadow_tolerance_m=2e-4):
    """Ray cast ``scene`` from the rig's camera and projector → :class:`SceneRender`.

    ``calib``: :class:`~calibration.Calibration` or a config name/path. ``pose``: optional
    4×4 rigid transform scene → camera frame (None = identity: the scene is built in the
    camera frame). ``bands``: names of ``calib.bands`` to keep (None = all).
    ``shadow_tolerance_m``: how far the projector's first hit may be from the camera's
    surface point and still count as the same point (absolute, plus 1e-4 × distance).
    Uncached: use :meth:`Scene.render` to reuse renders across frames.
    """
    t0 = time.perf_counter()
    calib = cal.load_calibration(calib)
    band_objs = calib.bands if bands is None else tuple(calib.band(b) for b in bands)
    cam = calib.camera
    h, w = cam.height, cam.width
    npx = h * w

    if pose is None:
        rot_s = None  # the scene frame is the camera frame
    else:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise SceneError(f'pose must be a 4x4 matrix, got shape {pose.shape}')
        # scene → camera: X_c = Rp X_s + tp  ⇒  X_s = Rpᵀ (X_c − tp)
        rot_s, origin_s = pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3]

    rays_c = _camera_rays(cam).reshape(npx, 3)
    if rot_s is None:
        t, prim, uv, face_n = scene.cast(np.zeros(3), rays_c)
    else:
        t, prim, uv, face_n = scene.cast(origin_s, rays_c @ rot_s.T)
    idx = np.flatnonzero(prim >= 0)

    points = np.full((npx, 3), np.nan, np.float32)
    normal = np.full((npx, 3), np.nan, np.float32)
    depth = np.full(npx, np.nan, np.float32)
    material_id = np.zeros(npx, np.uint16)
    label = np.zeros(npx, np.uint8)
    lit = np.zeros(npx, bool)
    line = np.full(npx, np.nan, np.float32)
    sample = np.full(npx, np.nan, np.float32)
    cos_inc = np.full(npx, np.nan, np.float32)
    pdist = np.full(npx, np.nan, np.float32)

    if idx.size:
        mesh = scene.mesh
        full = idx.size == npx  # every pixel sees a surface: skip the gathers

        def sel(a):
            return a if full else a[idx]

        ray_hit = sel(rays_c)
        p_cam = ray_hit * sel(t).astype(np.float64)[:, None]
        tri_idx = sel(prim)
        g = scene.triangle_vertex_normals[tri_idx]  # (N, 3 vertices, 3) float32
        bary = sel(uv)
        n_cam = g[:, 0] + bary[:, 0:1] * (g[:, 1] - g[:, 0]) + bary[:, 1:2] * (g[:, 2] - g[:, 0])
        fn_cam = sel(face_n)
        if rot_s is not None:  # back to the camera frame (rotation rot_sᵀ)
            n_cam = (n_cam @ rot_s).astype(np.float32)
            fn_cam = (fn_cam @ rot_s).astype(np.float32)
        ray32 = ray_hit.astype(np.float32)
        # orient: the face normal decides which side the camera sees
        fn_cam = fn_cam * np.where(_rowdot(fn_cam, ray32) > 0, -1.0, 1.0).astype(
            np.float32)[:, None]
        n_cam *= np.where(_rowdot(n_cam, fn_cam) < 0, -1.0, 1.0).astype(np.float32)[:, None]
        nn = np.sqrt(_rowdot(n_cam, n_cam))
        bad = nn < 1e-6
        n_cam /= np.where(bad, 1.0, nn)[:, None]
        if np.any(bad):
            n_cam[bad] = fn_cam[bad]

        points[idx] = p_cam
        normal[idx] = n_cam
        depth[idx] = p_cam[:, 2]
        material_id[idx] = mesh.triangle_material[tri_idx]
        label[idx] = mesh.triangle_label[tri_idx]

        # projector visibility (shadows): its first hit towards P must be P itself
        c_proj = calib.extrinsics.T
        to_p = c_proj[None] - p_cam
        dist = np.sqrt(_rowdot(to_p, to_p))
        dir_from_proj = to_p / -dist[:, None]
        if rot_s is None:
            tp, _, _, _ = scene.cast(c_proj, dir_from_proj)
        else:
            tp, _, _, _ = scene.cast(rot_s @ c_proj + origin_s, dir_from_proj @ rot_s.T)
        same = np.abs(tp.astype(np.float64) - dist) <= shadow_tolerance_m + 1e-4 * dist
        cos_t = _rowdot(n_cam, to_p) / dist
        # facing: the face normal too, so smooth shading at silhouettes cannot leak light
        facing = (_rowdot(fn_cam.astype(np.float64), to_p) > 0) & (cos_t > 0)
        ln, sm = cal.project_to_projector(calib, p_cam)
        ok = same & facing & cal.projector_frame_contains(calib, ln, sm)
        lit_idx = idx[ok]
        lit[lit_idx] = True
        line[lit_idx] = ln[ok]
        sample[lit_idx] = sm[ok]
        cos_inc[lit_idx] = cos_t[ok]
        pdist[lit_idx] = dist[ok]

    refl_table = spectra.material_band_table(band_objs, 'reflectance')
    il = calib.illumination
    resp_table = spectra.material_band_table(
        band_objs, 'response', il.source_spectrum,
        il.source_temperature_k if il.source_temperature_k else 3000.0)

    def img(a):
        return _freeze(a.reshape((h, w) + a.shape[1:]))

    return SceneRender(
        scene_name=scene.name, calibration_name=calib.name,
        band_names=tuple(b.name for b in band_objs),
        depth=img(depth), points=img(points), normal=img(normal),
        material_id=img(material_id), label=img(label), lit=img(lit),
        projector_line=img(line), projector_sample=img(sample),
        cos_incidence=img(cos_inc), projector_distance=img(pdist),
        reflectance=img(refl_table[material_id]), response=img(resp_table[material_id]),
        reference_response=_freeze(resp_table[spectra.material_id('reference_99')].copy()),
        render_ms=1e3 * (time.perf_counter() - t0))


def _rowdot(a, b):
    """Row-wise dot product of two (N, 3) arrays → (N,)."""
    return np.einsum('ij,ij->i', a, b)


def projected_image_gain(render, image):
    """Sample an image carried by the projector at each lit camera pixel.

    ``image``: (lines, samples) or (lines, samples, B) float array indexed
    ``[line, sample]`` (one plane per band), values = relative projector power (e.g. 0–1).
    Bilinear interpolation at ``(render.projector_line, render.projector_sample)``; edge
    values held. Returns float32 (H, W) or (H, W, B): the gain that multiplies the band
    power at that pixel; 0 where not lit.
    """
    img = np.asarray(image, dtype=np.float32)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    if img.ndim != 3:
        raise SceneError(f'image must be (lines, samples[, bands]), got shape {img.shape}')
    n_lines, n_samples = img.shape[:2]
    lit = render.lit
    ln = np.clip(render.projector_line[lit].astype(np.float64), 0.0, n_lines - 1.0)
    sm = np.clip(render.projector_sample[lit].astype(np.float64), 0.0, n_samples - 1.0)
    l0 = np.minimum(np.floor(ln).astype(np.int64), max(n_lines - 2, 0))
    s0 = np.minimum(np.floor(sm).astype(np.int64), max(n_samples - 2, 0))
    l1 = np.minimum(l0 + 1, n_lines - 1)
    s1 = np.minimum(s0 + 1, n_samples - 1)
    fl = (ln - l0)[:, None]
    fs = (sm - s0)[:, None]
    val = ((1 - fl) * ((1 - fs) * img[l0, s0] + fs * img[l0, s1])
           + fl * ((1 - fs) * img[l1, s0] + fs * img[l1, s1]))
    out = np.zeros(lit.shape + (img.shape[2],), np.float32)
    out[lit] = val
    return out[..., 0] if squeeze else out


# ---------------------------------------------------------------------------------------
# the lab set


def _check_distance(distance_m):
    d = float(distance_m)
    if not DISTANCE_RANGE_M[0] <= d <= DISTANCE_RANGE_M[1]:
        raise SceneError(f'distance_m must be in [{DISTANCE_RANGE_M[0]}, '
                         f'{DISTANCE_RANGE_M[1]}] m (designed for 0.3-1.5), got {distance_m}')
    return d


def _add_background(builder, z, material='wall', half_fov_x_deg=40.0, half_fov_y_deg=32.0):
    """Add a wall perpendicular to the optical axis at depth ``z``, larger than the view."""
    hx = z * math.tan(math.radians(half_fov_x_deg)) * 1.6
    hy = z * math.tan(math.radians(half_fov_y_deg)) * 1.6
    add_quad(builder, [0.0, 0.0, z], [hx, 0.0, 0.0], [0.0, hy, 0.0], material, LABEL_BACKGROUND)


def _background_z(distance_m, background_m):
    if background_m is None:
        return None
    if background_m == 'auto':
        return distance_m + 0.6
    if float(background_m) <= distance_m:
        raise SceneError(f'background_m ({background_m}) must be behind distance_m '
                         f'({distance_m})')
    return float(background_m)


def plane_scene(distance_m=0.6, material='plaster', tilt_deg=0.0):
    """Flat plane facing the camera at depth ``distance_m`` (fills the view).

    ``tilt_deg`` rotates it about the camera x axis through (0, 0, distance_m); at 0 the
    ground-truth depth is exactly ``distance_m`` at every pixel.
    """
    d = _check_distance(distance_m)
    b = MeshBuilder()
    half = d * 3.0 + 1.0
    a = math.radians(tilt_deg)
    add_quad(b, [0.0, 0.0, d], [half, 0.0, 0.0],
             [0.0, half * math.cos(a), -half * math.sin(a)], material)
    return Scene('plane', b.build(), {'distance_m': d, 'material': material,
                                      'tilt_deg': tilt_deg},
                 'flat plane facing the camera')


def branch_scene(distance_m=0.6, seed=0, background_m='auto'):
    """Build a bare branch (~0.4 m, radius 12 → 3 mm) with 6 twigs, in front of a wall."""
    d = _check_distance(distance_m)
    rng = np.random.default_rng(seed)
    b = MeshBuilder()
    s = np.linspace(0.0, 1.0, 24)
    main = np.stack([-0.2 + 0.4 * s, 0.12 - 0.22 * s + 0.06 * np.sin(math.pi * s),
                     d + 0.03 * np.sin(2.0 * math.pi * s)], axis=1)
    add_tube(b, main, 0.012 - 0.009 * s, 'bark', LABEL_BRANCH, sides=12)
    for k in range(6):
        i = int(rng.integers(3, 21))
        start = main[i]
        side = 1.0 if k % 2 == 0 else -1.0
        dirn = _unit(np.array([rng.uniform(0.1, 0.6), side * rng.uniform(0.5, 1.0),
                               rng.uniform(-0.4, 0.4)]))
        length = rng.uniform(0.06, 0.14)
        tt = np.linspace(0.0, 1.0, 10)
        curl = _unit(np.cross(dirn, [0.0, 0.0, 1.0]))
        twig = (start[None] + length * tt[:, None] * dirn[None]
                + 0.015 * np.sin(math.pi * tt)[:, None] * curl[None])
        r0 = (0.012 - 0.009 * s[i]) * 0.55
        add_tube(b, twig, r0 * (1.0 - 0.7 * tt) + 0.0008, 'bark', LABEL_BRANCH, sides=8)
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z)
    return Scene('branch', b.build(), {'distance_m': d, 'seed': seed, 'background_m': z},
                 'bare branch with twigs')


def statue_scene(distance_m=0.6, background_m='auto'):
    """Build a smooth statue-like body (torso, neck, head; plaster, ~0.35 m) on a plinth."""
    d = _check_distance(distance_m)
    b = MeshBuilder()

    def torso(u, v):
        # star-shaped smooth body with low-order bumps (shoulders, waist)
        r = 1.0 + 0.12 * np.cos(2.0 * u) * np.sin(v) ** 2 + 0.08 * np.cos(3.0 * v)
        x = 0.10 * r * np.sin(v) * np.cos(u)
        z = 0.065 * r * np.sin(v) * np.sin(u)
        y = -0.11 * np.cos(v) * (1.0 + 0.1 * np.sin(v))
        return np.stack([x, y + 0.04, z + d], axis=-1)

    def head(u, v):
        r = 1.0 + 0.05 * np.cos(u) * np.sin(v)
        x = 0.05 * r * np.sin(v) * np.cos(u)
        z = 0.055 * r * np.sin(v) * np.sin(u) - 0.01 * np.sin(v) ** 4 * np.maximum(
            -np.sin(u), 0) * 3.0
        y = -0.065 * np.cos(v)
        return np.stack([x, y - 0.16, z + d], axis=-1)

    add_parametric(b, torso, 72, 48, 'plaster')
    add_parametric(b, head, 48, 32, 'plaster')
    neck = np.array([[0.0, -0.045, d], [0.0, -0.12, d]])
    add_tube(b, neck, 0.025, 'plaster', sides=24)
    add_box(b, [0.0, 0.175, d], [0.09, 0.025, 0.07], 'plaster')
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z)
    return Scene('statue', b.build(), {'distance_m': d, 'background_m': z},
                 'smooth statue-like body on a plinth')


def _ring(centre, axis, radius, n=96):
    u, v = _orthonormal(axis)
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.cos(a)[:, None] * u[None] + np.sin(a)[:, None] * v[None]
    return np.asarray(centre)[None] + radius * circle


def wire_globe_scene(distance_m=0.6, radius_m=0.12, wire_diameter_m=WIRE_DIAMETER_M,
                     meridians=8, parallels=5, background_m='auto'):
    """Build a wire globe of steel wire on a stand.

    ``meridians`` great circles through the poles and ``parallels`` latitude rings of
    ``wire_diameter_m`` wire. A 1.5 mm wire at 1 m is ~0.8 px wide on the 640×480 camera,
    so many pixels only partly see it (realistic; a ray through the pixel centre may miss).
    """
    d = _check_distance(distance_m)
    b = MeshBuilder()
    c = np.array([0.0, 0.0, d])
    rw = 0.5 * wire_diameter_m
    for k in range(meridians):
        phi = math.pi * k / meridians
        axis = np.array([math.cos(phi), 0.0, math.sin(phi)])  # circles through the y poles
        add_tube(b, _ring(c, axis, radius_m), rw, 'metal', sides=6, caps=False)
    for k in range(1, parallels + 1):
        lat = math.pi * (k / (parallels + 1) - 0.5)
        add_tube(b, _ring(c + [0.0, radius_m * math.sin(lat), 0.0], [0.0, 1.0, 0.0],
                          radius_m * math.cos(lat)), rw, 'metal', sides=6, caps=False)
    add_tube(b, np.array([c + [0.0, radius_m, 0.0], c + [0.0, radius_m + 0.08, 0.0]]),
             0.004, 'metal', sides=12)
    add_box(b, c + [0.0, radius_m + 0.09, 0.0], [0.06, 0.01, 0.06], 'wood')
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z)
    return Scene('wire_globe', b.build(),
                 {'distance_m': d, 'radius_m': radius_m, 'wire_diameter_m': wire_diameter_m,
                  'background_m': z}, 'wire globe (meridians + parallels)')


def wire_lamp_scene(distance_m=0.6, wire_diameter_m=WIRE_DIAMETER_M, struts=12,
                    background_m='auto'):
    """Build a wire lamp: a conical shade cage, a bulb holder and a pole on a base.

    The cage: top ring r = 6 cm, bottom r = 12 cm, 18 cm tall, ``struts`` straight wires and
    a middle ring of ``wire_diameter_m`` wire.
    """
    d = _check_distance(distance_m)
    b = MeshBuilder()
    rw = 0.5 * wire_diameter_m
    y_top, y_bot = -0.14, 0.04
    r_top, r_bot = 0.06, 0.12
    c_top = np.array([0.0, y_top, d])
    c_bot = np.array([0.0, y_bot, d])
    up = [0.0, 1.0, 0.0]
    for cc, rr in ((c_top, r_top), (c_bot, r_bot),
                   (0.5 * (c_top + c_bot), 0.5 * (r_top + r_bot))):
        add_tube(b, _ring(cc, up, rr), rw, 'metal', sides=6, caps=False)
    for k in range(struts):
        a = 2.0 * math.pi * k / struts
        e = np.array([math.cos(a), 0.0, math.sin(a)])
        add_tube(b, np.array([c_top + r_top * e, c_bot + r_bot * e]), rw, 'metal', sides=6)
        # spokes from the top ring to the holder
        if k % 3 == 0:
            add_tube(b, np.array([c_top + r_top * e, c_top + 0.012 * e]), rw, 'metal', sides=6)
    add_tube(b, np.array([c_top + [0.0, -0.01, 0.0], c_top + [0.0, 0.04, 0.0]]), 0.012,
             'plastic', sides=16)
    add_tube(b, np.array([c_bot + [0.0, 0.0, 0.0], c_bot + [0.0, 0.16, 0.0]]), 0.005, 'metal',
             sides=12)
    add_box(b, c_bot + [0.0, 0.17, 0.0], [0.08, 0.01, 0.08], 'wood')
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z)
    return Scene('wire_lamp', b.build(),
                 {'distance_m': d, 'wire_diameter_m': wire_diameter_m, 'struts': struts,
                  'background_m': z}, 'wire lamp shade cage')


def color_chart_scene(distance_m=0.6, chart_width_m=0.279, border_material='plaster',
                      background_m='auto'):
    """Build a colour chart (ColorChecker Classic layout) facing the camera.

    4 × 6 patches (materials ``checker_01`` … ``checker_24``, row-major from the top-left)
    on a board of ``border_material`` (white by default) at ``distance_m``. Patches are
    0.5 mm proud of the board.

    Geometry of the classic chart scaled to ``chart_width_m`` (279 × 216 mm, 40 mm patches,
    ~6.5 mm gaps). Patch centres are in ``Scene.params['patch_centres_m']``.
    """
    d = _check_distance(distance_m)
    b = MeshBuilder()
    scale = chart_width_m / 0.279
    patch = 0.040 * scale
    pitch = 0.0465 * scale
    add_quad(b, [0.0, 0.0, d], [0.5 * chart_width_m, 0.0, 0.0], [0.0, 0.108 * scale, 0.0],
             border_material)
    centres = []
    for row in range(4):
        for col in range(6):
            cx = (col - 2.5) * pitch
            cy = (row - 1.5) * pitch
            idx = row * 6 + col + 1
            add_quad(b, [cx, cy, d - 0.0005], [0.5 * patch, 0.0, 0.0], [0.0, 0.5 * patch, 0.0],
                     f'checker_{idx:02d}')
            centres.append((cx, cy, d - 0.0005))
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z)
    return Scene('color_chart', b.build(),
                 {'distance_m': d, 'chart_width_m': chart_width_m,
                  'border_material': border_material, 'patch_size_m': patch,
                  'patch_centres_m': tuple(centres), 'background_m': z},
                 'ColorChecker Classic (24 patches)')


PANEL_MATERIALS = ('reference_99', 'leaf', 'bark', 'foam', 'plaster', 'wood', 'cork',
                   'plastic')


def material_panels_scene(distance_m=0.6, panel_size_m=0.08, gap_m=0.02,
                          materials=PANEL_MATERIALS, background_m='auto'):
    """Material panels in a 2 × 4 grid (row-major from top-left) facing the camera.

    Labels follow the material (leaf panel = 1, bark panel = 2, others 0). Panel centres are
    in ``Scene.params['panel_centres_m']``.
    """
    d = _check_distance(distance_m)
    b = MeshBuilder()
    centres = []
    cols = 4
    rows = int(math.ceil(len(materials) / cols))
    pitch = panel_size_m + gap_m
    for i, m in enumerate(materials):
        row, col = divmod(i, cols)
        c = [(col - (cols - 1) / 2.0) * pitch, (row - (rows - 1) / 2.0) * pitch, d]
        add_quad(b, c, [0.5 * panel_size_m, 0.0, 0.0], [0.0, 0.5 * panel_size_m, 0.0], m)
        centres.append(tuple(c))
    z = _background_z(d, background_m)
    if z is not None:
        _add_background(b, z, 'black')
    return Scene('material_panels', b.build(),
                 {'distance_m': d, 'panel_size_m': panel_size_m, 'materials': tuple(materials),
                  'panel_centres_m': tuple(centres), 'background_m': z},
                 'material panels')


# ---------------------------------------------------------------------------------------
# forest canopy


def _curve(rng, start, direction, length, n, wiggle):
    """Smooth random polyline from ``start`` along ``direction``: (n, 3)."""
    d = _unit(direction)
    u, v = _orthonormal(d)
    t = np.linspace(0.0, 1.0, n)
    a1, a2, p1, p2 = rng.normal(0.0, wiggle, 2).tolist() + rng.uniform(0, 2 * math.pi, 2).tolist()
    off = (a1 * np.sin(math.pi * t + p1) - a1 * math.sin(p1))[:, None] * u[None] + \
          (a2 * np.sin(math.pi * t + p2) - a2 * math.sin(p2))[:, None] * v[None]
    return np.asarray(start)[None] + (length * t)[:, None] * d[None] + length * off


def _leaf_cluster(builder, rng, tip, twig_dir, scale):
    materials = ('leaf', 'leaf', 'leaf_light', 'leaf_dark')
    mat = materials[int(rng.integers(len(materials)))]
    n_leaves = int(rng.integers(8, 14))
    for _ in range(n_leaves):
        radial = _unit(rng.normal(size=3))
        dirn = _unit(0.6 * twig_dir + radial + np.array([0.0, 0.25, 0.0]))
        normal = _unit(rng.normal(size=3) * 0.6 + np.array([0.0, -0.5, -0.8]))
        length = scale * rng.uniform(0.06, 0.10)
        base = tip - twig_dir * rng.uniform(0.0, 0.03) + 0.004 * radial
        add_leaf(builder, base, dirn, normal, length, length * rng.uniform(0.4, 0.55), mat,
                 bend=rng.uniform(0.05, 0.2))


def _secondary_branch(rng, start, parent_dir, d, scale):
    """One secondary branch with twigs and leaf clusters → MeshBuilder."""
    b = MeshBuilder()
    side = _unit(np.cross(parent_dir, [0.0, 0.0, 1.0]))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    dirn = _unit(sign * side + 0.5 * rng.normal(size=3) * np.array([1.0, 1.0, 0.6])
                 + 0.3 * parent_dir)
    length = scale * rng.uniform(0.18, 0.38)
    path = _curve(rng, start, dirn, length, 12, 0.08)
    r0 = scale * rng.uniform(0.005, 0.007)
    tt = np.linspace(0.0, 1.0, len(path))
    add_tube(b, path, r0 * (1.0 - 0.6 * tt), 'bark', LABEL_BRANCH, sides=7)
    # twigs: from the tip and from 1-3 points along
    anchors = [len(path) - 1] + sorted(rng.choice(np.arange(4, len(path) - 1),
                                                  int(rng.integers(2, 5)), replace=False))
    for a in anchors:
        pdir = _unit(path[min(a + 1, len(path) - 1)] - path[max(a - 1, 0)])
        tdir = _unit(pdir + 0.9 * rng.normal(size=3))
        tl = scale * rng.uniform(0.05, 0.12)
        twig = _curve(rng, path[a], tdir, tl, 5, 0.1)
        add_tube(b, twig, scale * np.linspace(0.0025, 0.0012, len(twig)), 'bark', LABEL_BRANCH,
                 sides=5)
        tip_dir = _unit(twig[-1] - twig[-2])
        _leaf_cluster(b, rng, twig[-1], tip_dir, scale)
    return b


_NOMINAL_CAMERA = cal.CameraModel(width=160, height=120, fx=138.564, fy=138.564, cx=79.5,
                                  cy=59.5)


def _coverage(builders):
    """Return (leaf, branch) pixel fractions of the union of ``builders``.

    As seen by the nominal 160×120 camera at the origin.
    """
    b = MeshBuilder()
    for part in builders:
        b.extend(part)
    scene = Scene('probe', b.build())
    rays = _camera_rays(_NOMINAL_CAMERA)
    _, prim, _, _ = scene.cast(np.zeros(3), rays)
    lab = np.where(prim >= 0, scene.mesh.triangle_label[np.maximum(prim, 0)], 0)
    n = lab.size
    return np.count_nonzero(lab == LABEL_LEAF) / n, np.count_nonzero(lab == LABEL_BRANCH) / n


def _main_branch(builder, rng, d, half_w, half_h, radius_scale=1.0):
    """Add a tapered main branch entering from the left or right edge, crossing the view."""
    y0 = half_h * rng.uniform(-0.7, 0.7)
    left = rng.random() < 0.5
    start = np.array([(-1.3 if left else 1.3) * half_w, y0, d + rng.uniform(-0.15, 0.15)])
    end = np.array([(1.1 if left else -1.1) * half_w * rng.uniform(0.3, 1.0),
                    y0 + half_h * rng.uniform(-0.6, 0.6), d + rng.uniform(-0.15, 0.15)])
    path = _curve(rng, start, end - start, np.linalg.norm(end - start), 30, 0.06)
    tt = np.linspace(0.0, 1.0, len(path))
    r0 = rng.uniform(0.014, 0.020) * radius_scale
    add_tube(builder, path, r0 * (1.0 - 0.6 * tt), 'bark', LABEL_BRANCH, sides=12)
    return path


CANOPY_BRANCH_FLOOR = 0.065
"""Bare main branches are added to a canopy while its probe branch fraction is below this."""


def canopy_scene(seed=0, distance_m=1.0, leaf_fraction=None, background_m='auto'):
    """Build a seeded forest-canopy patch.

    2–3 tapered main branches crossing the view, secondary branches with twigs, leaves
    (three leaf materials) clustered at the twig tips, and a far background (soil,
    ``distance_m + 2.5`` m).

    Coverage is controlled, not left to chance: secondary branches are added in a seeded
    order until the leaf pixel fraction, measured on a nominal 160×120 60° camera at the
    origin, reaches ``leaf_fraction`` (None: drawn from U(0.40, 0.52) for the seed); then bare
    main branches are added (at most 3) while the branch fraction is below
    :data:`CANOPY_BRANCH_FLOOR`. Resulting label fractions on the shipped rigs: leaves
    35–60 %, branches 5–15 %, background 25–55 % (tested over seeds). Deterministic for a
    seed (independent random streams for trunk, secondaries and extras).
    """
    d = _check_distance(distance_m)
    rng_main, rng_pool, rng_extra = (np.random.default_rng(s)
                                     for s in np.random.SeedSequence(seed).spawn(3))
    target = (rng_main.uniform(0.40, 0.52) if leaf_fraction is None
              else float(leaf_fraction))
    half_w = d * math.tan(math.radians(30.0))
    half_h = d * math.tan(math.radians(23.4))

    mains = MeshBuilder()
    n_main = int(rng_main.integers(2, 4))
    main_paths = [_main_branch(mains, rng_main, d, half_w, half_h, 0.8 if k else 1.0)
                  for k in range(n_main)]

    pool = []

    def prefix(k):  # first k secondaries, generated lazily from their own stream
        while len(pool) < k:
            path = main_paths[int(rng_pool.integers(len(main_paths)))]
            i = int(rng_pool.integers(2, len(path) - 2))
            pdir = _unit(path[i + 1] - path[i - 1])
            pool.append(_secondary_branch(rng_pool, path[i], pdir, d, 1.0))
        return pool[:k]

    # smallest k whose leaf fraction reaches the target: gallop, then bisect
    max_secondaries = 160
    hi = 8
    while hi < max_secondaries and _coverage([mains] + prefix(hi))[0] < target:
        hi = min(2 * hi, max_secondaries)
    lo = hi // 2 if hi > 8 else 0
    while lo < hi:
        mid = (lo + hi) // 2
        if _coverage([mains] + prefix(mid))[0] >= target:
            hi = mid
        else:
            lo = mid + 1
    parts = [mains] + prefix(lo)

    extras = 0
    while extras < 3 and _coverage(parts)[1] < CANOPY_BRANCH_FLOOR:
        bare = MeshBuilder()
        _main_branch(bare, rng_extra, d, half_w, half_h, 0.9)
        parts.append(bare)
        extras += 1

    b = MeshBuilder()
    for part in parts:
        b.extend(part)
    z = (d + 2.5) if background_m == 'auto' else _background_z(d, background_m)
    if z is not None:
        _add_background(b, z, 'soil')
    return Scene('canopy', b.build(),
                 {'seed': seed, 'distance_m': d, 'leaf_fraction_target': target,
                  'main_branches': n_main + extras, 'secondary_branches': lo,
                  'background_m': z},
                 'seeded forest canopy patch')


# ---------------------------------------------------------------------------------------
# registry

_FACTORIES = {
    'plane': plane_scene,
    'branch': branch_scene,
    'statue': statue_scene,
    'wire_globe': wire_globe_scene,
    'wire_lamp': wire_lamp_scene,
    'color_chart': color_chart_scene,
    'material_panels': material_panels_scene,
    'canopy': canopy_scene,
}
SCENE_NAMES = tuple(_FACTORIES)
"""Names accepted by :func:`make_scene`."""

_DEFAULT_DISTANCE = {'canopy': 1.0}


def make_scene(name, distance_m=None, seed=0, **params):
    """Build scene ``name`` (one of :data:`SCENE_NAMES`).

    ``distance_m``: object distance along the optical axis [m] (default 0.6; canopy 1.0);
    ``seed``: for seeded scenes (branch, canopy; ignored by the others); other keyword
    ``params`` go to the scene function, e.g. ``material=`` for plane, ``chart_width_m=`` for
    color_chart, ``background_m=None`` to drop the wall; unknown ones raise
    :class:`SceneError`.
    """
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise SceneError(f"unknown scene {name!r} (known: {', '.join(SCENE_NAMES)})") from None
    accepted = inspect.signature(factory).parameters
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise SceneError(f"scene {name!r} has no parameter(s) {', '.join(unknown)} "
                         f"(accepted: {', '.join(accepted)})")
    if distance_m is None:
        distance_m = _DEFAULT_DISTANCE.get(name, 0.6)
    if 'seed' in accepted:
        params['seed'] = seed
    return factory(distance_m=distance_m, **params)
