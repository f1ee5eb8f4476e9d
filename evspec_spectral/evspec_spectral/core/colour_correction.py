"""Colour correction (white balance, monotone per-channel curve) and CIE 1976 colour error.

Conventions of every ΔE this package reports:

- Ground truth: the 24 patches of the ColorChecker Classic (N. Ohta's spectral data, the
  same as the virtual rig's ``checker_01`` … ``checker_24``), CIE XYZ under illuminant D65
  with the CIE 1931 2° standard observer (colour-science ``sd_to_XYZ``), then CIE L*a*b*
  with the D65 white point.
- Estimate: the three band reflectances (R, G, B bands — 638 / 520 / 450 nm lasers on the
  portable rig) taken as **linear sRGB** (D65), converted to XYZ with the sRGB matrix, then
  to L*a*b*. Mean CIE 1976 ΔE*ab over all 24 patches.
- The "ideal" bound feeds the exact band reflectances through the same conversion:
  ≈ 8.0 — three narrow laser lines cannot reproduce the patches' colours exactly.

Corrections, both fitted on the six grey patches (19 – 24) against their known band
reflectance:

- **white balance**: one gain per channel, least squares through the origin;
- **curve**: a monotone per-channel map (isotonic regression on the greys, piecewise linear
  in log–log between the knots, power-law extrapolation with the end slopes clamped to
  [0.25, 4]); it linearises the compressive response of the pixel near saturation.

:class:`ColourCalibration` stores both (plus the sweep conditions they were fitted under)
as the YAML file ``spectral_node`` loads (parameter ``colour_calibration``). The format is
documented in the package README. colour-science is imported lazily. Pure numpy + PyYAML.
"""

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

GREY_PATCHES = (19, 20, 21, 22, 23, 24)
ILLUMINANT = 'D65'
OBSERVER = 'CIE 1931 2 Degree Standard Observer'
FORMAT = 'evspec_colour_calibration'
VERSION = 1
STAGES = ('raw', 'wb', 'curve')
SLOPE_LIMITS = (0.25, 4.0)
FLOOR = 1e-4


class CalibrationFileError(ValueError):
    """A colour calibration file that cannot be read; the message names file and key."""


def _colour():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        import colour
    return colour


@functools.lru_cache(maxsize=1)
def chart_reference():
    """Return (Lab (24, 3), XYZ (24, 3) in [0, 1]) of the ColorChecker, D65 / CIE 1931 2°."""
    colour = _colour()
    sds = colour.SDS_COLOURCHECKERS['ColorChecker N Ohta']
    cmfs = colour.MSDS_CMFS[OBSERVER]
    illuminant = colour.SDS_ILLUMINANTS[ILLUMINANT]
    xyz = np.array([colour.sd_to_XYZ(sd, cmfs, illuminant) / 100.0 for sd in sds.values()])
    lab = colour.XYZ_to_Lab(xyz, _white_point())
    xyz.setflags(write=False)
    lab.setflags(write=False)
    return lab, xyz


def _white_point():
    colour = _colour()
    return colour.CCS_ILLUMINANTS[OBSERVER][ILLUMINANT]


def lab_from_linear_srgb(rgb):
    """CIE L*a*b* (…, 3) of linear sRGB values (…, 3) (D65 white)."""
    colour = _colour()
    matrix = colour.RGB_COLOURSPACES['sRGB'].matrix_RGB_to_XYZ
    xyz = np.asarray(rgb, dtype=np.float64) @ np.asarray(matrix).T
    return colour.XYZ_to_Lab(xyz, _white_point())


def delta_e_1976(lab, lab_reference):
    """CIE 1976 ΔE*ab per row: Euclidean distance in L*a*b*."""
    return np.linalg.norm(np.asarray(lab, np.float64) - np.asarray(lab_reference, np.float64),
                          axis=-1)


def grey_reflectance(wavelength_nm, bandwidth_nm):
    """Known band reflectance (6,) of the grey patches 19–24 in a band (Gaussian average)."""
    from evspec_driver.core import spectra
    return np.array([spectra.band_reflectance(f'checker_{i:02d}', wavelength_nm, bandwidth_nm)
                     for i in GREY_PATCHES])


def isotonic_increasing(y, weights=None):
    """Pool-adjacent-violators: the non-decreasing sequence closest to ``y`` (least squares)."""
    y = np.asarray(y, dtype=np.float64)
    w = np.ones_like(y) if weights is None else np.asarray(weights, dtype=np.float64)
    values, sizes, wsum = [], [], []
    for value, weight in zip(y, w):
        values.append(value)
        wsum.append(weight)
        sizes.append(1)
        while len(values) > 1 and values[-2] > values[-1]:
            total = wsum[-2] + wsum[-1]
            merged = (values[-2] * wsum[-2] + values[-1] * wsum[-1]) / total
            size = sizes[-2] + sizes[-1]
            values[-2:], wsum[-2:], sizes[-2:] = [merged], [total], [size]
    return np.repeat(values, sizes)


