"""Rig model and calibration file of the evspec camera + projector pair (DESIGN §4).

One YAML file holds the whole rig; units are **metres** and **microseconds** (wavelengths in
nanometres). The key-by-key reference is ``docs/rig_model.md``; in short:

``camera`` / ``projector``
    Pinhole intrinsics ``fx fy cx cy`` [pixels] (OpenCV convention: the centre of pixel
    (0, 0) is at coordinate (0, 0)), ``width``/``height`` [pixels], ``distortion_model``
    (``plumb_bob`` only) and ``distortion`` ``[k1, k2, p1, p2, k3]``. The projector is an
    *inverse camera*: a projector pixel (u, v) emits along the ray a camera would see it on.
``extrinsics``
    ``R`` (3×3, row-major) and ``T`` [m] of **T_cam_from_proj**:
    ``X_cam = R · X_proj + T``. ``T`` is therefore the projector's optical centre in the
    camera optical frame, and the columns of ``R`` are the projector axes in camera axes.
``scan``
    The raster of a laser-scanning projector: ``frame_period_us``, ``active_scan_us``,
    ``scan_start_us`` (trigger → start of line 0), ``lines``, ``samples_per_line``,
    ``slow_axis`` (``y``: lines are projector rows), ``fast_axis_law``
    (``sinusoidal_bidirectional`` or ``linear``), ``fast_axis_usable_fraction`` and a
    ``time_map`` (``latency_offset_us``, ``latency_coeffs``, ``line_time_offsets_us``)
    that a calibration fit writes.
``illumination``, ``bands``, ``projector_modes``
    What lights the scene, the spectral bands (``name, wavelength_nm, bandwidth_nm, power``)
    and which projector modes (``OFF``/``SCAN``/``FLASH``) the rig supports.

Coordinates used by every function here (REP 103 optical frames, x right, y down, z
forward): camera pixel ``(u, v)`` = (column, row); projector ``line`` = fractional index along
the slow axis, ``sample`` = fractional index along a line (fast axis). With ``slow_axis: y``
``line`` is the projector row ``v`` and ``sample`` the column ``u``. Integer values are the
centres of lines / samples; the projector frame spans ``[-0.5, lines - 0.5]`` ×
``[-0.5, samples_per_line - 0.5]``.

Scan timing model (all times in µs since the frame's trigger / vsync):

- line ``k`` starts at ``scan_start_us + k · line_period_us + line_time_offsets_us[k]`` and
  lasts ``line_period_us = active_scan_us / lines``;
- the slow axis moves linearly (sawtooth), so during line ``k`` the beam's line coordinate
  runs from ``k − 0.5`` to ``k + 0.5``: :func:`line_index_from_time` returns it;
- along a line the beam covers the samples during the central ``fast_axis_usable_fraction``
  of the line period, with a sinusoidal (resonant mirror; even lines run towards increasing
  sample, odd lines back) or linear (every line towards increasing sample) law:
  :func:`scan_time_us` (forward) and :func:`beam_position` (inverse).

Pure numpy + PyYAML: no rclpy, no message packages.
"""

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

__all__ = [
    'CalibrationError', 'CameraModel', 'Extrinsics', 'TimeMap', 'ScanModel', 'Band',
    'Illumination', 'Calibration', 'PROJECTOR_MODES', 'FAST_AXIS_LAWS',
    'config_dirs', 'find_config_file', 'available_calibrations', 'load_calibration',
    'calibration_from_dict',
    'calibration_to_dict', 'save_calibration', 'camera_info_fields',
    'distort_normalized', 'undistort_normalized', 'pixel_rays', 'project_points',
    'camera_to_projector', 'projector_to_camera', 'line_sample_to_projector_pixel',
    'projector_pixel_to_line_sample', 'projector_rays', 'project_to_projector',
    'projector_frame_contains', 'light_plane', 'line_start_time_us', 'scan_time_us',
    'beam_position', 'line_index_from_time', 'sample_dwell_us', 'latency_us',
]

PROJECTOR_MODES = ('OFF', 'SCAN', 'FLASH')
FAST_AXIS_LAWS = ('sinusoidal_bidirectional', 'linear')
ILLUMINATION_KINDS = ('laser_scan', 'flood')
SOURCE_SPECTRA = ('laser', 'halogen', 'flat')
DISTORTION_MODELS = ('plumb_bob',)


class CalibrationError(ValueError):
    """A calibration file or dict is missing a key or holds an invalid value.

    The message names the file and the dotted key (for example ``camera.fx``).
    """


# ---------------------------------------------------------------------------------------
# dataclasses


