"""Spectra of the virtual rig: material reflectances, sensor QE, sources, band integration.

All spectra span 400–1000 nm; :data:`WAVELENGTHS_NM` is the default 1 nm grid. Every
reflectance function accepts arbitrary wavelengths (float64 array [nm]) and returns the
diffuse (Lambertian) reflectance factor in [0, 1] as float64 of the same shape.

Materials are registered by name with a stable integer id (:data:`MATERIALS`); id 0 means
"no surface". Sources of the data (see ``docs/rig_model.md``):

- ``leaf``, ``leaf_light``, ``leaf_dark``: a smooth parametric leaf model
  (:class:`LeafParams`: carotenoid/chlorophyll-shaped visible part with a green peak and a
  675 nm chlorophyll dip, logistic red edge, NIR plateau, 970 nm water dip) whose default
  parameters were least-squares fitted to DESIGN §5's green leaf (0.04 / 0.15 / 0.045 / 0.13 /
  0.42 / 0.44 at 450 / 550 / 650 / 700 / 750 / 850 nm; within ±0.002).
- ``bark``: a smooth power-law rise (0.04 → 0.33 from 400 to 1000 nm) with no red edge.
- ``checker_01`` … ``checker_24``: the 24 ColorChecker Classic patches from colour-science's
  ``SDS_COLOURCHECKERS['ColorChecker N Ohta']`` (N. Ohta's measurements, 380–780 nm, 5 nm),
  linearly interpolated; above 780 nm there is no published data in that set and the value at
  780 nm is held (so NIR bands on the chart are not physical).
- ``reference_99`` (a flat 99 % Spectralon-like panel), ``foam``, ``plaster``, ``wood``,
  ``cork``, ``plastic``, ``wall``, ``metal``, ``soil``, ``black``: smooth representative
  curves shaped by hand after typical published spectra (not measurements).

Sensor QE is a replaceable two-column CSV (``config/sensor_qe_gen3.csv``, an approximate
digitised shape of a Gen3-class curve). The halogen source is a Planck blackbody.

Pure numpy (colour-science is imported lazily, only for the ColorChecker patches).
"""

import csv
import functools
import math
from dataclasses import dataclass

import numpy as np

from evspec_driver.core.calibration import find_config_file

__all__ = [
    'WAVELENGTHS_NM', 'SpectraError', 'Material', 'LeafParams', 'LEAF_GREEN', 'LEAF_LIGHT',
    'LEAF_DARK', 'MATERIALS', 'CHECKER_ID_BASE', 'COLORCHECKER_PATCH_NAMES', 'LABEL_BACKGROUND',
    'LABEL_LEAF', 'LABEL_BRANCH', 'material', 'material_id', 'material_names',
    'max_material_id', 'reflectance', 'leaf_reflectance', 'bark_reflectance',
    'colorchecker_reflectance', 'QECurve', 'load_qe', 'default_qe', 'blackbody_spectrum',
    'source_spectrum', 'gaussian_band_weights', 'band_reflectance', 'band_response',
    'material_band_table',
]

WAVELENGTHS_NM = np.arange(400.0, 1001.0, 1.0)
"""Default wavelength grid [nm], 400–1000 nm at 1 nm (601 values, float64)."""

LABEL_BACKGROUND = 0
LABEL_LEAF = 1
LABEL_BRANCH = 2

CHECKER_ID_BASE = 100
"""Material id of ColorChecker patch ``i`` (1-based, row-major from dark skin) is
``CHECKER_ID_BASE + i``."""

COLORCHECKER_PATCH_NAMES = (
    'dark skin', 'light skin', 'blue sky', 'foliage', 'blue flower', 'bluish green',
    'orange', 'purplish blue', 'moderate red', 'purple', 'yellow green', 'orange yellow',
    'blue', 'green', 'red', 'yellow', 'magenta', 'cyan',
    'white 9.5 (.05 D)', 'neutral 8 (.23 D)', 'neutral 6.5 (.44 D)', 'neutral 5 (.70 D)',
    'neutral 3.5 (1.05 D)', 'black 2 (1.5 D)')
"""Patch names in colour-science's ``ColorChecker N Ohta`` order (row-major, 4 × 6)."""

COLORCHECKER_DATASET = 'ColorChecker N Ohta'
_HC_NM = 1239.841984  # h·c / e [eV·nm]: responsivity [A/W] = QE · λ[nm] / 1239.84


