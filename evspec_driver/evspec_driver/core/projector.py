"""Projector illumination over time: which camera pixel is lit when, how long and how bright.

The projector is described by the calibration (``scan`` raster, ``illumination`` kind,
``bands``) and by a :class:`ProjectorState` (mode, band, power, pulse length, projected
image). For every lit camera pixel this module gives one rectangular light pulse per frame:

- **SCAN** (laser raster, DESIGN §4): the spot passes the pixel's scene point at
  ``scan_time_us(line, sample)`` after the frame's vsync. It dwells on the pixel for
  ``τ_p = max(n_s, w_spot) · sample_dwell_us(sample)`` with ``n_s`` the pixel's footprint
  along the fast axis [samples] (from the render's projector coordinates) and ``w_spot``
  the spot width [samples]: tens of ns. The pulse is centred on the scan time.
- **FLASH**, laser projector: the raster draws one uniform frame of one band (``band``), so
  timing is that of SCAN; ``pulse_us`` overrides the dwell. Flood source (lab): the whole
  field is lit at once at the flash start for the chopper's open time
  (``Illumination.flash_duration_us``, 5 ms at 100 Hz / 50 %) or ``pulse_us``; one frame
  is one chopper period.
- **OFF**: no pulse, no trigger (ambient light only).

Irradiance during the pulse ``E = J · power · band.power · gain · cosθ / d² · overlap``
[W/m²]: ``J`` the radiant intensity of the source [W/sr] — laser: ``P / Ω_spot`` with the
spot's solid angle ``Ω_spot = w_spot h_spot / (fx_p fy_p)``; flood: ``flood_intensity_w_sr``
— ``gain`` the projected image at the pixel (``scenes.projected_image_gain``), and
``overlap = min(1, w/n_s) · coverage`` the fraction of the pixel footprint the spot covers
while it crosses (``coverage``: the part of the footprint's ``n_l`` lines that the nearest
line's pass lights, :func:`line_coverage`; 1 for a flood). Triggers: one EXT_TRIGGER
rising edge (id 0) at every frame start (vsync) in SCAN, at each flash start in FLASH.

Pure numpy; no rclpy.
"""

import hashlib
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from evspec_driver.core import calibration as cal

__all__ = [
    'ProjectorError', 'ProjectorState', 'IlluminationParams', 'DEFAULT_ILLUMINATION',
    'PixelPulses', 'frame_period_us', 'trigger_offsets_us', 'source_intensity_w_sr',
    'ambient_irradiance_w_m2', 'default_ambient_lux', 'band_weights', 'footprint_samples',
    'pixel_pulses', 'line_coverage', 'TRIGGER_CHANNEL',
]

TRIGGER_CHANNEL = 0


class ProjectorError(ValueError):
    """A projector state the rig cannot show (mode, band, power or pulse length)."""


def _image_digest(image):
    if image is None:
        return ''
    a = np.ascontiguousarray(image, dtype=np.float32)
    return hashlib.blake2b(a.tobytes() + str(a.shape).encode(), digest_size=12).hexdigest()


