"""Experiments of ``spectral_eval`` on the virtual rig: chart ΔE, projected images, materials.

Every experiment runs sweeps with :func:`.rig_runner.run_sweep` (the node's own program and
assembler) on :class:`~evspec_driver.core.virtual_rig.VirtualRig` scenes and scores them
against the scene's ground truth. Operating points (biases held during a sweep) per rig
and swept bias are in :data:`OPERATING_POINTS`; why they are what they are is in the
package README. Pure numpy (no ROS).
"""

import time
from dataclasses import dataclass, field

import numpy as np

from . import chart as chart_eval
from . import colour_correction as cc
from .adaptive import AdaptiveSettings
from .normalise import ReferenceMap
from .rig_runner import flash_period_us, run_sweep
from .sweep import (DEFAULT_OPERATING_POINTS, METHOD_ADAPTIVE, METHOD_COUNTING,
                    METHOD_THRESHOLD, validate_goal)

OPERATING_POINTS = DEFAULT_OPERATING_POINTS
SWEEP_RANGES = {'bias_pr': (1800, 975), 'bias_fo': (1800, 1250), 'bias_diff_on': (374, 1800)}
CHART_ROI = (185, 135, 270, 215)
IMAGE_ROI = (150, 110, 340, 260)
IMAGES = ('astronaut', 'coffee', 'chelsea')
MATERIALS = ('reference_99', 'leaf', 'bark', 'foam', 'plaster', 'wood', 'cork', 'plastic')
MATERIAL_LABELS = {'bark': 'branch'}


@dataclass(frozen=True)
class EvalConfig:
    """Sizes of the experiments (``quick()`` for tests and smoke runs)."""

    steps: int = 30
    flashes_per_step: int = 2
    adaptive_steps: int = 8
    reference_steps: int = 60
    reference_flashes: int = 2
    counting_flashes: int = 60
    counting_levels: tuple = (500, 600, 700, 800)
    roi: tuple = None
    image_roi: tuple = None
    reference_roi: tuple = None
    images: tuple = IMAGES
    lab_steps: int = 100
    lab_flashes: int = 1
    lab_reference_steps: int = 150
    lab_range: tuple = (1700, 1150)
    lab_materials: tuple = MATERIALS
    other_biases: tuple = ('bias_diff_on', 'bias_fo')
    seed: int = 1
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)

    @classmethod
    def quick(cls):
        """Small ROIs and fewer steps (about a minute on two cores)."""
        return cls(steps=15, flashes_per_step=1, adaptive_steps=8, reference_steps=30,
                   reference_flashes=1, counting_flashes=15, counting_levels=(600, 700),
                   roi=CHART_ROI, image_roi=IMAGE_ROI, reference_roi=IMAGE_ROI,
                   images=('astronaut',), lab_steps=40,
                   lab_flashes=1, lab_reference_steps=60,
                   lab_materials=('reference_99', 'leaf', 'bark', 'plaster'),
                   other_biases=())


def make_goal(calibration, sweep_bias, steps, flashes, method, biases, bands=(), start=None,
              stop=None, rig_name=None):
    """Validate a goal over the standard range (or start/stop) at the rig's operating point."""
    lo, hi = SWEEP_RANGES[sweep_bias]
    operating = OPERATING_POINTS.get((rig_name or calibration.name, sweep_bias), {})
    return validate_goal(bands, sweep_bias, lo if start is None else start,
                         hi if stop is None else stop, steps, flashes, method,
                         calibration.band_names, biases, operating)


def _rig(scene, calib, roi, seed):
    from evspec_driver.core.virtual_rig import VirtualRig
    return VirtualRig(scene, calib, seed=seed, encode=False, roi=roi)


def capture_reference(calib, scene, sweep_bias, config, roi=None, bands=(), steps=None,
                      flashes=None, sweep_range=(None, None)):
    """Dense sweep of the flat 99 % panel → :class:`~.normalise.ReferenceMap`."""
    rig = _rig(scene, calib, roi, config.seed)
    goal = make_goal(calib, sweep_bias, steps or config.reference_steps,
                     flashes or config.reference_flashes, METHOD_THRESHOLD, rig.biases, bands,
                     *sweep_range)
    result = run_sweep(rig, goal, stage='raw')
    return ReferenceMap(sweep_bias, result.cube.band_names, result.cube.level,
                        operating_biases=goal.operating_biases)