class SpectraError(ValueError):
    """Unknown material, bad QE table, or a missing optional dependency."""


@dataclass(frozen=True)
class Material:
    """A registered material.

    Stable ``id`` (uint16, 0 = none), ``name``, default ``label`` (0 background, 1 leaf,
    2 branch), a one-line ``description`` and its data ``source``.
    """

    id: int
    name: str
    label: int
    description: str
    source: str


@dataclass(frozen=True)
class LeafParams:
    """Parameters of the parametric leaf model (:func:`leaf_reflectance`).

    ``base``: visible floor; ``green_peak``/``green_width_nm``: Gaussian green bump at 552 nm;
    ``red_edge_nm``/``red_edge_width_nm``: logistic red edge centre and scale; ``nir``:
    plateau at 800 nm; ``nir_slope``: change per 100 nm; ``chlorophyll_dip``: relative depth
    of the 675 nm absorption; ``water_dip``: relative depth of the 970 nm water band.
    """

    base: float = 0.0328
    green_peak: float = 0.1173
    green_width_nm: float = 44.85
    red_edge_nm: float = 714.9
    red_edge_width_nm: float = 12.80
    nir: float = 0.4425
    nir_slope: float = -0.005
    chlorophyll_dip: float = 0.35
    water_dip: float = 0.12


LEAF_GREEN = LeafParams()
LEAF_LIGHT = LeafParams(base=0.040, green_peak=0.16, red_edge_nm=708.0, nir=0.48)
LEAF_DARK = LeafParams(base=0.028, green_peak=0.075, red_edge_nm=720.0, nir=0.40)


def _wl(wavelength_nm):
    return np.asarray(wavelength_nm, dtype=np.float64)