@dataclass(frozen=True)
class ProjectorState:
    """What the projector does from a given sensor time on.

    ``mode``: ``'OFF'``, ``'SCAN'`` or ``'FLASH'``; ``band``: band name, or ``None`` for all
    bands at once (white; SCAN and laser FLASH only); ``power``: relative output 0–1;
    ``pulse_us``: pulse length override [µs] (None: the laser's dwell or the chopper's open
    time); ``image``: optional (lines, samples[, B]) projected image of relative powers
    (projected-image mode gain), stored read-only and compared by digest.
    """

    mode: str = 'SCAN'
    band: str = None
    power: float = 1.0
    pulse_us: float = None
    image: np.ndarray = field(default=None, compare=False, repr=False)
    image_digest: str = field(default='', init=False)

    def __post_init__(self):
        if isinstance(self.mode, bool) or self.mode not in cal.PROJECTOR_MODES:
            raise ProjectorError(f'projector mode must be one of {cal.PROJECTOR_MODES}, got '
                                 f'{self.mode!r}')
        p = self.power
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
            raise ProjectorError(f'projector power must be in [0, 1], got {p!r}')
        if self.pulse_us is not None and not (math.isfinite(self.pulse_us)
                                              and self.pulse_us > 0):
            raise ProjectorError(f'pulse_us must be > 0 [us] or None, got {self.pulse_us!r}')
        if self.image is not None:
            img = np.array(self.image, dtype=np.float32)
            if img.ndim not in (2, 3) or not np.all(np.isfinite(img)) or img.min() < 0:
                raise ProjectorError('image must be a finite, non-negative (lines, samples[, '
                                     'bands]) array')
            img.setflags(write=False)
            object.__setattr__(self, 'image', img)
        object.__setattr__(self, 'image_digest', _image_digest(self.image))

    def validate(self, calib):
        """Raise :class:`ProjectorError` unless ``calib``'s rig can show this state."""
        if self.mode not in calib.projector_modes:
            raise ProjectorError(f"rig '{calib.name}' supports projector modes "
                                 f'{calib.projector_modes}, not {self.mode!r}')
        if self.band is not None and self.band not in calib.band_names:
            raise ProjectorError(f"rig '{calib.name}' has no band {self.band!r} "
                                 f'(bands: {", ".join(calib.band_names)})')
        flood = calib.illumination.kind == 'flood'
        if flood and self.mode == 'FLASH' and self.band is None:
            raise ProjectorError(f"rig '{calib.name}' floods through one band filter at a "
                                 'time: FLASH needs a band')
        if flood and self.mode == 'FLASH' and self.pulse_us is None \
                and calib.illumination.flash_duration_us is None:
            raise ProjectorError(f"rig '{calib.name}' has no chopper: FLASH needs pulse_us")
        if self.image is not None:
            lines, samples = calib.scan.lines, calib.scan.samples_per_line
            if self.image.shape[:2] != (lines, samples):
                raise ProjectorError(f'image must be ({lines}, {samples}[, bands]), got '
                                     f'{self.image.shape}')
            if self.image.ndim == 3 and self.image.shape[2] != len(calib.bands):
                raise ProjectorError(f'image has {self.image.shape[2]} planes, rig has '
                                     f'{len(calib.bands)} bands')
        if self.mode == 'FLASH' and self.pulse_us is not None:
            period = frame_period_us(calib, self)
            if self.pulse_us > period:
                raise ProjectorError(f'pulse_us {self.pulse_us} exceeds the frame period '
                                     f'{period} us')
        return self

    def key(self):
        """Hashable identity of the state (the image by digest)."""
        return (self.mode, self.band, float(self.power), self.pulse_us, self.image_digest)

    def as_dict(self):
        """Return a JSON-friendly dict (the image by digest)."""
        d = asdict(self)
        d.pop('image', None)
        return d