def _chart_scores(patch_rgb, result):
    scores = chart_eval.chart_delta_e(patch_rgb)
    return {'raw': round(scores['raw'], 2), 'wb': round(scores['wb'], 2),
            'curve': round(scores['curve'], 2),
            'capture_s': round(result.cube.capture_duration_s, 3),
            'flashes': int(result.cube.flashes)}


def chart_experiment(config, scenes_cache, log=print):
    """Colour chart on the portable rig: threshold, adaptive, counting, ideal (+ other biases).

    Returns (summary dict, colour calibration fitted on the threshold sweep's greys,
    reference map, counting calibration, best counting level).
    """
    from evspec_driver.core import calibration as cal
    calib = cal.load_calibration('portable')
    chart_scene, white = scenes_cache['color_chart'], scenes_cache['white']
    bands = tuple(b.name for b in calib.bands)
    band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in calib.bands}
    out = {}
    t0 = time.perf_counter()
    reference = capture_reference(calib, white, 'bias_pr', config, config.reference_roi)
    log(f'reference flat field (bias_pr, {config.reference_steps} x '
        f'{config.reference_flashes}) in {time.perf_counter() - t0:.1f} s')
    masks = chart_eval.patch_masks(chart_scene.render(calib))

    def sweep(method, steps, flashes, sweep_bias='bias_pr', ref=reference, start=None):
        rig = _rig(chart_scene, calib, config.roi, config.seed)
        if method == METHOD_COUNTING:    # the baseline runs at the sensor's own biases
            goal = validate_goal((), sweep_bias, start, start, 1, flashes, METHOD_COUNTING,
                                 calib.band_names, rig.biases, {})
        else:
            goal = make_goal(calib, sweep_bias, steps, flashes, method, rig.biases)
        t = time.perf_counter()
        result = run_sweep(rig, goal, reference=ref, stage='raw', settings=config.adaptive)
        means = chart_eval.patch_means(result.cube.reflectance, masks)
        log(f'  {goal.method_name} {sweep_bias} {goal.steps_per_band} x {flashes}: '
            f'{time.perf_counter() - t:.1f} s')
        return result, means

    threshold, threshold_means = sweep(METHOD_THRESHOLD, config.steps, config.flashes_per_step)
    out['threshold'] = _chart_scores(threshold_means, threshold)
    adaptive, adaptive_means = sweep(METHOD_ADAPTIVE, config.adaptive_steps, 1)
    out['adaptive'] = _chart_scores(adaptive_means, adaptive)
    out['adaptive']['levels'] = adaptive.cube.levels
    plain, plain_means = sweep(METHOD_THRESHOLD, config.adaptive_steps, 1)
    out['threshold_same_flashes'] = _chart_scores(plain_means, plain)
    counting_runs = {}
    for level in (384,) + tuple(config.counting_levels):
        result, means = sweep(METHOD_COUNTING, 1, config.counting_flashes, 'bias_diff_on',
                              None, start=level)
        counting_runs[level] = (_chart_scores(means, result), means)
    best = min(config.counting_levels, key=lambda lv: counting_runs[lv][0]['curve'])
    out['counting'] = dict(counting_runs[best][0], bias='bias_diff_on', level=int(best),
                           candidates={str(lv): counting_runs[lv][0]['curve']
                                       for lv in config.counting_levels})
    out['counting_default_biases'] = dict(counting_runs[384][0], bias='bias_diff_on',
                                          level=384)
    ideal = chart_eval.ideal_patch_rgb(tuple(band_info[b] for b in bands))
    ideal_scores = chart_eval.chart_delta_e(ideal)
    out['ideal'] = {k: round(ideal_scores[k], 2) for k in cc.STAGES}
    out['ideal'].update(capture_s=0.0, flashes=0)
    greys = [g - 1 for g in cc.GREY_PATCHES]
    colour_cal = cc.fit_colour_calibration(
        {b: threshold_means[greys, k] for k, b in enumerate(bands)}, band_info,
        rig=calib.name, sweep_bias='bias_pr', method='threshold',
        operating_biases=dict(reference.operating_biases),
        fitted_on={'scene': 'color_chart', 'distance_m': 0.6, 'patches': list(cc.GREY_PATCHES),
                   'illuminant': cc.ILLUMINANT, 'observer': cc.OBSERVER,
                   'delta_e_1976': {k: out['threshold'][k] for k in cc.STAGES}})
    counting_cal = cc.fit_colour_calibration(
        {b: counting_runs[best][1][greys, k] for k, b in enumerate(bands)}, band_info)
    per_bias = {}
    for bias in config.other_biases:
        t = time.perf_counter()
        ref_bias = capture_reference(calib, white, bias, config, config.reference_roi)
        result, means = sweep(METHOD_THRESHOLD, config.steps, config.flashes_per_step, bias,
                              ref_bias)
        per_bias[bias] = dict(_chart_scores(means, result),
                              operating_biases=OPERATING_POINTS[('portable', bias)])
        log(f'  {bias}: {time.perf_counter() - t:.1f} s')
    per_bias['bias_pr'] = dict(out['threshold'],
                               operating_biases=OPERATING_POINTS[('portable', 'bias_pr')])
    out['by_sweep_bias'] = per_bias
    return out, colour_cal, reference, counting_cal, best


