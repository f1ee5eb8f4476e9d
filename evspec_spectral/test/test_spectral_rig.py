"""The sweep pipeline on the virtual rig (seeded, small ROI): grey patches come out right."""

import numpy as np
import pytest

from evspec_driver.core import calibration as cal
from evspec_driver.core import scenes, spectra
from evspec_driver.core.virtual_rig import VirtualRig
from evspec_spectral.core import chart, evaluation, rig_runner, sweep
from evspec_spectral.core.normalise import ReferenceMap
from evspec_spectral.core.sweep import METHOD_ADAPTIVE, METHOD_COUNTING, METHOD_THRESHOLD

GREY_ROW_ROI = (185, 288, 270, 36)      # the chart's neutral row (patches 19-24) at 0.6 m


@pytest.fixture(scope='module')
def portable():
    calib = cal.load_calibration('portable')
    chart_scene = scenes.make_scene('color_chart', distance_m=0.6)
    white = scenes.make_scene('plane', distance_m=0.6, material='reference_99')
    rig = VirtualRig(white, calib, seed=2, encode=False, roi=GREY_ROW_ROI)
    goal = evaluation.make_goal(calib, 'bias_pr', 40, 1, METHOD_THRESHOLD, rig.biases)
    result = rig_runner.run_sweep(rig, goal, stage='raw')
    reference = ReferenceMap('bias_pr', result.cube.band_names, result.cube.level,
                             operating_biases=goal.operating_biases)
    render = chart_scene.render(calib)
    masks = chart.patch_masks(render)[18:24]
    truth = np.array([[spectra.band_reflectance(f'checker_{i}', b.wavelength_nm,
                                                b.bandwidth_nm) for b in calib.bands]
                      for i in range(19, 25)])
    return calib, chart_scene, reference, masks, truth


def _sweep(portable, method, steps, flashes, bias='bias_pr', start=None):
    calib, chart_scene, reference, masks, _ = portable
    rig = VirtualRig(chart_scene, calib, seed=2, encode=False, roi=GREY_ROW_ROI)
    if method == METHOD_COUNTING:
        goal = sweep.validate_goal((), bias, start, start, 1, flashes, method,
                                   calib.band_names, rig.biases)
    else:
        goal = evaluation.make_goal(calib, bias, steps, flashes, method, rig.biases)
    result = rig_runner.run_sweep(rig, goal, reference=reference, stage='raw')
    return result, chart.patch_means(result.cube.reflectance, masks), rig


def test_threshold_sweep_recovers_the_grey_patches(portable):
    result, greys, rig = _sweep(portable, METHOD_THRESHOLD, 20, 1)
    truth = portable[4]
    assert result.cube.reference == 'panel_99' and result.cube.flashes == 60
    assert result.cube.capture_duration_s == pytest.approx(60 * 16667e-6, rel=1e-3)
    assert np.all(np.diff(greys, axis=0) < 0)                  # white → black, every band
    assert np.allclose(greys, truth, rtol=0.2), (greys, truth)
    # the rig is back where it was: biases and projector
    assert rig.biases['bias_pr'] == 1250 and rig.biases['bias_fo'] == 1477
    assert rig.projector.mode == 'SCAN'


def test_adaptive_sweep_uses_its_budget_inside_the_informative_range(portable):
    result, greys, _ = _sweep(portable, METHOD_ADAPTIVE, 8, 1)
    truth = portable[4]
    assert result.cube.flashes == 24
    for levels in result.cube.levels:
        assert len(levels) == 8 and max(levels) < 1800    # range from the reference
    assert np.allclose(greys, truth, rtol=0.3), (greys, truth)


def test_counting_baseline_is_scaled_per_band(portable):
    result, greys, _ = _sweep(portable, METHOD_COUNTING, 1, 6, 'bias_diff_on', 700)
    cube = result.cube
    assert cube.reference == 'band_max' and cube.flashes == 18
    assert np.nanmax(cube.reflectance, axis=(1, 2)).tolist() == [1.0, 1.0, 1.0]
    assert greys[0].mean() > greys[-1].mean()


def test_a_step_without_flashes_is_no_events(portable):
    calib = portable[0]
    rig = VirtualRig(scenes.make_scene('plane', distance_m=0.6), calib, seed=2, encode=False,
                     roi=(0, 0, 8, 8))
    goal = evaluation.make_goal(calib, 'bias_pr', 2, 1, METHOD_THRESHOLD, rig.biases)
    original = rig.frame

    def no_triggers():
        frame = original()
        frame.triggers = frame.triggers[:0]
        return frame

    rig.frame = no_triggers
    with pytest.raises(sweep.SweepError) as error:
        rig_runner.run_sweep(rig, goal)
    assert error.value.code == 'NO_EVENTS' and 'no usable flash' in str(error.value)


def test_rgb_from_rig_orders_the_chart_primaries_and_restores_the_rig():
    """The rig-level entry point: red patch reddest, blue patch bluest, rig left as found."""
    from evspec_spectral.core import rgb_from_rig
    calib = cal.load_calibration('portable')
    chart_scene = scenes.make_scene('color_chart', distance_m=0.6)
    rig = VirtualRig(chart_scene, calib, seed=3, encode=False, roi=evaluation.CHART_ROI)
    before = (dict(rig.biases), rig.projector)
    rgb = rgb_from_rig(rig, sweep={'steps': 12, 'flashes': 1})
    assert rgb.shape == (rig.height, rig.width, 3) and rgb.dtype == np.uint8
    assert (dict(rig.biases), rig.projector) == before
    render = chart_scene.render(calib)
    masks = chart.patch_masks(render)
    patch = [rgb[masks[i]].astype(float).mean(axis=0) for i in range(24)]
    red, green, blue = patch[14], patch[13], patch[12]        # ColorChecker 15 / 14 / 13
    assert red[0] > red[1] + 40 and red[0] > red[2] + 40
    assert green[1] > green[0] and green[1] > green[2]
    assert blue[2] > blue[0] + 20 and blue[2] > blue[1]


def test_rgb_from_rig_refuses_a_rig_without_visible_bands():
    from evspec_spectral.core import rgb_from_rig
    calib = cal.load_calibration('lab')
    rig = VirtualRig(scenes.make_scene('plane', distance_m=0.6), calib, seed=3, encode=False,
                     roi=(300, 220, 16, 16))
    with pytest.raises(sweep.SweepError, match='no red, green and blue'):
        rgb_from_rig(rig)
