"""The virtual rig (core/virtual_rig.py, core/projector.py): frames, triggers, EVT3, physics."""

import functools
from dataclasses import replace

import numpy as np
import pytest

from evspec_driver.core import biases as bias_rules
from evspec_driver.core import pixel as px
from evspec_driver.core import projector as pj
from evspec_driver.core import scenes
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.evt3 import decode_evt3
from evspec_driver.core.virtual_rig import RigError, VirtualRig

ROI = (288, 216, 64, 48)                 # a small window at the image centre
STRIP = (300, 0, 12, 480)                # a column strip: pulses over the whole frame time
QUIET = replace(px.PhysicsSwitches(), background_activity=False)


@functools.lru_cache(maxsize=None)
def _scene(name, **params):
    return scenes.make_scene(name, **params)


def _decode_all(frames, width=640, height=480):
    data = b''.join(f.evt3 for f in frames if f.evt3)
    events, triggers, stats = decode_evt3(data, width, height)
    return events, triggers, stats


def test_scan_frames_events_triggers_and_evt3_round_trip():
    rig = VirtualRig(_scene('plane'), 'portable', seed=1, roi=ROI)
    frames = list(rig.frames(3))
    period = 16667
    for k, f in enumerate(frames):
        assert f.t_start_us == k * period and f.t_end_us == (k + 1) * period
        assert f.events.dtype == EVENT_DTYPE and f.triggers.dtype == TRIGGER_DTYPE
        assert f.events.size > 0.8 * ROI[2] * ROI[3]
        assert np.all(np.diff(f.events['t']) >= 0)
        assert f.events['t'].min() >= f.t_start_us
        x, y = f.events['x'], f.events['y']
        assert x.min() >= ROI[0] and x.max() < ROI[0] + ROI[2]
        assert y.min() >= ROI[1] and y.max() < ROI[1] + ROI[3]
        assert f.triggers.tolist() == [(f.t_start_us, 0, 1)]
        assert f.projector.mode == 'SCAN' and f.biases == bias_rules.DEFAULT_BIASES
    events, triggers, stats = _decode_all(frames)
    expected = np.concatenate([f.events for f in frames])
    assert np.array_equal(events, expected)
    assert triggers['t'].tolist() == [0, period, 2 * period]
    assert not stats.problems()


def test_scan_event_times_follow_the_raster():
    rig = VirtualRig(_scene('plane'), 'portable', seed=2, roi=STRIP, switches=QUIET)
    f = rig.frame()
    truth = rig.pixel_truth()
    on = f.events[f.events['p'] == 1]
    expected = truth['expected_time_us'][on['y'], on['x']]
    err = on['t'] - f.t_start_us - expected
    assert np.median(np.abs(err)) < 3.0            # jitter + µs rounding + readout
    # line ≈ 18 µs: the time decides the projector line
    line = truth['scan_time_us'][on['y'], on['x']] / rig.calibration.scan.line_period_us
    assert np.corrcoef(line, on['y'])[0, 1] > 0.99


@pytest.mark.slow
def test_full_vga_portable_scan_event_count_is_plausible():
    rig = VirtualRig(_scene('plane'), 'portable', seed=0)
    rig.frame()
    f = rig.frame()
    lit = rig.describe()['lit_pixels']
    per_lit = f.events.size / lit
    print(f'VGA portable scan, plane at 0.6 m: {f.events.size} events/frame, '
          f'{per_lit:.2f} per lit pixel, {f.stats["readout_dropped"]} dropped')
    assert lit > 0.9 * 640 * 480
    assert 2e5 <= f.events.size <= 1.2e6
    assert 0.8 <= per_lit <= 2.5


def test_deterministic_for_a_seed():
    def run(seed):
        rig = VirtualRig(_scene('color_chart'), 'portable', seed=seed, roi=ROI)
        frames = list(rig.frames(2))
        return np.concatenate([f.events for f in frames]), b''.join(f.evt3 for f in frames)
    a_ev, a_raw = run(5)
    b_ev, b_raw = run(5)
    c_ev, _ = run(6)
    assert np.array_equal(a_ev, b_ev) and a_raw == b_raw
    assert a_ev.size != c_ev.size or not np.array_equal(a_ev, c_ev)


@pytest.mark.parametrize('scene,rig_name,roi', [
    ('canopy', 'portable', ROI), ('plane', 'lab', (0, 200, 640, 24))])