@dataclass(frozen=True)
class IlluminationParams:
    """Source and ambient constants of the virtual rig (sources in ``docs/physics.md``).

    ``laser_power_mw``: optical power of a band's laser at power 1 × ``band.power`` [mW];
    ``spot_samples`` / ``spot_lines``: spot size in projector pixels; ``flood_intensity_w_sr``:
    radiant intensity of the lab flood source through one band filter at power 1 [W/sr];
    ``ambient_lm_per_w``: luminous efficacy used to turn ambient lux into W/m²;
    ``ambient_lux_scan`` / ``ambient_lux_flood``: default ambient illuminance [lx] of a
    laser rig (indoor room) and of the lab flood rig (dark lab).
    """

    laser_power_mw: float = 10.0
    spot_samples: float = 1.0
    spot_lines: float = 1.0
    flood_intensity_w_sr: float = 0.1
    ambient_lm_per_w: float = 250.0
    ambient_lux_scan: float = 300.0
    ambient_lux_flood: float = 1.0

    def __post_init__(self):
        for name in ('laser_power_mw', 'spot_samples', 'spot_lines', 'flood_intensity_w_sr',
                     'ambient_lm_per_w'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ProjectorError(f'IlluminationParams.{name} must be > 0, got {v!r}')
        for name in ('ambient_lux_scan', 'ambient_lux_flood'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ProjectorError(f'IlluminationParams.{name} must be >= 0, got {v!r}')

    def as_dict(self):
        """Return the parameters as a plain dict."""
        return asdict(self)


DEFAULT_ILLUMINATION = IlluminationParams()


def frame_period_us(calib, state):
    """Frame period [µs]: one chopper period for a flood FLASH, else the scan's vsync period."""
    il = calib.illumination
    if state.mode == 'FLASH' and il.kind == 'flood' and il.chopper_hz:
        return 1e6 / il.chopper_hz
    return float(calib.scan.frame_period_us)


def trigger_offsets_us(calib, state):
    """Trigger times [µs after the frame start] of one frame: [0] in SCAN / FLASH, [] OFF."""
    del calib
    return [] if state.mode == 'OFF' else [0.0]


def source_intensity_w_sr(calib, params=DEFAULT_ILLUMINATION):
    """Radiant intensity of the source at power 1, band power 1 [W/sr].

    Laser: the spot's power over its solid angle, ``P / (w h / (fx_p fy_p))``; flood:
    ``flood_intensity_w_sr``.
    """
    if calib.illumination.kind == 'flood':
        return float(params.flood_intensity_w_sr)
    omega = params.spot_samples * params.spot_lines / (calib.projector.fx * calib.projector.fy)
    return 1e-3 * params.laser_power_mw / omega


def default_ambient_lux(calib, params=DEFAULT_ILLUMINATION):
    """Return the default ambient illuminance [lx]: indoor for lasers, dark lab for floods."""
    if calib.illumination.kind == 'flood':
        return float(params.ambient_lux_flood)
    return float(params.ambient_lux_scan)


def ambient_irradiance_w_m2(lux, params=DEFAULT_ILLUMINATION):
    """Ambient irradiance [W/m²] from an illuminance [lx] (``lux / ambient_lm_per_w``)."""
    if lux < 0:
        raise ProjectorError(f'ambient illuminance must be >= 0 lx, got {lux!r}')
    return float(lux) / params.ambient_lm_per_w


def band_weights(calib, state):
    """Relative optical power per band (B,) float64: ``power · band.power`` for the bands on."""
    w = np.array([b.power for b in calib.bands], dtype=np.float64) * float(state.power)
    if state.mode == 'OFF':
        return np.zeros_like(w)
    if state.band is not None:
        w = np.where(np.array(calib.band_names) == state.band, w, 0.0)
    return w


def footprint_samples(render, calib, pixels=None):
    """Footprint of camera pixels in projector coordinates: ``(n_s, n_l)`` float64.

    ``n_s`` / ``n_l``: extent of a camera pixel along the fast axis [samples] and the slow
    axis [lines], ``|∂s/∂u| + |∂s/∂v|`` and ``|∂l/∂u| + |∂l/∂v|`` from finite differences of
    the render's projector coordinates (the smaller one-sided difference, so depth edges do
    not blow it up; the nominal ratio of focal lengths where no neighbour is lit or a
    difference exceeds 4× nominal). ``pixels``: flat indices (N,) or None (all lit pixels).
    """
    line = np.asarray(render.projector_line, dtype=np.float64)
    sample = np.asarray(render.projector_sample, dtype=np.float64)
    pc, pp = calib.camera, calib.projector
    if calib.scan.slow_axis == 'y':
        nom_s, nom_l = pp.fx / pc.fx, pp.fy / pc.fy
    else:
        nom_s, nom_l = pp.fy / pc.fx, pp.fx / pc.fy

    def one_sided(a, axis, nominal):
        fwd = np.full_like(a, np.nan)
        bwd = np.full_like(a, np.nan)
        if axis == 1:
            fwd[:, :-1] = a[:, 1:] - a[:, :-1]
            bwd[:, 1:] = fwd[:, :-1]
        else:
            fwd[:-1] = a[1:] - a[:-1]
            bwd[1:] = fwd[:-1]
        fa, ba = np.abs(fwd), np.abs(bwd)
        with np.errstate(invalid='ignore'):
            best = np.fmin(fa, ba)
            best = np.where(np.isfinite(best) & (best <= 4.0 * nominal), best, np.nan)
        return best

    # nominal partition of the footprint between the two camera axes
    ds_du = one_sided(sample, 1, nom_s)
    dl_dv = one_sided(line, 0, nom_l)
    ds_dv = one_sided(sample, 0, nom_s)
    dl_du = one_sided(line, 1, nom_l)
    n_s = np.where(np.isfinite(ds_du), ds_du, nom_s) + np.where(np.isfinite(ds_dv), ds_dv, 0.0)
    n_l = np.where(np.isfinite(dl_dv), dl_dv, nom_l) + np.where(np.isfinite(dl_du), dl_du, 0.0)
    if pixels is None:
        pixels = np.flatnonzero(render.lit)
    return n_s.reshape(-1)[pixels], n_l.reshape(-1)[pixels]


def line_coverage(line, n_lines, spot_lines=1.0):
    """Fraction of a pixel footprint covered by the pass of its nearest line (0–1).

    The footprint spans ``line ± n_lines/2`` [lines], the spot of line ``k = rint(line)``
    covers ``k ± spot_lines/2``; the overlap of the two intervals over ``n_lines``. The
    neighbouring line's pass (one line period later, within the refractory hold at default
    biases) is not simulated.
    """
    line = np.asarray(line, dtype=np.float64)
    n = np.maximum(np.asarray(n_lines, dtype=np.float64), 1e-9)
    k = np.rint(line)
    lo = np.maximum(line - 0.5 * n, k - 0.5 * spot_lines)
    hi = np.minimum(line + 0.5 * n, k + 0.5 * spot_lines)
    return np.clip(hi - lo, 0.0, None) / n


@dataclass(frozen=True)
class PixelPulses:
    """One light pulse per lit camera pixel and frame (arrays (N,), pixel order of ``pixels``).

    ``pixels`` int64 flat camera indices; ``start_us`` float64 pulse start after the frame
    start [µs]; ``duration_us`` float64 τ_p [µs]; ``irradiance_w_m2`` float64 (N, B) band
    irradiance during the pulse [W/m²]; ``overlap`` float64 spot/footprint fraction;
    ``nominal_scan_us`` float64 the scan time of the pixel centre (NaN for a flood).
    """

    pixels: np.ndarray
    start_us: np.ndarray
    duration_us: np.ndarray
    irradiance_w_m2: np.ndarray
    overlap: np.ndarray
    nominal_scan_us: np.ndarray


def pixel_pulses(render, calib, state, pixels=None, params=DEFAULT_ILLUMINATION):
    """Light pulses of one frame for the lit camera pixels (:class:`PixelPulses`).

    ``pixels``: flat camera indices to compute (default all lit pixels; unlit ones get no
    light). OFF mode: zero irradiance and zero duration.
    """
    state.validate(calib)
    lit_flat = render.lit.reshape(-1)
    if pixels is None:
        pixels = np.flatnonzero(lit_flat)
    pixels = np.asarray(pixels, dtype=np.int64)
    n = pixels.size
    nb = len(calib.bands)
    geometry = render.irradiance_geometry().reshape(-1)[pixels].astype(np.float64)
    w = band_weights(calib, state)
    gain = np.ones((n, nb))
    if state.image is not None:
        g = np.asarray(projected_gain(render, state.image)).reshape(n_flat(render), -1)
        gain = np.broadcast_to(g[pixels].astype(np.float64), (n, nb))
    flood = calib.illumination.kind == 'flood'
    j = source_intensity_w_sr(calib, params)
    scan = calib.scan
    if flood:
        overlap = np.ones(n)
        start = np.zeros(n)
        duration = state.pulse_us or calib.illumination.flash_duration_us or 0.0
        duration = np.full(n, float(duration))
        nominal = np.full(n, np.nan)
    else:
        n_s, n_l = footprint_samples(render, calib, pixels)
        line = render.projector_line.reshape(-1)[pixels].astype(np.float64)
        sample = render.projector_sample.reshape(-1)[pixels].astype(np.float64)
        overlap = (np.minimum(1.0, params.spot_samples / n_s)
                   * line_coverage(line, n_l, params.spot_lines))
        nominal = cal.scan_time_us(scan, line, sample)
        if state.pulse_us is not None:
            duration = np.full(n, float(state.pulse_us))
        else:
            duration = np.maximum(n_s, params.spot_samples) * cal.sample_dwell_us(scan, sample)
        start = nominal - 0.5 * duration
    e = j * geometry[:, None] * overlap[:, None] * w[None, :] * gain
    if state.mode == 'OFF':
        duration = np.zeros(n)
        e = np.zeros((n, nb))
    lit_here = lit_flat[pixels]
    e = np.where(lit_here[:, None], e, 0.0)
    return PixelPulses(pixels=pixels, start_us=np.maximum(start, 0.0), duration_us=duration,
                       irradiance_w_m2=e, overlap=overlap, nominal_scan_us=nominal)


def n_flat(render):
    """Return the number of camera pixels of a render (H·W)."""
    return int(render.depth.size)


def projected_gain(render, image):
    """Projected-image gain per camera pixel (H, W[, B]); 0 where not lit (scenes helper)."""
    from evspec_driver.core import scenes
    return scenes.projected_image_gain(render, image)