@dataclass(frozen=True)
class CameraModel:
    """Pinhole + plumb_bob lens model of the camera or of the projector (inverse camera).

    ``fx, fy, cx, cy`` [pixels]; ``distortion`` = ``(k1, k2, p1, p2, k3)`` (OpenCV /
    ROS ``plumb_bob``), applied to normalised coordinates ``x = X/Z, y = Y/Z``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    distortion_model: str = 'plumb_bob'
    frame_id: str = ''

    @property
    def K(self):
        """Intrinsic matrix, (3, 3) float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self):
        return any(c != 0.0 for c in self.distortion)


@dataclass(frozen=True)
class Extrinsics:
    """T_cam_from_proj: ``X_cam = R · X_proj + T`` (``R`` 3×3 row-major, ``T`` [m]).

    ``T`` is the projector's optical centre expressed in the camera optical frame.
    """

    rotation: tuple
    translation_m: tuple

    @property
    def R(self):
        """Return the rotation camera ← projector, (3, 3) float64."""
        return np.array(self.rotation, dtype=np.float64)

    @property
    def T(self):
        """Return the translation camera ← projector [m], (3,) float64 (projector centre)."""
        return np.array(self.translation_m, dtype=np.float64)

    @property
    def baseline_m(self):
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True)
class TimeMap:
    """Time map / latency model written by a calibration fit.

    ``latency_us(I) = latency_offset_us + Σ_i latency_coeffs[i] · I^-(i+1)`` with ``I`` the
    pixel photocurrent relative to that of the 99 % reference panel at 1 m, normal incidence,
    full band power (dimensionless). ``line_time_offsets_us`` is empty or holds one offset
    [µs] per line, added to the nominal start time of that line (mirror non-linearity).
    """

    latency_offset_us: float = 0.0
    latency_coeffs: tuple = ()
    line_time_offsets_us: tuple = ()


@dataclass(frozen=True)
class ScanModel:
    """Raster scan of the projector: frame, line and fast-axis timing [µs]."""

    frame_period_us: float
    active_scan_us: float
    lines: int
    samples_per_line: int
    slow_axis: str = 'y'
    fast_axis_law: str = 'sinusoidal_bidirectional'
    fast_axis_usable_fraction: float = 1.0
    scan_start_us: float = 0.0
    time_map: TimeMap = field(default_factory=TimeMap)

    @property
    def line_period_us(self):
        """Duration of one line [µs] = ``active_scan_us / lines``."""
        return self.active_scan_us / self.lines

    @property
    def bidirectional(self):
        return self.fast_axis_law == 'sinusoidal_bidirectional'


@dataclass(frozen=True)
class Band:
    """One spectral band of the rig.

    Centre ``wavelength_nm``, FWHM ``bandwidth_nm`` (Gaussian shape), relative optical
    ``power`` (dimensionless, multiplies the projector irradiance).
    """

    name: str
    wavelength_nm: float
    bandwidth_nm: float
    power: float = 1.0


@dataclass(frozen=True)
class Illumination:
    """What lights the scene.

    ``kind``: ``laser_scan`` (raster laser projector; FLASH = a full uniform frame) or
    ``flood`` (a lamp through band filters, FLASH = chopper opening). ``source_spectrum``:
    ``laser`` (the band itself is the source line), ``halogen`` (blackbody at
    ``source_temperature_k``) or ``flat``. ``chopper_hz`` [Hz] and ``chopper_duty`` (0–1)
    describe an optical chopper (None when there is none).
    """

    kind: str = 'laser_scan'
    source_spectrum: str = 'laser'
    source_temperature_k: float = None
    chopper_hz: float = None
    chopper_duty: float = 0.5

    @property
    def flash_duration_us(self):
        """Open time of one chopper cycle [µs], None without a chopper."""
        if not self.chopper_hz:
            return None
        return 1e6 * self.chopper_duty / self.chopper_hz


@dataclass(frozen=True)
class Calibration:
    """The whole rig: camera, projector, extrinsics, scan model, illumination and bands."""

    name: str
    camera: CameraModel
    projector: CameraModel
    extrinsics: Extrinsics
    scan: ScanModel
    illumination: Illumination
    bands: tuple
    projector_modes: tuple
    source: str = field(default='', compare=False, hash=False)

    @property
    def band_names(self):
        return tuple(b.name for b in self.bands)

    def band(self, name):
        """Return the band called ``name`` (KeyError if absent)."""
        for b in self.bands:
            if b.name == name:
                return b
        raise KeyError(f"calibration '{self.name}' has no band '{name}' "
                       f"(bands: {', '.join(self.band_names)})")

    def band_index(self, name):
        return self.band_names.index(self.band(name).name)


# ---------------------------------------------------------------------------------------
# loading / validation