def test_numba_and_numpy_paths_give_identical_events(scene, rig_name, roi):
    pytest.importorskip('numba')
    out = {}
    for backend in ('numpy', 'numba'):
        rig = VirtualRig(_scene(scene), rig_name, seed=3, roi=roi, backend=backend)
        frames = [rig.frame()]
        rig.set_biases(bias_diff_on=420, effective_time_us=rig.time_us + 3000)
        frames += list(rig.frames(2))
        tail = rig.flush()
        frames += [tail] if tail is not None else []
        out[backend] = np.concatenate([f.events for f in frames])
        events, _, _ = _decode_all(frames)
        assert np.array_equal(events, out[backend])
        assert rig.flush() is None
    assert out['numpy'].size > 1000
    assert np.array_equal(out['numpy'], out['numba'])


def test_bright_ambient_lowers_the_scan_event_count():
    counts = {}
    for lux in (300.0, 100000.0):
        rig = VirtualRig(_scene('color_chart'), 'portable', seed=1, roi=ROI, ambient_lux=lux,
                         switches=QUIET)
        counts[lux] = rig.frame().events.size
    assert counts[100000.0] < 0.8 * counts[300.0]


def test_latency_grows_as_light_drops():
    lat = {}
    for material in ('plaster', 'black'):
        rig = VirtualRig(_scene('plane', material=material), 'portable', seed=1, roi=STRIP,
                         switches=QUIET)
        f = rig.frame()
        truth = rig.pixel_truth()
        on = f.events[f.events['p'] == 1]
        delay = on['t'] - f.t_start_us - truth['scan_time_us'][on['y'], on['x']]
        lat[material] = float(np.median(delay))
        assert np.nanmedian(truth['latency_us']) == pytest.approx(lat[material], abs=3.0)
    assert lat['black'] > lat['plaster'] + 5.0


def test_bias_change_takes_effect_from_its_sensor_time():
    rig = VirtualRig(_scene('plane'), 'portable', seed=1, roi=STRIP, switches=QUIET)
    rig.frame()
    t0 = rig.time_us
    applied = rig.set_biases(bias_diff_on=1800, effective_time_us=t0 + 6000)
    assert applied['bias_diff_on'] == 1800
    assert rig.biases['bias_diff_on'] == 384          # not yet in force at the frame start
    f = rig.frame()
    on_t = f.events['t'][f.events['p'] == 1] - t0
    assert on_t.size > 100 and on_t.min() < 6000
    assert on_t.max() < 6000 + 100                     # pulses after the change stay silent
    assert f.biases['bias_diff_on'] == 384
    g = rig.frame()
    assert g.biases['bias_diff_on'] == 1800 and np.count_nonzero(g.events['p'] == 1) == 0
    with pytest.raises(bias_rules.BiasError) as err:
        rig.set_biases(bias_diff_on=300)
    assert err.value.code == bias_rules.BiasError.OUT_OF_RANGE
    with pytest.raises(bias_rules.BiasError) as err:
        rig.set_biases(bias_fo=1300, bias_refr=1500)
    assert err.value.code == bias_rules.BiasError.RULE_VIOLATION
    with pytest.raises(RigError):
        rig.set_biases(bias_diff_on=400, effective_time_us=0)


def test_projector_change_mid_frame_and_off_mode():
    rig = VirtualRig(_scene('plane'), 'portable', seed=1, roi=STRIP, switches=QUIET)
    t0 = rig.time_us
    rig.set_projector(mode='OFF', effective_time_us=t0 + 4000)
    f = rig.frame()
    assert f.triggers.size == 1 and f.projector.mode == 'SCAN'
    assert f.events.size > 0 and f.events['t'].max() < t0 + 4000 + 100
    g = rig.frame()
    assert g.triggers.size == 0 and g.events.size == 0 and g.projector.mode == 'OFF'
    with pytest.raises(pj.ProjectorError):
        rig.set_projector(mode='FLASH', band='NIR650')
    with pytest.raises(pj.ProjectorError):
        pj.ProjectorState(power=1.5)


