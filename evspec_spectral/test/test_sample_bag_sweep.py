"""The sweeps recorded in ``bags/`` assemble through the replay path, from the bag alone.

What spectral_node does in ``mode:=replay`` — decode each EventPacket, hand every recorded
RigState to :class:`ReplaySweepTracker`, build the cube of each finished sweep (no
reference: ``band_max``) — run here without a ROS graph, then scored against the ground
truth recorded in the same bag. What each bag is: its README.
"""

from pathlib import Path

import numpy as np
from scipy import ndimage

from evspec_driver.core import calibration as cal
from evspec_driver.core import scenes, spectra
from evspec_driver.core.bags import BagReader, deserialize
from evspec_driver.core.event_sources import snapshot_from_rig_state
from evspec_driver.core.evt3 import Evt3Decoder
from evspec_spectral.core import colour_correction as cc
from evspec_spectral.core import normalise
from evspec_spectral.core.cube import build_cube
from evspec_spectral.core.replay import ReplaySweepTracker
from evspec_spectral.core.rig_runner import flash_period_us
from evspec_spectral.core.sweep import METHOD_THRESHOLD, uniform_levels

BAGS = Path(__file__).resolve().parents[2] / 'bags'
LAB_WINDOWS = ('greys_19_21', 'greys_22_24', 'reference_99', 'leaf', 'bark', 'foam',
               'plaster', 'wood', 'cork', 'plastic')
"""Lab session order (bags/lab_panels/README.md): sweeps 1–10 flat field in these windows,
11–12 the chart's grey row, 13–20 the panels (windows 3–10 again)."""


def image_array(msg):
    """(H, W[, C]) array of a 32FC<n> / mono8 / rgb8 Image."""
    if msg.encoding.startswith('32FC'):
        dtype, channels = np.dtype('<f4'), int(msg.encoding[4:])
    else:
        dtype, channels = np.dtype(np.uint8), {'mono8': 1, 'rgb8': 3}[msg.encoding]
    array = np.frombuffer(np.asarray(msg.data).tobytes(), dtype).reshape(
        msg.height, msg.width, channels)
    return array[..., 0] if channels == 1 else array