def _logistic(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def leaf_reflectance(wavelength_nm, params=LEAF_GREEN):
    """Parametric leaf reflectance at ``wavelength_nm`` (float64 array [nm]) → same shape."""
    p = params
    w = _wl(wavelength_nm)
    vis = p.base + p.green_peak * np.exp(-0.5 * ((w - 552.0) / p.green_width_nm) ** 2)
    vis = vis * (1.0 - p.chlorophyll_dip * np.exp(-0.5 * ((w - 675.0) / 14.0) ** 2))
    edge = _logistic((w - p.red_edge_nm) / p.red_edge_width_nm)
    nir = p.nir + p.nir_slope * (w - 800.0) / 100.0
    water = 1.0 - p.water_dip * np.exp(-0.5 * ((w - 970.0) / 25.0) ** 2)
    return (vis * (1.0 - edge) + nir * edge) * water


def bark_reflectance(wavelength_nm):
    """Bark: smooth monotone rise 0.035 + 0.30·x^1.3, x = (λ − 400)/600; no red edge."""
    x = np.clip((_wl(wavelength_nm) - 400.0) / 600.0, 0.0, None)
    return 0.035 + 0.30 * x ** 1.3


@functools.lru_cache(maxsize=1)
def _colorchecker_table():
    """(wavelengths (81,), values (24, 81)) from colour-science, 380–780 nm, 5 nm."""
    import warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            import colour
    except ImportError as exc:  # pragma: no cover - colour-science is a dependency
        raise SpectraError('the ColorChecker spectra need colour-science '
                           '(pip install colour-science)') from exc
    sds = colour.SDS_COLOURCHECKERS[COLORCHECKER_DATASET]
    names = tuple(sds.keys())
    if names != COLORCHECKER_PATCH_NAMES:
        raise SpectraError(f"colour-science '{COLORCHECKER_DATASET}' patch names changed: "
                           f'{names}')
    wl = np.asarray(sds[names[0]].wavelengths, dtype=np.float64)
    values = np.stack([np.asarray(sds[n].values, dtype=np.float64) for n in names])
    return wl, values


def colorchecker_reflectance(patch, wavelength_nm):
    """Reflectance of ColorChecker patch ``patch`` (1–24) at ``wavelength_nm``.

    Linear interpolation of Ohta's data; values below 380 / above 780 nm are held constant.
    """
    if not 1 <= int(patch) <= 24:
        raise SpectraError(f'ColorChecker patch must be 1..24, got {patch!r}')
    wl, values = _colorchecker_table()
    return np.interp(_wl(wavelength_nm), wl, values[int(patch) - 1])


def _smooth_step(w, centre, width):
    return _logistic((w - centre) / width)


# name -> (id, label, description, source, function(wl) -> reflectance)
_REGISTRY = {}


def _register(mid, name, label, description, source, func):
    _REGISTRY[name] = (Material(mid, name, label, description, source), func)


_HAND = 'representative smooth curve shaped after typical published spectra (not measured)'
_register(1, 'reference_99', LABEL_BACKGROUND, '99 % diffuse reference panel (Spectralon-like)',
          'flat 0.99 by definition', lambda w: np.full_like(_wl(w), 0.99))
_register(2, 'leaf', LABEL_LEAF, 'green leaf (DESIGN §5 values)',
          'parametric leaf model fitted to DESIGN §5', lambda w: leaf_reflectance(w, LEAF_GREEN))
_register(3, 'bark', LABEL_BRANCH, 'branch bark: smooth rise, no red edge', _HAND,
          bark_reflectance)
_register(4, 'foam', LABEL_BACKGROUND, 'white polymer foam, slightly yellowish', _HAND,
          lambda w: 0.76 + 0.12 * _smooth_step(_wl(w), 450.0, 25.0))
_register(5, 'plaster', LABEL_BACKGROUND, 'white gypsum plaster', _HAND,
          lambda w: 0.80 + 0.10 * _smooth_step(_wl(w), 430.0, 30.0)
          - 0.04 * np.exp(-0.5 * ((_wl(w) - 980.0) / 30.0) ** 2))
_register(6, 'wood', LABEL_BACKGROUND, 'light untreated wood (pine/birch plywood)', _HAND,
          lambda w: 0.17 + 0.40 * _smooth_step(_wl(w), 560.0, 45.0)
          + 0.08 * np.clip((_wl(w) - 700.0) / 300.0, 0.0, None))
_register(7, 'cork', LABEL_BACKGROUND, 'cork board', _HAND,
          lambda w: 0.07 + 0.36 * _smooth_step(_wl(w), 640.0, 60.0))
_register(8, 'plastic', LABEL_BACKGROUND, 'blue dyed plastic (NIR-transparent dye)', _HAND,
          lambda w: 0.05 + 0.30 * np.exp(-0.5 * ((_wl(w) - 460.0) / 35.0) ** 2)
          + 0.55 * _smooth_step(_wl(w), 720.0, 15.0))
_register(9, 'wall', LABEL_BACKGROUND, 'matte grey painted wall', _HAND,
          lambda w: 0.42 + 0.04 * (_wl(w) - 400.0) / 600.0)
_register(10, 'metal', LABEL_BACKGROUND, 'dull steel wire (diffuse approximation)', _HAND,
          lambda w: 0.45 + 0.10 * (_wl(w) - 400.0) / 600.0)
_register(11, 'soil', LABEL_BACKGROUND, 'dry brown soil', _HAND,
          lambda w: 0.06 + 0.22 * np.clip((_wl(w) - 400.0) / 600.0, 0.0, None) ** 0.9)
_register(12, 'black', LABEL_BACKGROUND, 'black matte (velvet / chart frame)', _HAND,
          lambda w: np.full_like(_wl(w), 0.03))
_register(13, 'leaf_light', LABEL_LEAF, 'young, lighter green leaf',
          'parametric leaf model (LEAF_LIGHT)', lambda w: leaf_reflectance(w, LEAF_LIGHT))
_register(14, 'leaf_dark', LABEL_LEAF, 'old, darker green leaf',
          'parametric leaf model (LEAF_DARK)', lambda w: leaf_reflectance(w, LEAF_DARK))
for _i, _pname in enumerate(COLORCHECKER_PATCH_NAMES, start=1):
    _register(CHECKER_ID_BASE + _i, f'checker_{_i:02d}', LABEL_BACKGROUND,
              f'ColorChecker patch {_i}: {_pname}',
              f"colour-science SDS_COLOURCHECKERS['{COLORCHECKER_DATASET}'] (Ohta), "
              '380-780 nm, held constant above 780 nm',
              functools.partial(lambda w, patch: colorchecker_reflectance(patch, w), patch=_i))

MATERIALS = {name: entry[0] for name, entry in _REGISTRY.items()}
"""Registered materials by name (dict name → :class:`Material`), in id order."""
_BY_ID = {m.id: m for m in MATERIALS.values()}


def material(name_or_id):
    """Return the :class:`Material` called ``name_or_id`` (str) or with that id (int)."""
    if isinstance(name_or_id, Material):
        return name_or_id
    if isinstance(name_or_id, (int, np.integer)) and not isinstance(name_or_id, bool):
        try:
            return _BY_ID[int(name_or_id)]
        except KeyError:
            raise SpectraError(f'no material with id {name_or_id}') from None
    try:
        return MATERIALS[name_or_id]
    except KeyError:
        raise SpectraError(f"unknown material {name_or_id!r} (known: "
                           f"{', '.join(MATERIALS)})") from None


def material_id(name):
    """Integer id of material ``name``."""
    return material(name).id


def material_names():
    """Names of all registered materials, in id order."""
    return tuple(MATERIALS)


def max_material_id():
    return max(_BY_ID)


def reflectance(name_or_id, wavelength_nm=None):
    """Return a material's reflectance at ``wavelength_nm`` [nm] (None: WAVELENGTHS_NM).

    Float64 array of the shape of ``wavelength_nm``.
    """
    m = material(name_or_id)
    if wavelength_nm is None:
        wavelength_nm = WAVELENGTHS_NM
    return np.asarray(_REGISTRY[m.name][1](_wl(wavelength_nm)), dtype=np.float64)


# ---------------------------------------------------------------------------------------
# sensor QE and sources


@dataclass(frozen=True)
class QECurve:
    """Sensor quantum efficiency table.

    ``wavelength_nm`` ascending, ``qe`` [electrons per photon], both tuples; ``source`` =
    the file it came from.
    """

    wavelength_nm: tuple
    qe: tuple
    source: str = ''

    def __call__(self, wavelength_nm):
        """QE at ``wavelength_nm`` (linear interpolation, end values held)."""
        return np.interp(_wl(wavelength_nm), np.asarray(self.wavelength_nm),
                         np.asarray(self.qe))


def load_qe(name_or_path='sensor_qe_gen3'):
    """Load a QE table (CSV ``wavelength_nm,qe``; ``#`` comments) by config name or path."""
    path = find_config_file(name_or_path, suffixes=('.csv',))
    if path is None:
        raise SpectraError(f'QE table {name_or_path!r} not found (by path or in config/)')
    wl, qe = [], []
    with open(path, newline='') as f:
        rows = [r for r in csv.reader(line for line in f if not line.lstrip().startswith('#'))
                if r]
    if not rows or [c.strip() for c in rows[0]] != ['wavelength_nm', 'qe']:
        raise SpectraError(f"QE table '{path}': first row must be 'wavelength_nm,qe'")
    for i, r in enumerate(rows[1:], start=2):
        try:
            wl.append(float(r[0]))
            qe.append(float(r[1]))
        except (ValueError, IndexError):
            raise SpectraError(f"QE table '{path}': bad row {i}: {r}") from None
    if len(wl) < 2 or np.any(np.diff(wl) <= 0) or min(qe) < 0 or max(qe) > 1:
        raise SpectraError(f"QE table '{path}': need >= 2 rows, wavelength ascending, "
                           '0 <= qe <= 1')
    return QECurve(tuple(wl), tuple(qe), str(path))


@functools.lru_cache(maxsize=1)
def default_qe():
    """Return the shipped QE table (``config/sensor_qe_gen3.csv``), cached."""
    return load_qe('sensor_qe_gen3')


def blackbody_spectrum(wavelength_nm, temperature_k=3000.0):
    """Return the Planck spectral radiance at ``temperature_k``, relative.

    Normalised to 1 at its maximum over 400–1000 nm (dimensionless, float64, shape of
    ``wavelength_nm``).
    """
    c2 = 1.438776877e7  # second radiation constant [nm·K]

    def planck(w):
        return w ** -5.0 / np.expm1(c2 / (w * temperature_k))

    peak_nm = min(max(2.897771955e6 / temperature_k, 400.0), 1000.0)  # Wien
    return planck(_wl(wavelength_nm)) / planck(np.float64(peak_nm))


def source_spectrum(kind, wavelength_nm, temperature_k=3000.0):
    """Return a relative source spectrum at ``wavelength_nm``.

    ``'halogen'`` → :func:`blackbody_spectrum`; ``'laser'`` and ``'flat'`` → ones (a laser's
    line shape is the band itself).
    """
    if kind == 'halogen':
        return blackbody_spectrum(wavelength_nm, temperature_k)
    if kind in ('laser', 'flat'):
        return np.ones_like(_wl(wavelength_nm))
    raise SpectraError(f"source kind must be 'halogen', 'laser' or 'flat', got {kind!r}")


# ---------------------------------------------------------------------------------------
# band integration


def gaussian_band_weights(wavelength_nm, bandwidth_nm, samples=241):
    """Integration grid and normalised weights of a Gaussian band (FWHM ``bandwidth_nm``).

    Returns ``(grid_nm, weights)``, float64 (samples,), grid over ±3 FWHM, weights summing
    to 1.
    """
    sigma = bandwidth_nm / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    grid = np.linspace(wavelength_nm - 3.0 * bandwidth_nm, wavelength_nm + 3.0 * bandwidth_nm,
                       samples)
    w = np.exp(-0.5 * ((grid - wavelength_nm) / sigma) ** 2)
    return grid, w / w.sum()


def band_reflectance(name_or_id, wavelength_nm, bandwidth_nm):
    """Return the band-averaged reflectance ∫G·R / ∫G over a Gaussian band (float).

    G has FWHM ``bandwidth_nm``. This is the ground truth a spectral measurement is scored
    against.
    """
    grid, w = gaussian_band_weights(wavelength_nm, bandwidth_nm)
    return float(np.sum(w * reflectance(name_or_id, grid)))


def band_response(name_or_id, wavelength_nm, bandwidth_nm, source='flat',
                  source_temperature_k=3000.0, qe=None):
    """Return the photocurrent per watt of band power reaching the surface [A/W].

    ``∫ G·S·R·QE·λ/1239.84 dλ / ∫ G·S dλ`` with G the Gaussian band, S the source spectrum
    (``source``: 'flat', 'laser' or 'halogen' at ``source_temperature_k``), R the material
    reflectance and QE the sensor table (``qe``: a :class:`QECurve`, None = the shipped
    one). Geometry (cosθ/d², optics) multiplies this outside.
    """
    qe = default_qe() if qe is None else qe
    grid, w = gaussian_band_weights(wavelength_nm, bandwidth_nm)
    s = w * source_spectrum(source, grid, source_temperature_k)
    resp = reflectance(name_or_id, grid) * qe(grid) * grid / _HC_NM
    return float(np.sum(s * resp) / np.sum(s))


@functools.lru_cache(maxsize=32)
def _material_band_table(bands, quantity, source, source_temperature_k, qe):
    n = max_material_id() + 1
    table = np.zeros((n, len(bands)), dtype=np.float32)
    for m in MATERIALS.values():
        for j, b in enumerate(bands):
            if quantity == 'reflectance':
                table[m.id, j] = band_reflectance(m.id, b.wavelength_nm, b.bandwidth_nm)
            else:
                table[m.id, j] = band_response(m.id, b.wavelength_nm, b.bandwidth_nm, source,
                                               source_temperature_k, qe)
    table.setflags(write=False)
    return table


def material_band_table(bands, quantity='reflectance', source='flat',
                        source_temperature_k=3000.0, qe=None):
    """Lookup table (max_material_id + 1, n_bands) float32 of a band quantity per material id.

    ``bands``: sequence of objects with ``wavelength_nm`` and ``bandwidth_nm`` (e.g.
    ``Calibration.bands``); ``quantity``: ``'reflectance'`` (:func:`band_reflectance`) or
    ``'response'`` (:func:`band_response` [A/W]). Row 0 (no surface) and unused ids are 0.
    Index it with a material-id image: ``table[render.material_id]`` → (H, W, B). Cached,
    read-only.
    """
    if quantity not in ('reflectance', 'response'):
        raise SpectraError(f"quantity must be 'reflectance' or 'response', got {quantity!r}")
    qe = default_qe() if qe is None else qe
    key = tuple(_BandKey(float(b.wavelength_nm), float(b.bandwidth_nm)) for b in bands)
    temp = float(source_temperature_k) if source_temperature_k is not None else 3000.0
    return _material_band_table(key, quantity, source, temp, qe)


@dataclass(frozen=True)
class _BandKey:
    wavelength_nm: float
    bandwidth_nm: float