def config_dirs():
    """Folders searched for named configs, in order.

    ``$EVSPEC_CONFIG_DIR`` (if set), the source tree's ``evspec_driver/config``, the
    installed ``share/evspec_driver/config`` (ament index, else ``sys.prefix``).
    """
    dirs = []
    env = os.environ.get('EVSPEC_CONFIG_DIR')
    if env:
        dirs.append(Path(env))
    dirs.append(Path(__file__).resolve().parents[2] / 'config')
    try:  # pragma: no cover - depends on an installed ROS workspace
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory('evspec_driver')) / 'config')
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        pass
    import sys
    dirs.append(Path(sys.prefix) / 'share' / 'evspec_driver' / 'config')
    out = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def available_calibrations():
    """Names of the calibration YAMLs found in :func:`config_dirs` (sorted)."""
    names = set()
    for d in config_dirs():
        if d.is_dir():
            for p in d.glob('*.yaml'):
                try:
                    with open(p) as f:
                        head = yaml.safe_load(f)
                except (OSError, yaml.YAMLError):
                    continue
                if isinstance(head, dict) and 'camera' in head and 'scan' in head:
                    names.add(p.stem)
    return sorted(names)


def find_config_file(name_or_path, suffixes=('.yaml', '.yml')):
    """Resolve a config name (``portable``) or a path to an existing file path."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    looks_like_path = os.sep in str(name_or_path) or p.suffix in suffixes + ('.csv',)
    if not looks_like_path:
        for d in config_dirs():
            for suf in suffixes:
                cand = d / f'{name_or_path}{suf}'
                if cand.is_file():
                    return cand
    return None


def load_calibration(path_or_name):
    """Load and validate a calibration YAML given by path or by name (``'portable'``).

    Returns a :class:`Calibration`. Raises :class:`CalibrationError` naming the file and the
    key for every missing or invalid entry.
    """
    if isinstance(path_or_name, Calibration):
        return path_or_name
    path = find_config_file(path_or_name)
    if path is None:
        raise CalibrationError(
            f"calibration '{path_or_name}' not found: not a file, and no such name in "
            f"{', '.join(str(d) for d in config_dirs())} "
            f"(available: {', '.join(available_calibrations()) or 'none'})")
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"calibration file '{path}': not valid YAML: {exc}") from exc
    return calibration_from_dict(data, source=str(path), default_name=path.stem)


class _Reader:
    """Typed access to a YAML mapping that names file and dotted key in every error."""

    def __init__(self, data, source, prefix=''):
        self.source = source
        self.prefix = prefix
        if not isinstance(data, dict):
            where = f"key '{prefix.rstrip('.')}'" if prefix else 'top level'
            raise CalibrationError(
                f"calibration file '{source}': {where} must be a mapping, got "
                f"{type(data).__name__}")
        self.data = data

    def key(self, name):
        return f'{self.prefix}{name}'

    def fail(self, name, what):
        raise CalibrationError(f"calibration file '{self.source}': key '{self.key(name)}' {what}")

    def has(self, name):
        return name in self.data and self.data[name] is not None

    def raw(self, name, default=...):
        if name not in self.data or self.data[name] is None:
            if default is ...:
                self.fail(name, 'is missing')
            return default
        return self.data[name]

    def section(self, name):
        return _Reader(self.raw(name), self.source, f'{self.key(name)}.')

    def number(self, name, default=..., positive=False, nonnegative=False, lo=None, hi=None):
        v = self.raw(name, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(name, f'must be a finite number, got {v!r}')
        v = float(v)
        if positive and not v > 0:
            self.fail(name, f'must be > 0, got {v!r}')
        if nonnegative and v < 0:
            self.fail(name, f'must be >= 0, got {v!r}')
        if lo is not None and v < lo or hi is not None and v > hi:
            self.fail(name, f'must be in [{lo}, {hi}], got {v!r}')
        return v

    def integer(self, name, default=..., positive=True):
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(name, f'must be an integer, got {v!r}')
        if positive and v <= 0:
            self.fail(name, f'must be a positive integer, got {v!r}')
        return int(v)

    def string(self, name, default=..., choices=None):
        v = self.raw(name, default)
        if not isinstance(v, str):
            self.fail(name, f'must be a string, got {v!r}')
        if choices is not None and v not in choices:
            self.fail(name, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def numbers(self, name, length=None, default=...):
        v = self.raw(name, default)
        if not isinstance(v, (list, tuple)):
            self.fail(name, f'must be a list of numbers, got {v!r}')
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                self.fail(name, f'must hold finite numbers only, got {x!r}')
        if length is not None and len(v) != length:
            self.fail(name, f'must hold {length} numbers, got {len(v)}')
        return tuple(float(x) for x in v)


def _camera_model(r, default_frame):
    width = r.integer('width')
    height = r.integer('height')
    model = r.string('distortion_model', 'plumb_bob', DISTORTION_MODELS)
    dist = r.numbers('distortion', length=5, default=[0.0] * 5)
    return CameraModel(
        width=width, height=height,
        fx=r.number('fx', positive=True), fy=r.number('fy', positive=True),
        cx=r.number('cx'), cy=r.number('cy'),
        distortion=dist, distortion_model=model,
        frame_id=r.string('frame_id', default_frame))


def calibration_from_dict(data, source='<dict>', default_name=''):
    """Validate a parsed calibration mapping (the YAML layout) → :class:`Calibration`."""
    top = _Reader(data, source)
    name = top.string('name', default_name) if default_name else top.string('name')

    camera = _camera_model(top.section('camera'), 'evspec_camera_optical_frame')
    projector = _camera_model(top.section('projector'), 'evspec_projector_optical_frame')

    ex = top.section('extrinsics')
    R_rows = ex.raw('R')
    if (not isinstance(R_rows, (list, tuple)) or len(R_rows) != 3
            or any(not isinstance(row, (list, tuple)) or len(row) != 3 for row in R_rows)):
        ex.fail('R', f'must be a 3x3 list of rows, got {R_rows!r}')
    for row in R_rows:
        for x in row:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                ex.fail('R', f'must hold finite numbers only, got {x!r}')
    R = np.array(R_rows, dtype=np.float64)
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        ex.fail('R', 'must be a rotation matrix (orthonormal within 1e-6, det = +1)')
    T = ex.numbers('T', length=3)
    direction = ex.string('direction', 'T_cam_from_proj', ('T_cam_from_proj',))
    del direction
    extrinsics = Extrinsics(rotation=tuple(tuple(float(x) for x in row) for row in R_rows),
                            translation_m=T)

    sc = top.section('scan')
    frame_period = sc.number('frame_period_us', positive=True)
    active = sc.number('active_scan_us', positive=True)
    if active > frame_period:
        sc.fail('active_scan_us', f'must be <= scan.frame_period_us ({frame_period}), '
                f'got {active}')
    start = sc.number('scan_start_us', 0.0, nonnegative=True)
    if start + active > frame_period:
        sc.fail('scan_start_us', f'+ scan.active_scan_us must fit in scan.frame_period_us '
                f'({frame_period}), got {start} + {active}')
    lines = sc.integer('lines')
    samples = sc.integer('samples_per_line')
    slow_axis = sc.string('slow_axis', choices=('x', 'y'))
    law = sc.string('fast_axis_law', choices=FAST_AXIS_LAWS)
    usable = sc.number('fast_axis_usable_fraction', 1.0, lo=0.05, hi=1.0)
    tm = sc.section('time_map') if sc.has('time_map') else _Reader({}, source, 'scan.time_map.')
    offsets = tm.numbers('line_time_offsets_us', default=[])
    if offsets and len(offsets) != lines:
        tm.fail('line_time_offsets_us', f'must be empty or hold scan.lines = {lines} values, '
                f'got {len(offsets)}')
    time_map = TimeMap(latency_offset_us=tm.number('latency_offset_us', 0.0),
                       latency_coeffs=tm.numbers('latency_coeffs', default=[]),
                       line_time_offsets_us=offsets)
    proj_lines, proj_samples = ((projector.height, projector.width) if slow_axis == 'y'
                                else (projector.width, projector.height))
    if proj_lines != lines:
        sc.fail('lines', f'must equal the projector size along the slow axis '
                f"('{slow_axis}': {proj_lines}), got {lines}")
    if proj_samples != samples:
        sc.fail('samples_per_line', f'must equal the projector size along the fast axis '
                f'({proj_samples}), got {samples}')
    scan = ScanModel(frame_period_us=frame_period, active_scan_us=active, lines=lines,
                     samples_per_line=samples, slow_axis=slow_axis, fast_axis_law=law,
                     fast_axis_usable_fraction=usable, scan_start_us=start, time_map=time_map)

    il = top.section('illumination')
    kind = il.string('kind', choices=ILLUMINATION_KINDS)
    spectrum = il.string('source_spectrum', choices=SOURCE_SPECTRA)
    temp = il.number('source_temperature_k', None, positive=True)
    if spectrum == 'halogen' and temp is None:
        il.fail('source_temperature_k', "is missing (required for source_spectrum 'halogen')")
    illumination = Illumination(kind=kind, source_spectrum=spectrum, source_temperature_k=temp,
                                chopper_hz=il.number('chopper_hz', None, positive=True),
                                chopper_duty=il.number('chopper_duty', 0.5, lo=0.0, hi=1.0))

    raw_bands = top.raw('bands')
    if not isinstance(raw_bands, list) or not raw_bands:
        top.fail('bands', 'must be a non-empty list of {name, wavelength_nm, bandwidth_nm, '
                 'power}')
    bands = []
    for i, b in enumerate(raw_bands):
        br = _Reader(b, source, f'bands[{i}].')
        bands.append(Band(name=br.string('name'),
                          wavelength_nm=br.number('wavelength_nm', lo=300.0, hi=1100.0),
                          bandwidth_nm=br.number('bandwidth_nm', positive=True),
                          power=br.number('power', 1.0, nonnegative=True)))
    names = [b.name for b in bands]
    if len(set(names)) != len(names):
        top.fail('bands', f'band names must be unique, got {names}')

    modes = top.raw('projector_modes')
    if not isinstance(modes, list) or not modes:
        top.fail('projector_modes', f'must be a non-empty list of {PROJECTOR_MODES}')
    for m in modes:
        if isinstance(m, bool):
            top.fail('projector_modes', f'holds {m!r}: quote the mode names (YAML 1.1 reads '
                     'a bare OFF as false), e.g. ["OFF", "FLASH"]')
        if m not in PROJECTOR_MODES:
            top.fail('projector_modes', f'entries must be in {PROJECTOR_MODES}, got {m!r}')
    if 'SCAN' in modes and kind != 'laser_scan':
        top.fail('projector_modes', "lists SCAN but illumination.kind is not 'laser_scan'")

    return Calibration(name=name, camera=camera, projector=projector, extrinsics=extrinsics,
                       scan=scan, illumination=illumination, bands=tuple(bands),
                       projector_modes=tuple(modes), source=source)


def _camera_dict(m):
    return {'frame_id': m.frame_id, 'width': m.width, 'height': m.height,
            'fx': m.fx, 'fy': m.fy, 'cx': m.cx, 'cy': m.cy,
            'distortion_model': m.distortion_model, 'distortion': list(m.distortion)}


def calibration_to_dict(calib):
    """Return the YAML layout of ``calib`` as plain Python types.

    The inverse of :func:`calibration_from_dict`.
    """
    sc = calib.scan
    il = calib.illumination
    return {
        'name': calib.name,
        'camera': _camera_dict(calib.camera),
        'projector': _camera_dict(calib.projector),
        'extrinsics': {'direction': 'T_cam_from_proj',
                       'R': [list(r) for r in calib.extrinsics.rotation],
                       'T': list(calib.extrinsics.translation_m)},
        'scan': {'frame_period_us': sc.frame_period_us, 'active_scan_us': sc.active_scan_us,
                 'scan_start_us': sc.scan_start_us, 'lines': sc.lines,
                 'samples_per_line': sc.samples_per_line, 'slow_axis': sc.slow_axis,
                 'fast_axis_law': sc.fast_axis_law,
                 'fast_axis_usable_fraction': sc.fast_axis_usable_fraction,
                 'time_map': {'latency_offset_us': sc.time_map.latency_offset_us,
                              'latency_coeffs': list(sc.time_map.latency_coeffs),
                              'line_time_offsets_us': list(sc.time_map.line_time_offsets_us)}},
        'illumination': {'kind': il.kind, 'source_spectrum': il.source_spectrum,
                         'source_temperature_k': il.source_temperature_k,
                         'chopper_hz': il.chopper_hz, 'chopper_duty': il.chopper_duty},
        'bands': [{'name': b.name, 'wavelength_nm': b.wavelength_nm,
                   'bandwidth_nm': b.bandwidth_nm, 'power': b.power} for b in calib.bands],
        'projector_modes': list(calib.projector_modes),
    }


_SAVE_HEADER = """\
# evspec rig calibration (written by evspec_driver.core.calibration.save_calibration)
# Units: metres, microseconds, nanometres. Pixel coordinates: OpenCV convention.
# extrinsics: T_cam_from_proj, X_cam = R * X_proj + T (T = projector centre in camera frame).
# scan.time_map: latency_us(I) = latency_offset_us + sum_i latency_coeffs[i] * I^-(i+1),
#   I = photocurrent relative to the 99 % panel at 1 m, normal incidence, full band power.
# Reference: evspec_driver/docs/rig_model.md
"""


def save_calibration(calib, path):
    """Write ``calib`` as a calibration YAML that :func:`load_calibration` reads back."""
    path = Path(path)
    text = _SAVE_HEADER + yaml.safe_dump(calibration_to_dict(calib), sort_keys=False,
                                         default_flow_style=None, width=100)
    path.write_text(text)
    return path


def camera_info_fields(calib, which='camera'):
    """Field values of a ``sensor_msgs/CameraInfo`` for the camera or the projector.

    Returns a dict with ``width, height`` (int), ``distortion_model`` (str), ``d`` (5 floats),
    ``k`` (9), ``r`` (9), ``p`` (12), row-major lists, plus ``frame_id``. ``r`` is identity
    and ``p = [K | 0]`` (no rectification: depth lives in the unrectified optical frame).
    Pure data; the node copies it into the message.
    """
    if which == 'camera':
        m = calib.camera
    elif which == 'projector':
        m = calib.projector
    else:
        raise ValueError(f"which must be 'camera' or 'projector', got {which!r}")
    K = m.K
    P = np.hstack([K, np.zeros((3, 1))])
    return {'frame_id': m.frame_id, 'width': int(m.width), 'height': int(m.height),
            'distortion_model': m.distortion_model, 'd': [float(x) for x in m.distortion],
            'k': [float(x) for x in K.ravel()], 'r': [float(x) for x in np.eye(3).ravel()],
            'p': [float(x) for x in P.ravel()]}


# ---------------------------------------------------------------------------------------
# lens geometry


def distort_normalized(model, x, y):
    """Apply plumb_bob distortion to normalised coordinates (arrays, any shape) → (xd, yd)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if not model.has_distortion:
        return x, y
    k1, k2, p1, p2, k3 = model.distortion
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_normalized(model, xd, yd, iterations=20):
    """Invert :func:`distort_normalized` by fixed-point iteration (OpenCV's scheme).

    Accurate to < 1e-9 for the mild distortions of the shipped configs.
    """
    xd = np.asarray(xd, dtype=np.float64)
    yd = np.asarray(yd, dtype=np.float64)
    if not model.has_distortion:
        return xd.copy(), yd.copy()
    k1, k2, p1, p2, k3 = model.distortion
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y