def load_image(name, lines, samples):
    """Load a scikit-image sample resized to the projector frame: (lines, samples, 3) 0–1."""
    import skimage.data
    import skimage.transform
    image = getattr(skimage.data, name)()
    return skimage.transform.resize(image, (lines, samples), order=1,
                                    anti_aliasing=True).astype(np.float32)


def image_experiment(config, scenes_cache, reference, colour_cal, counting_cal,
                     counting_level, log=print):
    """Projected images on the white target: per-channel RMSE (0–255), ours vs counting."""
    from evspec_driver.core import calibration as cal
    from evspec_driver.core.scenes import projected_image_gain
    calib = cal.load_calibration('portable')
    white = scenes_cache['white']
    bands = tuple(b.name for b in calib.bands)
    roi = config.image_roi
    out = {}
    for name in config.images:
        image = load_image(name, calib.scan.lines, calib.scan.samples_per_line)
        rig = _rig(white, calib, roi, config.seed)
        truth = projected_image_gain(rig.render, image)          # (H, W, 3) 0–1
        x0, y0, w, h = roi or (0, 0, rig.width, rig.height)
        window = np.zeros(truth.shape[:2], bool)
        window[y0:y0 + h, x0:x0 + w] = True
        scored = window & rig.render.lit
        t = time.perf_counter()
        goal = make_goal(calib, 'bias_pr', config.steps, config.flashes_per_step,
                         METHOD_THRESHOLD, rig.biases)
        ours = run_sweep(rig, goal, reference=reference, stage='raw', image=image).cube
        rig_c = _rig(white, calib, roi, config.seed)
        goal_c = validate_goal((), 'bias_diff_on', counting_level, counting_level, 1,
                               config.counting_flashes, METHOD_COUNTING, calib.band_names,
                               rig_c.biases, {})
        counting = run_sweep(rig_c, goal_c, stage='raw', image=image).cube
        log(f'  image {name}: {time.perf_counter() - t:.1f} s')
        entry = {}
        for label, cube, calibration in (('threshold', ours, colour_cal),
                                         ('counting', counting, counting_cal)):
            scores = {}
            for stage in cc.STAGES:
                errors = []
                for k, band in enumerate(bands):
                    corrected = calibration.apply(band, cube.reflectance[k], stage)
                    # relative reflectance of the 0.99 white target = 0.99 × projected gain;
                    # the counting baseline's raw values are its own max-scaled counts
                    scale = 1.0 if (label == 'counting' and stage == 'raw') else 0.99
                    gain = np.nan_to_num(corrected / scale, nan=0.0)
                    diff = 255.0 * (np.clip(gain, 0.0, None) - truth[..., k])[scored]
                    errors.append(float(np.sqrt(np.mean(diff ** 2))))
                scores[stage] = {'per_channel': [round(e, 2) for e in errors],
                                 'mean': round(float(np.mean(errors)), 2)}
            scores['capture_s'] = round(cube.capture_duration_s, 3)
            scores['flashes'] = int(cube.flashes)
            entry[label] = scores
        out[name] = entry
    means = {}
    for label in ('threshold', 'counting'):
        means[label] = {stage: round(float(np.mean([out[n][label][stage]['mean']
                                                    for n in config.images])), 2)
                        for stage in cc.STAGES}
    out['mean'] = means
    return out


def _tile(mask, pad=2):
    ys, xs = np.nonzero(mask)
    x0, y0 = max(int(xs.min()) - pad, 0), max(int(ys.min()) - pad, 0)
    return (x0, y0, int(xs.max()) + pad + 1 - x0, int(ys.max()) + pad + 1 - y0)


