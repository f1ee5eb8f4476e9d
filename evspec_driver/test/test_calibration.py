"""Tests of the rig model and calibration file (evspec_driver.core.calibration)."""

import ast
import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from evspec_driver.core import calibration as cal
from evspec_driver.core.calibration import CalibrationError

CONFIG_DIR = Path(__file__).resolve().parents[1] / 'config'


@pytest.fixture(scope='module')
def portable():
    return cal.load_calibration('portable')


@pytest.fixture(scope='module')
def lab():
    return cal.load_calibration('lab')


def _raw(name='portable'):
    with open(CONFIG_DIR / f'{name}.yaml') as f:
        return yaml.safe_load(f)


def _write(tmp_path, data, name='rig.yaml'):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


# --- loading -----------------------------------------------------------------------------


def test_shipped_configs_load_by_name_and_by_path(portable, lab):
    assert portable == cal.load_calibration(CONFIG_DIR / 'portable.yaml')
    assert portable.name == 'portable' and lab.name == 'lab'
    assert {'portable', 'lab'} <= set(cal.available_calibrations())
    assert (portable.camera.width, portable.camera.height) == (640, 480)
    hfov = 2 * np.degrees(np.arctan(320 / portable.camera.fx))
    assert hfov == pytest.approx(60.0, abs=0.01)
    assert portable.scan.lines == 720 and portable.scan.samples_per_line == 1920
    assert portable.scan.line_period_us == pytest.approx(13000 / 720)
    assert portable.scan.fast_axis_law == 'sinusoidal_bidirectional'
    assert portable.projector_modes == ('OFF', 'SCAN', 'FLASH')
    assert lab.projector_modes == ('OFF', 'FLASH')
    assert [b.wavelength_nm for b in portable.bands] == [638.0, 520.0, 450.0]
    assert [b.wavelength_nm for b in lab.bands] == [650.0, 675.0, 700.0, 750.0, 800.0, 850.0]
    assert all(b.bandwidth_nm == 10.0 for b in lab.bands)
    assert lab.illumination.chopper_hz == 100.0
    assert lab.illumination.flash_duration_us == pytest.approx(5000.0)
    hash(portable)  # frozen and hashable: usable as a cache key


def test_portable_baseline_is_along_the_slow_axis(portable):
    # slow axis 'y' (lines are rows): the projector centre is offset along camera y only
    t = portable.extrinsics.T
    assert portable.scan.slow_axis == 'y'
    assert abs(t[0]) < 1e-12 and abs(t[2]) < 1e-12
    assert abs(t[1]) == pytest.approx(0.10)
    # the projector's x axis (along a line) is the camera's x axis
    assert np.allclose(portable.extrinsics.R[:, 0], [1.0, 0.0, 0.0])


@pytest.mark.parametrize('section, key', [
    ('camera', 'fx'), ('camera', 'width'), ('projector', 'cy'), ('extrinsics', 'R'),
    ('extrinsics', 'T'), ('scan', 'frame_period_us'), ('scan', 'lines'),
    ('scan', 'slow_axis'), ('scan', 'fast_axis_law'), ('illumination', 'kind'),
    (None, 'bands'), (None, 'projector_modes'), (None, 'camera'),
])
def test_missing_key_names_key_and_file(tmp_path, section, key):
    data = _raw()
    if section is None:
        del data[key]
        dotted = key
    else:
        del data[section][key]
        dotted = f'{section}.{key}'
    path = _write(tmp_path, data)
    with pytest.raises(CalibrationError) as err:
        cal.load_calibration(path)
    assert f"'{dotted}'" in str(err.value)
    assert str(path) in str(err.value)


def test_missing_band_field_names_the_band(tmp_path):
    data = _raw()
    del data['bands'][1]['wavelength_nm']
    with pytest.raises(CalibrationError, match=r"'bands\[1\]\.wavelength_nm' is missing"):
        cal.load_calibration(_write(tmp_path, data))