@dataclass(frozen=True)
class ChannelCurve:
    """A monotone map measured → reflectance through knots ``x``, ``y`` (both increasing).

    Piecewise linear in log–log between the knots; beyond them a power law with the end
    segment's exponent clamped to :data:`SLOPE_LIMITS`. No knots = identity.
    """

    x: tuple = ()
    y: tuple = ()

    def __call__(self, values):
        """Map values (any shape) → corrected values (float32); NaN stays NaN."""
        v = np.asarray(values, dtype=np.float64)
        if len(self.x) < 2:
            scale = self.y[0] / self.x[0] if len(self.x) == 1 else 1.0
            return (v * scale).astype(np.float32)
        lx, ly = np.log(self.x), np.log(self.y)
        lv = np.log(np.maximum(v, FLOOR))
        out = np.interp(lv, lx, ly)
        s0 = np.clip((ly[1] - ly[0]) / (lx[1] - lx[0]), *SLOPE_LIMITS)
        s1 = np.clip((ly[-1] - ly[-2]) / (lx[-1] - lx[-2]), *SLOPE_LIMITS)
        out = np.where(lv < lx[0], ly[0] + s0 * (lv - lx[0]), out)
        out = np.where(lv > lx[-1], ly[-1] + s1 * (lv - lx[-1]), out)
        result = np.exp(out)
        return np.where(np.isfinite(v), result, np.nan).astype(np.float32)