def pixel_rays(model, u=None, v=None):
    """Return unit viewing rays of pixels, undistorted, in the model's optical frame.

    ``u, v``: pixel coordinates [pixels] (arrays of one shape); both None → the full grid.
    Returns float64 array (..., 3) — (H, W, 3) for the full grid — with z > 0.
    """
    if (u is None) != (v is None):
        raise ValueError('give both u and v, or neither (full grid)')
    if u is None:
        v, u = np.mgrid[0:model.height, 0:model.width].astype(np.float64)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    x, y = undistort_normalized(model, (u - model.cx) / model.fx, (v - model.cy) / model.fy)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays


def project_points(model, points):
    """Project points (..., 3) [m] in the model's optical frame to pixel coordinates.

    Returns ``(u, v)`` float64 arrays (...) with distortion applied; NaN where z <= 0.
    """
    p = np.asarray(points, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        x = np.where(z > 0, p[..., 0] / z, np.nan)
        y = np.where(z > 0, p[..., 1] / z, np.nan)
    xd, yd = distort_normalized(model, x, y)
    return model.fx * xd + model.cx, model.fy * yd + model.cy


def camera_to_projector(calib, points_cam):
    """Camera-frame points (..., 3) [m] → projector frame: ``X_proj = Rᵀ (X_cam − T)``."""
    p = np.asarray(points_cam, dtype=np.float64)
    return (p - calib.extrinsics.T) @ calib.extrinsics.R


def projector_to_camera(calib, points_proj):
    """Projector-frame points (..., 3) [m] → camera frame: ``X_cam = R X_proj + T``."""
    p = np.asarray(points_proj, dtype=np.float64)
    return p @ calib.extrinsics.R.T + calib.extrinsics.T


def line_sample_to_projector_pixel(calib, line, sample):
    """(line, sample) → projector pixel (u, v) per ``scan.slow_axis``."""
    if calib.scan.slow_axis == 'y':
        return np.asarray(sample, dtype=np.float64), np.asarray(line, dtype=np.float64)
    return np.asarray(line, dtype=np.float64), np.asarray(sample, dtype=np.float64)


def projector_pixel_to_line_sample(calib, u, v):
    """Projector pixel (u, v) → (line, sample) per ``scan.slow_axis``."""
    if calib.scan.slow_axis == 'y':
        return np.asarray(v, dtype=np.float64), np.asarray(u, dtype=np.float64)
    return np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)