@pytest.mark.parametrize('mutate, key', [
    (lambda d: d['camera'].__setitem__('fx', -5.0), 'camera.fx'),
    (lambda d: d['camera'].__setitem__('width', 64.5), 'camera.width'),
    (lambda d: d['camera'].__setitem__('distortion', [0.1, 0.0]), 'camera.distortion'),
    (lambda d: d['camera'].__setitem__('distortion_model', 'fisheye'),
     'camera.distortion_model'),
    (lambda d: d['extrinsics'].__setitem__('R', [[1, 0, 0], [0, 2, 0], [0, 0, 1]]),
     'extrinsics.R'),
    (lambda d: d['extrinsics'].__setitem__('direction', 'T_proj_from_cam'),
     'extrinsics.direction'),
    (lambda d: d['scan'].__setitem__('active_scan_us', 20000), 'scan.active_scan_us'),
    (lambda d: d['scan'].__setitem__('lines', 700), 'scan.lines'),
    (lambda d: d['scan'].__setitem__('fast_axis_law', 'triangle'), 'scan.fast_axis_law'),
    (lambda d: d['scan']['time_map'].__setitem__('line_time_offsets_us', [0.0, 1.0]),
     'scan.time_map.line_time_offsets_us'),
    (lambda d: d.__setitem__('projector_modes', ['OFF', 'STROBE']), 'projector_modes'),
    (lambda d: d.__setitem__('projector_modes', [False, 'SCAN']), 'projector_modes'),
    (lambda d: d['bands'].append(copy.deepcopy(d['bands'][0])), 'bands'),
])
def test_invalid_value_names_key(tmp_path, mutate, key):
    data = _raw()
    mutate(data)
    with pytest.raises(CalibrationError) as err:
        cal.load_calibration(_write(tmp_path, data))
    assert f"'{key}'" in str(err.value)


def test_unknown_name_and_bad_yaml(tmp_path):
    with pytest.raises(CalibrationError, match='not found'):
        cal.load_calibration('no_such_rig')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('camera: [unclosed')
    with pytest.raises(CalibrationError, match='not valid YAML'):
        cal.load_calibration(bad)


def test_save_load_round_trip(tmp_path, portable, lab):
    for c in (portable, lab):
        path = cal.save_calibration(c, tmp_path / f'{c.name}.yaml')
        assert cal.load_calibration(path) == c
        assert 'T_cam_from_proj' in path.read_text()


def test_camera_info_fields(portable):
    info = cal.camera_info_fields(portable, 'camera')
    assert (info['width'], info['height']) == (640, 480)
    assert info['distortion_model'] == 'plumb_bob' and len(info['d']) == 5
    assert len(info['k']) == 9 and len(info['r']) == 9 and len(info['p']) == 12
    assert info['k'][0] == portable.camera.fx and info['k'][2] == portable.camera.cx
    assert info['p'][0] == portable.camera.fx and info['p'][3] == 0.0
    assert info['r'] == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    pinfo = cal.camera_info_fields(portable, 'projector')
    assert (pinfo['width'], pinfo['height']) == (1920, 720)
    assert pinfo['frame_id'] == 'evspec_projector_optical_frame'
    with pytest.raises(ValueError):
        cal.camera_info_fields(portable, 'lidar')


# --- geometry ----------------------------------------------------------------------------


def test_pixel_rays_are_unit_and_reproject(portable):
    cam = portable.camera
    rays = cal.pixel_rays(cam)
    assert rays.shape == (480, 640, 3)
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1.0)
    centre = cal.pixel_rays(cam, np.array(cam.cx), np.array(cam.cy))
    assert np.allclose(centre, [0.0, 0.0, 1.0])
    u, v = cal.project_points(cam, rays * 0.7)
    vv, uu = np.mgrid[0:480, 0:640]
    assert np.abs(u - uu).max() < 1e-6 and np.abs(v - vv).max() < 1e-6
    # distortion really is applied (corner moves by more than a pixel)
    x, y = (0 - cam.cx) / cam.fx, (0 - cam.cy) / cam.fy
    xd, yd = cal.distort_normalized(cam, x, y)
    assert abs(xd - x) * cam.fx > 1.0


