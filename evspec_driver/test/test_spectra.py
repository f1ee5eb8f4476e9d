"""Tests of the virtual rig's spectra (evspec_driver.core.spectra)."""

import warnings

import numpy as np
import pytest

from evspec_driver.core import calibration as cal
from evspec_driver.core import spectra
from evspec_driver.core.spectra import SpectraError

DESIGN_LEAF = {450: 0.04, 550: 0.15, 650: 0.045, 700: 0.13, 750: 0.42, 850: 0.44}


def test_grid():
    wl = spectra.WAVELENGTHS_NM
    assert wl[0] == 400.0 and wl[-1] == 1000.0 and np.all(np.diff(wl) == 1.0)


@pytest.mark.parametrize('wavelength_nm, expected', sorted(DESIGN_LEAF.items()))
def test_green_leaf_matches_design_values(wavelength_nm, expected):
    assert spectra.reflectance('leaf', wavelength_nm) == pytest.approx(expected, abs=0.01)
    # a 10 nm band average stays within the tolerance too
    band = spectra.band_reflectance('leaf', wavelength_nm, 10.0)
    assert band == pytest.approx(expected, abs=0.01)


def test_leaf_has_red_edge_and_bark_has_none():
    wl = spectra.WAVELENGTHS_NM
    leaf = spectra.reflectance('leaf', wl)
    bark = spectra.reflectance('bark', wl)
    # leaf: steep rise between 680 and 750 nm, 675 nm chlorophyll trough below 650 nm
    assert leaf[wl == 750][0] - leaf[wl == 700][0] > 0.2
    assert leaf[wl == 675][0] < leaf[wl == 650][0]
    # bark: smooth monotone rise, no step anywhere
    slope = np.diff(bark)
    assert np.all(slope > 0)
    assert slope.max() < 2.0 * np.median(slope)
    r = {w: float(spectra.reflectance('bark', w)) for w in (650, 700, 750)}
    assert (r[750] - r[700]) < 1.5 * (r[700] - r[650])
    assert r[750] - r[700] < 0.05
    assert np.all(np.abs(np.diff(slope)) < 1e-4)  # no kink


def test_leaf_variants_stay_leaves():
    for name in ('leaf_light', 'leaf_dark'):
        r = spectra.reflectance(name, [550, 675, 800])
        assert r[2] > 2.0 * r[0] and r[1] < r[0]
        assert spectra.material(name).label == spectra.LABEL_LEAF


def test_colorchecker_patches_from_colour_science():
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        import colour
    sds = colour.SDS_COLOURCHECKERS['ColorChecker N Ohta']
    assert len(sds) == 24
    assert tuple(sds.keys()) == spectra.COLORCHECKER_PATCH_NAMES
    checkers = [m for m in spectra.MATERIALS.values() if m.name.startswith('checker_')]
    assert len(checkers) == 24
    for i, name in enumerate(spectra.COLORCHECKER_PATCH_NAMES, start=1):
        m = spectra.material(f'checker_{i:02d}')
        assert m.id == spectra.CHECKER_ID_BASE + i and name in m.description
        sd = sds[name]
        for w in (450.0, 555.0, 640.0):
            assert spectra.reflectance(m.id, w) == pytest.approx(float(sd[w]), abs=1e-9)
        # above the data (780 nm) the last value is held
        assert spectra.reflectance(m.id, 900.0) == pytest.approx(float(sd[780.0]))
    # sanity of the data: white brighter than black everywhere
    white = spectra.reflectance('checker_19')
    black = spectra.reflectance('checker_24')
    assert np.all(white > 5 * black)


def test_registry_and_ranges():
    ids = [m.id for m in spectra.MATERIALS.values()]
    assert len(set(ids)) == len(ids) and 0 not in ids
    for name in ('reference_99', 'leaf', 'bark', 'foam', 'plaster', 'wood', 'cork',
                 'plastic'):
        m = spectra.material(name)
        assert spectra.material(m.id) is m and spectra.material_id(name) == m.id
    assert spectra.material('bark').label == spectra.LABEL_BRANCH
    assert spectra.material('leaf').label == spectra.LABEL_LEAF
    assert spectra.material('plaster').label == spectra.LABEL_BACKGROUND
    for m in spectra.MATERIALS.values():
        r = spectra.reflectance(m.id)
        assert r.shape == spectra.WAVELENGTHS_NM.shape
        assert np.all((r >= 0) & (r <= 1)), m.name
    assert np.allclose(spectra.reflectance('reference_99'), 0.99)
    with pytest.raises(SpectraError, match='unknown material'):
        spectra.material('unobtainium')
    with pytest.raises(SpectraError):
        spectra.material(9999)