def test_laser_flash_of_one_band_and_projected_image_gain():
    rig = VirtualRig(_scene('color_chart'), 'portable', seed=1, roi=ROI, switches=QUIET,
                     projector=pj.ProjectorState('FLASH', band='R'))
    f = rig.frame()
    assert f.triggers.tolist() == [(0, 0, 1)] and f.events.size > 0
    truth_r = rig.pixel_truth()
    truth_b = rig.pixel_truth(projector=pj.ProjectorState('FLASH', band='B'))
    mat = rig.render.material_id
    red = (mat == scenes.spectra.material_id('checker_15')) & np.isfinite(truth_r['peak_log'])
    if red.any():  # the red patch swings further in the red band than in the blue one
        assert np.nanmedian(truth_r['peak_log'][red]) > np.nanmedian(truth_b['peak_log'][red])
    # projected image: black left half of the projector frame → no pulses there
    calib = rig.calibration
    image = np.ones((calib.scan.lines, calib.scan.samples_per_line), np.float32)
    image[:, :calib.scan.samples_per_line // 2] = 0.0
    rig2 = VirtualRig(_scene('plane'), 'portable', seed=1, switches=QUIET,
                      roi=(0, 200, 640, 8),
                      projector=pj.ProjectorState('SCAN', image=image))
    g = rig2.frame()
    sample = rig2.render.projector_sample[g.events['y'], g.events['x']]
    assert g.events.size > 1000 and np.all(sample >= calib.scan.samples_per_line / 2 - 2)


def test_lab_chopper_flashes_at_100_hz_with_a_trigger_per_flash():
    rig = VirtualRig(_scene('color_chart'), 'lab', seed=1, roi=ROI, switches=QUIET)
    assert rig.projector.mode == 'FLASH' and rig.frame_period_us() == 10000
    frames = list(rig.frames(3))
    assert [f.triggers['t'].tolist() for f in frames] == [[0], [10000], [20000]]
    f = frames[-1]
    t = f.events['t'] - f.t_start_us
    on, off = f.events['p'] == 1, f.events['p'] == 0
    assert on.sum() > 0 and off.sum() > 0
    assert np.median(t[on]) < 5000 < np.median(t[off])   # ON while open, OFF once closed
    with pytest.raises(pj.ProjectorError):
        rig.set_projector(mode='SCAN')


def test_lab_highest_firing_threshold_rises_with_reflectance():
    """Chart's neutral row (R 0.89 → 0.03) under the 5 ms chopper flash, NIR650."""
    rig = VirtualRig(_scene('color_chart'), 'lab', seed=1, roi=(150, 288, 340, 32),
                     encode=False)
    mat = rig.render.material_id
    patches = [scenes.spectra.material_id(f'checker_{i}') for i in range(19, 25)]
    refl = [float(np.median(rig.render.reflectance[..., 0][mat == m])) for m in patches]
    assert np.all(np.diff(refl) < 0)
    best = {m: np.full(int((mat == m).sum()), np.nan) for m in patches}
    for diff_on in range(374, 1400, 16):
        rig.set_biases(bias_diff_on=diff_on)
        f = rig.frame()
        fired = np.zeros(mat.shape, bool)
        on = f.events[f.events['p'] == 1]
        fired[on['y'], on['x']] = True
        for m in patches:
            best[m][fired[mat == m]] = diff_on
    med = [float(np.nanmedian(best[m])) for m in patches]
    assert np.all(np.diff(med) < 0), med


def test_readout_limit_drops_under_a_full_field_flash():
    roi = (0, 200, 640, 40)
    on_rig = VirtualRig(_scene('plane'), 'lab', seed=1, roi=roi, switches=QUIET)
    off_rig = VirtualRig(_scene('plane'), 'lab', seed=1, roi=roi,
                         switches=replace(QUIET, readout_limit=False))
    f, g = on_rig.frame(), off_rig.frame()
    assert f.stats['readout_dropped'] > 0
    assert f.stats['max_readout_delay_us'] == pytest.approx(8192 * 0.02, abs=0.05)
    assert f.events.size + f.stats['readout_dropped'] + f.stats['carried_out'] >= \
        0.99 * g.events.size
    assert on_rig.totals['readout_dropped'] == f.stats['readout_dropped']


def test_sensor_time_crosses_the_evt3_rollover():
    start = (1 << 24) - 16667 - 5000
    rig = VirtualRig(_scene('plane'), 'portable', seed=1, roi=ROI, start_time_us=start)
    frames = list(rig.frames(3))
    assert frames[2].t_start_us == start + 2 * 16667 > (1 << 24)
    events, triggers, stats = _decode_all(frames)
    assert np.array_equal(events, np.concatenate([f.events for f in frames]))
    assert triggers['t'].tolist() == [start, start + 16667, start + 2 * 16667]
    assert stats.time_loops >= 1 and events['t'].max() > (1 << 24)


def test_ground_truth_and_configuration():
    rig = VirtualRig(_scene('canopy'), 'portable', seed=4, roi=ROI)
    gt = rig.ground_truth()
    assert gt['depth'].shape == (480, 640) and gt['reflectance'].shape == (480, 640, 3)
    assert gt['band_names'] == ('R', 'G', 'B')
    truth = rig.pixel_truth()
    inside = np.isfinite(truth['peak_log'])
    assert inside.any() and not inside[:ROI[1]].any()
    assert np.all(truth['pulse_us'][inside] < 0.1)        # tens of ns
    desc = rig.describe()
    assert desc['rig'] == 'portable' and desc['biases'] == bias_rules.DEFAULT_BIASES
    with pytest.raises(RigError):
        VirtualRig(_scene('plane'), 'portable', roi=(600, 0, 100, 10))