def test_project_to_projector_inverts_projector_rays(portable):
    rng = np.random.default_rng(1)
    line = rng.uniform(-0.5, 719.5, 200)
    sample = rng.uniform(-0.5, 1919.5, 200)
    rays = cal.projector_rays(portable, line, sample, frame='camera')
    pts = portable.extrinsics.T + rays * rng.uniform(0.3, 2.0, (200, 1))
    ln, sm = cal.project_to_projector(portable, pts)
    # R is stored to 9 digits: orthonormal to ~1e-9, i.e. ~1e-6 px over 1920 samples
    assert np.abs(ln - line).max() < 1e-5 and np.abs(sm - sample).max() < 1e-5
    assert np.all(cal.projector_frame_contains(portable, ln, sm))
    assert not cal.projector_frame_contains(portable, 720.0, 5.0)
    assert not cal.projector_frame_contains(portable, np.nan, 5.0)


@pytest.mark.parametrize('line', [0.0, 100.25, 359.5, 719.0])
def test_light_plane_contains_projector_ray_points(portable, line):
    n, d = cal.light_plane(portable, line)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    samples = np.linspace(-0.5, 1919.5, 50)
    rays = cal.projector_rays(portable, np.full(50, line), samples, frame='camera')
    for dist in (0.2, 0.7, 3.0):
        pts = portable.extrinsics.T + dist * rays
        assert np.abs(pts @ n - d).max() < 1e-12
    # sign convention: larger line index → n·X − d < 0
    nxt = portable.extrinsics.T + cal.projector_rays(portable, line + 1.0, 960.0, 'camera')
    prv = portable.extrinsics.T + cal.projector_rays(portable, line - 1.0, 960.0, 'camera')
    assert nxt @ n - d < 0 < prv @ n - d


def test_light_plane_vectorised_and_slow_axis_x(tmp_path, portable):
    lines = np.array([[0.0, 10.0], [500.0, 719.0]])
    n, d = cal.light_plane(portable, lines)
    assert n.shape == (2, 2, 3) and d.shape == (2, 2)
    n1, d1 = cal.light_plane(portable, 500.0)
    assert np.allclose(n[1, 0], n1) and d[1, 0] == pytest.approx(d1)
    # a rig whose lines are projector columns: baseline along camera x
    data = _raw()
    p = data['projector']
    p['width'], p['height'] = 720, 1920
    p['fx'], p['fy'], p['cx'], p['cy'] = 623.5, 1478.3, 359.5, 959.5
    data['scan']['slow_axis'] = 'x'
    data['extrinsics']['R'] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    data['extrinsics']['T'] = [0.1, 0.0, 0.0]
    cx = cal.load_calibration(_write(tmp_path, data))
    for line in (3.0, 400.7):
        nn, dd = cal.light_plane(cx, line)
        rays = cal.projector_rays(cx, np.full(9, line), np.linspace(0, 1919, 9), 'camera')
        assert np.abs((cx.extrinsics.T + 0.9 * rays) @ nn - dd).max() < 1e-12
        nxt = cx.extrinsics.T + cal.projector_rays(cx, line + 1.0, 960.0, 'camera')
        assert nxt @ nn - dd < 0
    ln, sm = cal.project_to_projector(cx, cx.extrinsics.T + 0.9 * rays)
    assert np.allclose(ln, 400.7) and np.allclose(sm, np.linspace(0, 1919, 9))


def test_light_plane_with_projector_distortion(tmp_path):
    data = _raw()
    data['projector']['distortion'] = [0.02, 0.0, 0.0, 0.0, 0.0]
    c = cal.load_calibration(_write(tmp_path, data))
    n, d = cal.light_plane(c, 200.0)
    rays = cal.projector_rays(c, np.full(20, 200.0), np.linspace(0, 1919, 20), 'camera')
    # best-fit plane: small but non-zero residual for a cone
    resid = np.abs((c.extrinsics.T + rays) @ n - d).max()
    assert 0 < resid < 5e-3


# --- scan timing -------------------------------------------------------------------------