def projector_rays(calib, line, sample, frame='projector'):
    """Return unit emission rays of projector (line, sample) (arrays, fractional).

    ``frame='projector'``: directions in the projector optical frame; ``'camera'``: rotated
    into the camera frame (they start at ``extrinsics.T``). Returns float64 (..., 3).
    """
    u, v = line_sample_to_projector_pixel(calib, line, sample)
    rays = pixel_rays(calib.projector, u, v)
    if frame == 'camera':
        rays = rays @ calib.extrinsics.R.T
    elif frame != 'projector':
        raise ValueError(f"frame must be 'projector' or 'camera', got {frame!r}")
    return rays


def project_to_projector(calib, points_cam):
    """Camera-frame points (..., 3) [m] → fractional projector ``(line, sample)``.

    Lens distortion of the projector is applied. No frustum clipping (see
    :func:`projector_frame_contains`); NaN for points behind the projector.
    """
    u, v = project_points(calib.projector, camera_to_projector(calib, points_cam))
    return projector_pixel_to_line_sample(calib, u, v)


def projector_frame_contains(calib, line, sample):
    """Boolean mask: (line, sample) inside the projected frame (NaN → False)."""
    line = np.asarray(line)
    sample = np.asarray(sample)
    s = calib.scan
    with np.errstate(invalid='ignore'):
        return ((line >= -0.5) & (line <= s.lines - 0.5)
                & (sample >= -0.5) & (sample <= s.samples_per_line - 0.5))