def materials_experiment(config, log=print):
    """Lab rig, six 650–850 nm bands: normalised spectra of the material panels.

    The lab's 5 ms flood flash makes every pixel of the field fire within microseconds; a
    whole-field capture overflows the Gen3 readout (events dropped). Each panel (and each
    grey patch used for the curve) is therefore swept in its own sensor ROI window — a
    region of interest the sensor reads out alone — with its own flat-field reference.
    Returns the summary dict.
    """
    from scipy import ndimage

    from evspec_driver.core import calibration as cal
    from evspec_driver.core import scenes, spectra
    calib = cal.load_calibration('lab')
    band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in calib.bands}
    bands = calib.band_names
    panels = scenes.make_scene('material_panels', distance_m=0.6)
    chart_scene = scenes.make_scene('color_chart', distance_m=0.6)
    white = scenes.make_scene('plane', distance_m=0.6, material='reference_99')
    t0 = time.perf_counter()

    def tile_sweep(scene, masks):
        roi = _tile(np.logical_or.reduce(masks))
        reference = capture_reference(calib, white, 'bias_pr', config, roi,
                                      steps=config.lab_reference_steps,
                                      flashes=config.lab_flashes, sweep_range=config.lab_range)
        rig = _rig(scene, calib, roi, config.seed)
        goal = make_goal(calib, 'bias_pr', config.lab_steps, config.lab_flashes,
                         METHOD_THRESHOLD, rig.biases, (), *config.lab_range)
        result = run_sweep(rig, goal, reference=reference, stage='raw')
        inner = [ndimage.binary_erosion(m, iterations=3) for m in masks]
        return chart_eval.patch_means(result.cube.reflectance, inner), result

    chart_render = chart_scene.render(calib)
    grey_masks = [chart_render.material_id == spectra.material_id(f'checker_{i:02d}')
                  for i in cc.GREY_PATCHES]
    half = len(grey_masks) // 2     # two tiles of three patches each
    greys = np.concatenate([tile_sweep(chart_scene, grey_masks[:half])[0],
                            tile_sweep(chart_scene, grey_masks[half:])[0]])
    lab_cal = cc.fit_colour_calibration({b: greys[:, k] for k, b in enumerate(bands)},
                                        band_info, rig='lab', sweep_bias='bias_pr',
                                        method='threshold')
    panel_render = panels.render(calib)
    out = {}
    capture = None
    for material in config.lab_materials:
        mask = panel_render.material_id == spectra.material_id(material)
        means, result = tile_sweep(panels, [mask])
        raw = means[0]
        capture = result.cube.capture_duration_s / len(bands)
        corrected = np.array([float(lab_cal.apply(b, np.float32(raw[k])))
                              for k, b in enumerate(bands)])
        truth = np.array([spectra.band_reflectance(material, *band_info[b]) for b in bands])
        error = np.abs(np.nan_to_num(corrected, nan=0.0) - truth)
        name = MATERIAL_LABELS.get(material, material)
        out[name] = {'mae': round(float(error.mean()), 4), 'max_err': round(float(error.max()), 4),
                     'raw_mae': round(float(np.nanmean(np.abs(raw - truth))), 4),
                     'spectrum': [round(float(v), 4) for v in corrected],
                     'truth': [round(float(v), 4) for v in truth]}
        log(f'  {material}: mae {out[name]["mae"]:.4f}')
    summary = {'bands_nm': [band_info[b][0] for b in bands],
               'capture_s_per_band_per_tile': round(capture or 0.0, 3),
               'flash_period_us': flash_period_us(calib, bands[0]),
               'tiles': len(config.lab_materials) + 2, 'sweep': {
                   'bias': 'bias_pr', 'start': config.lab_range[0], 'stop': config.lab_range[1],
                   'steps': config.lab_steps, 'flashes_per_step': config.lab_flashes,
                   'operating_biases': OPERATING_POINTS[('lab', 'bias_pr')]},
               'elapsed_s': round(time.perf_counter() - t0, 1)}
    if 'leaf' in out:
        spectrum, truth = out['leaf']['spectrum'], out['leaf']['truth']
        i650, i750 = bands.index('NIR650'), bands.index('NIR750')
        summary['leaf_red_edge'] = {
            'measured_750_minus_650': round(spectrum[i750] - spectrum[i650], 4),
            'truth_750_minus_650': round(truth[i750] - truth[i650], 4),
            'reproduced': bool(spectrum[i750] - spectrum[i650] >
                               0.5 * (truth[i750] - truth[i650]))}
    return out, summary, lab_cal