def fit_curve(measured, target):
    """Fit a :class:`ChannelCurve` through (measured, target) points (e.g. the 6 greys).

    Points with a non-finite or non-positive value are ignored; the targets are made
    non-decreasing in the measured value (isotonic regression), equal measured values are
    merged. Fewer than two usable points give a pure gain (or the identity).
    """
    m = np.asarray(measured, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    ok = np.isfinite(m) & np.isfinite(t) & (m > 0) & (t > 0)
    m, t = m[ok], t[ok]
    if m.size == 0:
        return ChannelCurve()
    order = np.argsort(m)
    m, t = m[order], isotonic_increasing(t[order])
    xs, ys = [], []
    for value in np.unique(m):
        xs.append(float(value))
        ys.append(float(np.mean(t[m == value])))
    # strictly increasing knots in y as well (equal y → keep the first)
    keep_x, keep_y = [xs[0]], [ys[0]]
    for x, y in zip(xs[1:], ys[1:]):
        if y > keep_y[-1] * (1 + 1e-9):
            keep_x.append(x)
            keep_y.append(y)
    return ChannelCurve(tuple(keep_x), tuple(keep_y))


def fit_white_balance(measured, target):
    """Least-squares gain through the origin: argmin_g Σ (g·measured − target)² (finite)."""
    m = np.asarray(measured, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    ok = np.isfinite(m) & np.isfinite(t)
    denominator = float(np.sum(m[ok] ** 2))
    return float(np.sum(m[ok] * t[ok]) / denominator) if denominator > 0 else 1.0


@dataclass(frozen=True)
class ChannelCalibration:
    """White-balance gain and curve of one band."""

    name: str
    wavelength_nm: float
    bandwidth_nm: float
    white_balance: float = 1.0
    curve: ChannelCurve = ChannelCurve()


@dataclass
class ColourCalibration:
    """Colour correction of a sweep set-up: per-band white balance and curve + conditions.

    ``sweep_bias``, ``method``, ``operating_biases`` and ``bias_codes_per_decade`` record
    what the fit was made under (spectral_node warns when a goal differs);
    ``reference_file``: the flat field (:class:`.normalise.ReferenceMap`, ``.npz``)
    resolved relative to the YAML; ``fitted_on``: free-form provenance (scene, patches,
    illuminant, figures).
    """

    channels: dict
    rig: str = ''
    sweep_bias: str = ''
    method: str = ''
    operating_biases: dict = field(default_factory=dict)
    bias_codes_per_decade: dict = field(default_factory=dict)
    panel_reflectance: float = 0.99
    reference_file: str = ''
    fitted_on: dict = field(default_factory=dict)
    source: str = ''

    def channel(self, name):
        """Return the :class:`ChannelCalibration` of a band, or None."""
        return self.channels.get(name)

    def apply(self, band_name, values, stage='curve'):
        """Correct one band's reflectance (any shape) at ``stage`` raw / wb / curve.

        A band without a calibration is returned unchanged.
        """
        if stage not in STAGES:
            raise ValueError(f'stage must be one of {STAGES}, got {stage!r}')
        values = np.asarray(values, dtype=np.float32)
        channel = self.channels.get(band_name)
        if channel is None or stage == 'raw':
            return values
        if stage == 'wb':
            return (values * np.float32(channel.white_balance)).astype(np.float32)
        return channel.curve(values)

    def reference_path(self):
        """Absolute path of the reference map, or None."""
        if not self.reference_file:
            return None
        path = Path(self.reference_file)
        if not path.is_absolute() and self.source:
            path = Path(self.source).parent / path
        return path

    def to_dict(self):
        """Return the YAML document as plain dicts / lists."""
        return {
            'format': FORMAT, 'version': VERSION, 'rig': self.rig,
            'sweep_bias': self.sweep_bias, 'method': self.method,
            'operating_biases': {k: int(v) for k, v in sorted(self.operating_biases.items())},
            'bias_codes_per_decade': {k: float(v) for k, v in
                                      sorted(self.bias_codes_per_decade.items())},
            'panel_reflectance': float(self.panel_reflectance),
            'reference_file': self.reference_file,
            'fitted_on': self.fitted_on,
            'channels': {
                name: {'wavelength_nm': float(c.wavelength_nm),
                       'bandwidth_nm': float(c.bandwidth_nm),
                       'white_balance': round(float(c.white_balance), 6),
                       'curve': {'x': [round(float(v), 6) for v in c.curve.x],
                                 'y': [round(float(v), 6) for v in c.curve.y]}}
                for name, c in self.channels.items()},
        }

    def save(self, path):
        """Write the calibration as YAML to ``path``."""
        text = ('# evspec colour calibration: spectral_node parameter colour_calibration\n'
                '# (format: evspec_spectral/README.md, "Colour calibration file")\n')
        text += yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        Path(path).write_text(text)
        self.source = str(path)

    @classmethod
    def load(cls, path):
        """Read a calibration YAML; :class:`CalibrationFileError` names the file and key."""
        path = Path(path)
        where = f'colour calibration file {str(path)!r}'
        try:
            doc = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as error:
            raise CalibrationFileError(f'{where}: {error}') from None
        if not isinstance(doc, dict) or doc.get('format') != FORMAT:
            raise CalibrationFileError(f'{where}: key \'format\' must be {FORMAT!r}')
        if doc.get('version') != VERSION:
            raise CalibrationFileError(f'{where}: key \'version\' must be {VERSION}')
        channels = {}
        raw_channels = doc.get('channels')
        if not isinstance(raw_channels, dict) or not raw_channels:
            raise CalibrationFileError(f'{where}: key \'channels\' must map band names to '
                                       'their correction')
        for name, entry in raw_channels.items():
            key = f'channels.{name}'
            try:
                curve = entry.get('curve') or {}
                x = tuple(float(v) for v in curve.get('x', ()))
                y = tuple(float(v) for v in curve.get('y', ()))
                if len(x) != len(y) or any(b <= a for a, b in zip(x, x[1:])) or \
                        any(b <= a for a, b in zip(y, y[1:])) or any(v <= 0 for v in x + y):
                    raise ValueError('curve x and y must be equally long, positive and '
                                     'strictly increasing')
                channels[str(name)] = ChannelCalibration(
                    name=str(name), wavelength_nm=float(entry['wavelength_nm']),
                    bandwidth_nm=float(entry.get('bandwidth_nm', 0.0)),
                    white_balance=float(entry.get('white_balance', 1.0)),
                    curve=ChannelCurve(x, y))
            except (AttributeError, KeyError, TypeError, ValueError) as error:
                raise CalibrationFileError(f'{where}: key {key!r}: {error}') from None
        return cls(channels=channels, rig=str(doc.get('rig', '')),
                   sweep_bias=str(doc.get('sweep_bias', '')), method=str(doc.get('method', '')),
                   operating_biases={str(k): int(v) for k, v in
                                     (doc.get('operating_biases') or {}).items()},
                   bias_codes_per_decade={str(k): float(v) for k, v in
                                          (doc.get('bias_codes_per_decade') or {}).items()},
                   panel_reflectance=float(doc.get('panel_reflectance', 0.99)),
                   reference_file=str(doc.get('reference_file') or ''),
                   fitted_on=doc.get('fitted_on') or {}, source=str(path))


def fit_colour_calibration(grey_values, bands, **conditions):
    """Fit a :class:`ColourCalibration` from the greys' measured values.

    ``grey_values``: dict band name → (6,) measured relative reflectance of patches 19–24;
    ``bands``: dict band name → (wavelength_nm, bandwidth_nm). ``conditions`` go to the
    calibration (``sweep_bias``, ``operating_biases``, ``rig`` …).
    """
    channels = {}
    for name, measured in grey_values.items():
        wavelength, bandwidth = bands[name]
        target = grey_reflectance(wavelength, bandwidth)
        channels[name] = ChannelCalibration(
            name=name, wavelength_nm=float(wavelength), bandwidth_nm=float(bandwidth),
            white_balance=fit_white_balance(measured, target),
            curve=fit_curve(measured, target))
    return ColourCalibration(channels=channels, **conditions)