def light_plane(calib, line):
    """Light plane of (fractional) projector line(s) in the camera frame.

    Returns ``(n, d)``: unit normals float64 (..., 3) and offsets [m] (...), with
    ``n · X_cam = d`` for the points lit by that line. Sign convention: ``n · X − d`` is > 0
    for points on lines with a smaller index and < 0 for a larger one (``n`` varies
    continuously with ``line``). Exact without projector distortion; with distortion the
    lit set is a cone and this is the least-squares plane through the projector centre
    (the rays of :func:`projector_rays` are exact).
    """
    line = np.asarray(line, dtype=np.float64)
    proj = calib.projector
    if calib.scan.slow_axis == 'y':
        fast_dir = np.array([1.0, 0.0, 0.0])  # direction along a line
        focal, centre = proj.fy, proj.cy
    else:
        fast_dir = np.array([0.0, 1.0, 0.0])
        focal, centre = proj.fx, proj.cx
    if not proj.has_distortion:
        b = (line - centre) / focal
        # plane spanned by the fast direction and the ray (0, b, 1) (or (b, 0, 1))
        if calib.scan.slow_axis == 'y':
            n_p = np.stack([np.zeros_like(b), -np.ones_like(b), b], axis=-1)
        else:
            n_p = np.stack([-np.ones_like(b), np.zeros_like(b), b], axis=-1)
    else:
        samples = np.linspace(-0.5, calib.scan.samples_per_line - 0.5, 33)
        flat = line.reshape(-1)
        n_list = []
        for ln in flat:
            rays = projector_rays(calib, np.full_like(samples, ln), samples)
            # best plane through origin: smallest right-singular vector
            _, _, vt = np.linalg.svd(rays, full_matrices=False)
            n = vt[-1]
            ref = np.cross(fast_dir, rays[len(samples) // 2])
            if calib.scan.slow_axis == 'x':
                ref = -ref
            if n @ ref < 0:
                n = -n
            n_list.append(n)
        n_p = np.array(n_list).reshape(line.shape + (3,))
    n_p = n_p / np.linalg.norm(n_p, axis=-1, keepdims=True)
    n_cam = n_p @ calib.extrinsics.R.T
    d = n_cam @ calib.extrinsics.T
    return n_cam, d


# ---------------------------------------------------------------------------------------
# scan timing


def _usable_bounds(scan):
    f = scan.fast_axis_usable_fraction
    return 0.5 * (1.0 - f), 0.5 * (1.0 + f)


def _phase_from_position(scan, s):
    """Return the phase within a line (0..1 of line_period) at sample coordinate ``s``.

    The phase at which the beam reaches ``s`` travelling towards increasing sample.
    """
    n = scan.samples_per_line
    lo, hi = _usable_bounds(scan)
    a = (np.asarray(s, dtype=np.float64) + 0.5) / n  # 0..1 across the frame
    if scan.fast_axis_law == 'linear':
        return lo + a * (hi - lo)
    c0 = math.cos(math.pi * lo)
    arg = np.clip(c0 * (1.0 - 2.0 * a), -1.0, 1.0)
    return np.arccos(arg) / math.pi


def _position_from_phase(scan, phase):
    n = scan.samples_per_line
    lo, hi = _usable_bounds(scan)
    phase = np.asarray(phase, dtype=np.float64)
    if scan.fast_axis_law == 'linear':
        a = (phase - lo) / (hi - lo)
    else:
        a = 0.5 * (1.0 - np.cos(math.pi * phase) / math.cos(math.pi * lo))
    return a * n - 0.5


def _line_starts(scan):
    k = np.arange(scan.lines, dtype=np.float64)
    starts = scan.scan_start_us + k * scan.line_period_us
    if scan.time_map.line_time_offsets_us:
        starts = starts + np.asarray(scan.time_map.line_time_offsets_us)
    return starts


def line_start_time_us(scan, line):
    """Start time [µs since trigger] of integer line(s) ``line`` (rounded to nearest)."""
    k = np.clip(np.rint(np.asarray(line, dtype=np.float64)), 0, scan.lines - 1).astype(np.int64)
    return _line_starts(scan)[k]


def scan_time_us(scan, line, sample):
    """Return the time [µs since the frame trigger] at which the beam passes (line, sample).

    The forward scan model for projector coordinates ``(line, sample)``.

    ``line`` is rounded to the nearest line (the pass that lights a point at a fractional
    line coordinate); ``sample`` may be fractional. Bidirectional sinusoidal law: even lines
    run towards increasing sample, odd lines back. Returns float64 (broadcast shape); NaN for
    NaN input or lines outside the frame.
    """
    line = np.asarray(line, dtype=np.float64)
    sample = np.asarray(sample, dtype=np.float64)
    with np.errstate(invalid='ignore'):
        k = np.rint(line)
        bad = ~np.isfinite(k) | (k < 0) | (k > scan.lines - 1) | ~np.isfinite(sample)
        kk = np.where(bad, 0, k).astype(np.int64)
        s = sample
        if scan.bidirectional:
            s = np.where(kk % 2 == 1, scan.samples_per_line - 1.0 - sample, sample)
        phase = _phase_from_position(scan, s)
        t = _line_starts(scan)[kk] + phase * scan.line_period_us
    return np.where(bad, np.nan, t)


def beam_position(scan, t_us):
    """Inverse scan model: the beam's ``(line, sample)`` at time ``t_us`` [µs since trigger].

    ``line`` is fractional (linear slow axis: ``k − 0.5 … k + 0.5`` during line ``k``);
    ``sample`` is NaN outside the usable part of the fast-axis sweep. Both NaN outside the
    active scan (blanking).
    """
    t = np.asarray(t_us, dtype=np.float64)
    starts = _line_starts(scan)
    tl = scan.line_period_us
    with np.errstate(invalid='ignore'):
        k = np.searchsorted(starts, t, side='right') - 1
        kc = np.clip(k, 0, scan.lines - 1)
        phase = (t - starts[kc]) / tl
        valid = (k >= 0) & (phase < 1.0) & np.isfinite(t)
        line = np.where(valid, kc - 0.5 + phase, np.nan)
        lo, hi = _usable_bounds(scan)
        s = _position_from_phase(scan, phase)
        if scan.bidirectional:
            s = np.where(kc % 2 == 1, scan.samples_per_line - 1.0 - s, s)
        sample = np.where(valid & (phase >= lo) & (phase <= hi), s, np.nan)
    return line, sample


def line_index_from_time(scan, t_us):
    """Fractional projector line lit at time ``t_us`` [µs since the frame trigger].

    ``round()`` of the result is the line whose pass contains ``t_us`` (the part that is
    precise; the fraction only encodes the position along the line). NaN in blanking.
    """
    return beam_position(scan, t_us)[0]


def sample_dwell_us(scan, sample, line=0):
    """Time [µs] the beam spends per unit of sample coordinate at ``sample`` (|dt/ds|).

    For the sinusoidal law it is smallest at the centre of the line and grows towards the
    ends; for the linear law it is constant. Multiply by a camera pixel's footprint in
    samples to get how long the spot dwells on that pixel.
    """
    sample = np.asarray(sample, dtype=np.float64)
    n = scan.samples_per_line
    lo, hi = _usable_bounds(scan)
    if scan.fast_axis_law == 'linear':
        return np.full_like(sample, scan.line_period_us * (hi - lo) / n)
    phase = _phase_from_position(scan, sample)  # symmetric in direction
    c0 = math.cos(math.pi * lo)
    ds_dphase = n * 0.5 * math.pi * np.sin(math.pi * phase) / c0
    return scan.line_period_us / ds_dphase


def latency_us(time_map, photocurrent_rel):
    """Event latency [µs] of the calibrated time map at relative photocurrent(s).

    ``latency_offset_us + Σ_i latency_coeffs[i] · I^-(i+1)``; ``I`` relative to the 99 %
    panel at 1 m, normal incidence, full band power. ``I <= 0`` → +inf.
    """
    i_rel = np.asarray(photocurrent_rel, dtype=np.float64)
    positive = i_rel > 0
    inv = 1.0 / np.where(positive, i_rel, 1.0)
    out = np.full_like(inv, time_map.latency_offset_us)
    power = np.ones_like(inv)
    for c in time_map.latency_coeffs:
        power = power * inv
        out = out + c * power
    return np.where(positive, out, np.inf)