def test_default_qe_table_shape():
    qe = spectra.default_qe()
    assert qe.source.endswith('sensor_qe_gen3.csv')
    curve = qe(spectra.WAVELENGTHS_NM)
    peak_wl = spectra.WAVELENGTHS_NM[np.argmax(curve)]
    assert 600 <= peak_wl <= 700 and 0.2 <= curve.max() <= 0.3
    assert qe(1000.0) == pytest.approx(0.05, abs=0.01)
    assert qe(1100.0) == qe(1000.0)  # end values held


def test_qe_table_is_replaceable(tmp_path):
    path = tmp_path / 'flat_qe.csv'
    path.write_text('# flat\nwavelength_nm,qe\n400,0.5\n1000,0.5\n')
    qe = spectra.load_qe(path)
    assert qe(777.0) == pytest.approx(0.5)
    r = spectra.band_response('reference_99', 700.0, 2.0, qe=qe)
    assert r == pytest.approx(0.99 * 0.5 * 700.0 / 1239.841984, rel=1e-4)
    bad = tmp_path / 'bad.csv'
    bad.write_text('lambda,eff\n400,0.1\n')
    with pytest.raises(SpectraError, match='wavelength_nm,qe'):
        spectra.load_qe(bad)
    bad.write_text('wavelength_nm,qe\n500,0.1\n400,0.2\n')
    with pytest.raises(SpectraError, match='ascending'):
        spectra.load_qe(bad)
    with pytest.raises(SpectraError, match='not found'):
        spectra.load_qe('no_such_table')


def test_halogen_is_a_3000k_blackbody():
    wl = spectra.WAVELENGTHS_NM
    s = spectra.blackbody_spectrum(wl, 3000.0)
    assert s.max() == pytest.approx(1.0, abs=1e-6)
    assert wl[np.argmax(s)] == pytest.approx(2.897771955e6 / 3000.0, abs=1.0)  # Wien
    assert np.all(np.diff(s[wl < 960]) > 0)
    # ratio of two wavelengths from Planck's law
    c2 = 1.438776877e7
    ratio = (500.0 / 800.0) ** -5 * np.expm1(c2 / (800 * 3000.0)) / np.expm1(c2 / (500 * 3000.0))
    assert s[wl == 500][0] / s[wl == 800][0] == pytest.approx(ratio, rel=1e-9)
    assert np.all(spectra.source_spectrum('laser', wl) == 1.0)


def test_gaussian_band_weights():
    grid, w = spectra.gaussian_band_weights(650.0, 10.0)
    assert w.sum() == pytest.approx(1.0)
    assert np.sum(w * grid) == pytest.approx(650.0)
    half = w.max() / 2.0
    above = grid[w >= half]
    assert above.max() - above.min() == pytest.approx(10.0, abs=0.3)  # FWHM


def test_band_response_weights_source_and_qe():
    qe = spectra.default_qe()
    # narrow laser band: response = R · QE · λ / 1239.84
    r = spectra.band_response('leaf', 638.0, 2.0, source='laser')
    expected = float(spectra.reflectance('leaf', 638.0) * qe(638.0) * 638.0 / 1239.841984)
    assert r == pytest.approx(expected, rel=2e-3)
    # the halogen slope tilts a wide band towards the red: response rises vs a flat source
    flat = spectra.band_response('leaf', 720.0, 40.0, source='flat')
    halo = spectra.band_response('leaf', 720.0, 40.0, source='halogen')
    assert halo > flat
    with pytest.raises(SpectraError):
        spectra.source_spectrum('sun', 500.0)


def test_material_band_table():
    calib = cal.load_calibration('portable')
    table = spectra.material_band_table(calib.bands)
    assert table.shape == (spectra.max_material_id() + 1, 3) and table.dtype == np.float32
    assert np.all(table[0] == 0) and not table.flags.writeable
    leaf = spectra.material_id('leaf')
    assert table[leaf, 0] == pytest.approx(spectra.band_reflectance('leaf', 638.0, 2.0),
                                           abs=1e-6)
    assert spectra.material_band_table(calib.bands) is table  # cached
    resp = spectra.material_band_table(calib.bands, 'response', 'laser')
    assert np.all(resp[leaf] > 0) and np.all(resp[leaf] < table[leaf])
    with pytest.raises(SpectraError):
        spectra.material_band_table(calib.bands, 'radiance')