@pytest.mark.parametrize('law', ['sinusoidal_bidirectional', 'linear'])
def test_line_time_round_trip(portable, law):
    from dataclasses import replace
    scan = replace(portable.scan, fast_axis_law=law)
    rng = np.random.default_rng(2)
    lines = rng.integers(0, 720, 500)
    samples = rng.uniform(-0.5, 1919.5, 500)
    t = cal.scan_time_us(scan, lines, samples)
    assert np.all((t >= 0) & (t < scan.active_scan_us))
    assert np.array_equal(np.rint(cal.line_index_from_time(scan, t)), lines)
    ln, sm = cal.beam_position(scan, t)
    assert np.abs(sm - samples).max() < 1e-6
    assert np.all(np.abs(ln - lines) <= 0.5)
    # each line owns exactly one line period
    starts = cal.line_start_time_us(scan, np.arange(720))
    assert np.allclose(np.diff(starts), scan.line_period_us)


def test_bidirectional_fast_axis_alternates(portable):
    s = portable.scan
    assert cal.scan_time_us(s, 0, 0.0) < cal.scan_time_us(s, 0, 1919.0)
    assert cal.scan_time_us(s, 1, 0.0) > cal.scan_time_us(s, 1, 1919.0)
    # the centre of every line is reached at the middle of its period
    mid = cal.scan_time_us(s, np.arange(4), 959.5)
    assert np.allclose(mid - cal.line_start_time_us(s, np.arange(4)), 0.5 * s.line_period_us)
    # the sinusoidal sweep is fastest at the centre
    dwell = cal.sample_dwell_us(s, np.array([0.0, 959.5, 1919.0]))
    assert dwell[1] < dwell[0] and dwell[0] == pytest.approx(dwell[2])
    # dwell = |dt/ds| of the forward model
    ds = 1e-3
    num = (cal.scan_time_us(s, 0, 500.0 + ds) - cal.scan_time_us(s, 0, 500.0 - ds)) / (2 * ds)
    assert cal.sample_dwell_us(s, 500.0) == pytest.approx(num, rel=1e-6)


def test_blanking_and_bad_input_give_nan(portable):
    s = portable.scan
    t = np.array([-1.0, 13100.0, 16000.0, np.nan])
    assert np.all(np.isnan(cal.line_index_from_time(s, t)))
    assert np.isnan(cal.scan_time_us(s, 720, 10.0))
    assert np.isnan(cal.scan_time_us(s, np.nan, 10.0))
    # outside the usable part of the sweep the sample is undefined
    _, sm = cal.beam_position(s, cal.line_start_time_us(s, 5) + 0.01)
    assert np.isnan(sm)


def test_line_time_offsets_are_honoured(tmp_path):
    data = _raw()
    offsets = (np.sin(np.arange(720) / 50.0) * 3.0).tolist()
    data['scan']['time_map']['line_time_offsets_us'] = offsets
    c = cal.load_calibration(_write(tmp_path, data))
    lines = np.arange(0, 720, 7)
    t = cal.scan_time_us(c.scan, lines, 960.0)
    nominal = cal.scan_time_us(cal.load_calibration('portable').scan, lines, 960.0)
    assert np.allclose(t - nominal, np.asarray(offsets)[lines])
    assert np.array_equal(np.rint(cal.line_index_from_time(c.scan, t)), lines)


def test_latency_model(portable):
    tm = cal.TimeMap(latency_offset_us=5.0, latency_coeffs=(2.0, 0.5))
    assert cal.latency_us(tm, 1.0) == pytest.approx(7.5)
    assert cal.latency_us(tm, 0.5) == pytest.approx(5.0 + 4.0 + 2.0)
    lat = cal.latency_us(portable.scan.time_map, np.array([10.0, 1.0, 0.1, 0.0]))
    assert np.all(np.diff(lat) > 0) and np.isinf(lat[-1])


def test_core_imports_no_ros():
    core = Path(cal.__file__).parent
    for name in ('calibration.py', 'spectra.py', 'scenes.py'):
        tree = ast.parse((core / name).read_text())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            for m in mods:
                assert not m.startswith('rclpy') and not m.split('.')[0].endswith('_msgs'), \
                    f'{name} imports {m}'