def replay_bag(name, rig, sweep_ids=None):
    """Replay bag ``name`` as spectral_node does; return ({sweep_id: cube}, truth).

    ``sweep_ids``: only the states (and events) of these sweeps reach the tracker (all
    packets are still decoded, in order). ``truth``: [(sensor time µs, topic, array)].
    """
    calib = cal.load_calibration(rig)
    band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in calib.bands}
    tracker = ReplaySweepTracker(calib.camera.width, calib.camera.height,
                                 flash_period_us(calib, calib.bands[0].name))
    decoder = Evt3Decoder(width=calib.camera.width, height=calib.camera.height)
    finished, truth, ids, current, last_seq = [], [], [], None, None
    with BagReader(BAGS / name) as reader:
        base = reader.start_time_ns
        for topic, msgtype, stamp_ns, cdr in reader.messages():
            msg = deserialize(cdr, msgtype)
            if topic == '/rig_state':
                state = snapshot_from_rig_state(msg)
                current = state.sweep_id or current
                if sweep_ids is None or current in sweep_ids:
                    if state.sweep_id and (not ids or ids[-1] != state.sweep_id):
                        ids.append(state.sweep_id)
                    tracker.on_state(state)
            elif topic == '/events':
                gap = last_seq is not None and msg.seq != last_seq + 1
                last_seq = msg.seq
                events, triggers = decoder.decode(np.asarray(msg.events).view('<u2'))
                if sweep_ids is None or current in sweep_ids:
                    tracker.add(events, triggers, gap)
                finished += tracker.ready()
            elif topic.startswith('/ground_truth/'):
                truth.append(((stamp_ns - base) // 1000, topic, image_array(msg)))
    finished += tracker.ready(force=True)
    assert len(finished) == len(ids), (len(finished), ids)
    cubes = {}
    for sweep_id, sweep in zip(ids, finished):
        goal, merged = sweep.goal()
        cubes[sweep_id] = (goal, build_cube(merged, goal, band_info, stage='raw'))
    return cubes, truth


def truth_at(truth, topic, time_us):
    """Return the ground truth image of ``topic`` in force at sensor time ``time_us``."""
    return [a for t, name, a in truth if name == topic and t <= time_us][-1]


def test_canopy_sweep_replays_into_an_rgb_cube_with_the_scene_colours():
    cubes, truth = replay_bag('masoala_canopy', 'portable')
    ((goal, cube),) = cubes.values()
    assert goal.bands == ('R', 'G', 'B') and goal.sweep_bias == 'bias_pr'
    assert goal.method == METHOD_THRESHOLD and goal.flashes_per_step == 2
    assert sorted(goal.levels) == sorted(int(v) for v in uniform_levels(1800, 975, 30))
    assert cube.flashes == 180 and cube.reference == 'band_max'
    labels = truth_at(truth, '/ground_truth/labels', 0)
    reflectance = truth_at(truth, '/ground_truth/reflectance', 0)
    estimate = cube.reflectance
    seen = np.isfinite(estimate).all(axis=0)
    assert seen[labels == 1].mean() > 0.4 and seen[labels == 2].mean() > 0.4
    # band_max scales each band by its own maximum and the falloff cos/d² is common to all
    # bands: the band ratios (chromaticity) must match the truth up to one constant each
    for a, b in ((0, 1), (2, 1)):
        error = np.log(estimate[a][seen] / estimate[b][seen]) - \
            np.log(reflectance[..., a][seen] / reflectance[..., b][seen])
        error = np.abs(error - np.median(error))
        assert np.median(error) < 0.1 and np.percentile(error, 90) < 0.3, \
            (a, b, np.median(error), np.percentile(error, 90))
    green_over_red = estimate[1] / estimate[0]
    leaf = np.nanmedian(green_over_red[seen & (labels == 1)])
    branch = np.nanmedian(green_over_red[seen & (labels == 2)])
    truth_ratio = np.median(reflectance[..., 1][labels == 1] / reflectance[..., 0][labels == 1])\
        / np.median(reflectance[..., 1][labels == 2] / reflectance[..., 0][labels == 2])
    assert leaf / branch > 0.6 * truth_ratio > 2.0             # leaves greener than bark


def _window(cube):
    return np.isfinite(cube.level).all(axis=0)


def test_lab_sweeps_give_nir_spectra_of_the_panels():
    """Flat field (99 % panel sweeps) + the chart's greys (curve) → leaf and bark spectra."""
    wanted = {1: 'greys_19_21', 2: 'greys_22_24', 4: 'leaf', 5: 'bark',
              11: 'greys_19_21', 12: 'greys_22_24', 14: 'leaf', 15: 'bark'}
    cubes, truth = replay_bag('lab_panels', 'lab', set(wanted))
    assert sorted(cubes) == sorted(wanted)
    calib = cal.load_calibration('lab')
    bands = calib.band_names
    band_info = {b.name: (b.wavelength_nm, b.bandwidth_nm) for b in calib.bands}
    for goal, cube in cubes.values():
        assert goal.bands == bands and len(goal.levels) == 40 and goal.sweep_bias == 'bias_pr'
        assert cube.flashes == 240

    def relative(scene_id, flat_id):
        level = cubes[scene_id][1].level
        flat = cubes[flat_id][1].level
        window = _window(cubes[scene_id][1])
        assert (window == _window(cubes[flat_id][1])).mean() > 0.999   # same sensor window
        rel = np.stack([normalise.relative_reflectance(level[b], 'bias_pr', flat[b])
                        for b in range(len(bands))])
        return rel, window

    # flat field: in its own window every band of the 99 % panel is exactly 0.99
    flat_truth = truth_at(truth, '/ground_truth/reflectance', 0)
    assert np.allclose(flat_truth[_window(cubes[4][1])], 0.99)
    chart = scenes.make_scene('color_chart', distance_m=0.6).render(calib)
    greys = []
    for scene_id, flat_id, first in ((11, 1, 19), (12, 2, 22)):
        rel, window = relative(scene_id, flat_id)
        for patch in range(first, first + 3):
            mask = ndimage.binary_erosion(
                chart.material_id == spectra.material_id(f'checker_{patch:02d}'), iterations=2)
            assert (mask & window).sum() > 50
            greys.append(np.nanmean(rel[:, mask & window], axis=1))
    lab_cal = cc.fit_colour_calibration({b: np.array(greys)[:, k] for k, b in enumerate(bands)},
                                        band_info, rig='lab', sweep_bias='bias_pr',
                                        method='threshold')
    panels_truth = truth_at(truth, '/ground_truth/reflectance', 10**9)
    spectra_measured = {}
    for scene_id, flat_id, material in ((14, 4, 'leaf'), (15, 5, 'bark')):
        rel, window = relative(scene_id, flat_id)
        assert window.sum() == 16 * 16
        raw = np.nanmean(rel[:, window], axis=1)
        expected = panels_truth[window].mean(axis=0)
        assert np.allclose(expected, [spectra.band_reflectance(material, *band_info[b])
                                      for b in bands], atol=1e-4)
        curve = np.array([float(lab_cal.apply(b, np.float32(raw[k])))
                          for k, b in enumerate(bands)])
        assert np.abs(raw - expected).mean() < 0.08, (material, raw, expected)
        assert np.abs(curve - expected).mean() < 0.02, (material, curve, expected)
        spectra_measured[material] = curve
    leaf = spectra_measured['leaf']
    truth_leaf = [spectra.band_reflectance('leaf', *band_info[b]) for b in bands]
    rise = leaf[bands.index('NIR750')] - leaf[bands.index('NIR650')]
    assert rise > 0.8 * (truth_leaf[3] - truth_leaf[0])      # the red edge
    bark = spectra_measured['bark']
    assert np.all(np.diff(bark) > -0.01)                      # bark: no red edge, rising
