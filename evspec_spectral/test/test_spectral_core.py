"""Core unit tests with analytic answers: goals, estimator, assembly, normalisation, colour."""

import numpy as np
import pytest

from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_spectral.core import adaptive, assembly, chart, colour_correction as cc
from evspec_spectral.core import normalise, program, sweep, threshold

BANDS = ('R', 'G', 'B')


# --- goals --------------------------------------------------------------------------------

def _goal(**kw):
    args = dict(bands=[], sweep_bias='bias_pr', start=1800, stop=975, steps=30,
                flashes_per_step=2, method=sweep.METHOD_THRESHOLD, band_names=BANDS)
    args.update(kw)
    return sweep.validate_goal(**args)


def test_valid_goal_resolves_bands_and_levels():
    goal = _goal()
    assert goal.bands == BANDS and len(goal.levels) == 30
    assert goal.levels[0] == 1800 and goal.levels[-1] == 975
    assert goal.flashes_per_band == 60 and goal.total_steps == 90
    counting = _goal(method=sweep.METHOD_COUNTING, sweep_bias='bias_diff_on', start=700,
                     stop=700, steps=0)
    assert counting.levels == (700,) and counting.steps_per_band == 1


@pytest.mark.parametrize('changes, words', [
    (dict(bands=['R', 'nir']), "unknown band(s) 'nir'"),
    (dict(sweep_bias='bias_refr'), 'not sweepable'),
    (dict(sweep_bias='bias_diff'), 'not sweepable'),
    (dict(start=2000), 'start = 2000 outside the bias_pr range [975, 1800]'),
    (dict(stop=900), 'stop = 900 outside'),
    (dict(steps=0), 'steps is 0'),
    (dict(steps=1), 'steps must be >= 2'),
    (dict(flashes_per_step=0), 'flashes_per_step must be in [1, 255]'),
    (dict(start=1000, stop=1000), 'nothing to sweep'),
    (dict(method=7), 'unknown method 7'),
    (dict(steps=900), 'do not fit in 826 codes'),
    (dict(sweep_bias='bias_fo', start=1800, stop=1250), 'bias_refr must be <= 1350'),
])
def test_bad_goals_are_invalid_with_a_clear_message(changes, words):
    with pytest.raises(sweep.SweepError) as error:
        _goal(**changes)
    assert error.value.code == sweep.SweepError.INVALID_GOAL
    assert words in str(error.value)


def test_bias_laws_are_analytic():
    assert sweep.hardness([1000, 1100], 'bias_pr').tolist() == [-1000, -1100]
    assert sweep.hardness([400], 'bias_diff_on').tolist() == [400]
    r = sweep.response_from_level(np.array([1000.0, 1300.0]), 'bias_pr')
    assert r[0] / r[1] == pytest.approx(10.0)           # 300 codes = one decade
    assert sweep.response_from_level(599.0, 'bias_diff_on') == pytest.approx(300.0)
    level = sweep.level_offset_for_ratio(0.1, 'bias_pr', 1200.0)
    assert level == pytest.approx(1500.0)
    assert sweep.level_offset_for_ratio(0.5, 'bias_diff_on', 899.0) == pytest.approx(599.0)


def test_safe_order_respects_cross_rules():
    from evspec_driver.core.biases import DEFAULT_BIASES
    order = program.safe_order(DEFAULT_BIASES, {'bias_fo': 1380, 'bias_refr': 1300})
    assert order == [('bias_refr', 1300), ('bias_fo', 1380)]      # refr first, then fo
    back = program.safe_order({**DEFAULT_BIASES, 'bias_fo': 1380, 'bias_refr': 1300},
                              {'bias_fo': 1477, 'bias_refr': 1500})
    assert back == [('bias_fo', 1477), ('bias_refr', 1500)]


# --- threshold estimator ------------------------------------------------------------------

def _fired(levels, thresholds, flashes, harder_up, rng=None, noise_codes=0.0):
    """Synthetic fired counts: pixel fires when the level is easier than its threshold."""
    levels = np.asarray(levels, float)[:, None]
    t = np.asarray(thresholds, float)[None, :]
    margin = (t - levels) if harder_up else (levels - t)
    if noise_codes:
        z = rng.standard_normal((flashes,) + margin.shape)
        return (margin[None] + noise_codes * z > 0).sum(0)
    return np.where(margin > 0, flashes, 0)


def test_step_response_gives_the_midpoint_and_half_firing_gives_the_level():
    levels = np.arange(400, 1001, 50)
    thresholds = np.array([525.0, 760.0, 999.0])
    fired = _fired(levels, thresholds, 2, True)
    est = threshold.estimate_threshold(levels, [2] * len(levels), fired, 'bias_diff_on', (1, 3))
    assert est.level.ravel().tolist() == pytest.approx([525.0, 775.0, 975.0])
    assert est.highest_step.ravel().tolist() == [2, 7, 11]
    # a pixel firing in half the flashes at 700 has its threshold there
    fired = np.zeros((len(levels), 1))
    fired[levels < 700] = 4
    fired[levels == 700] = 2
    est = threshold.estimate_threshold(levels, [4] * len(levels), fired, 'bias_diff_on', (1, 1))
    assert float(est.level[0, 0]) == pytest.approx(700.0)


def test_noisy_crossing_is_unbiased_with_repeated_flashes():
    rng = np.random.default_rng(3)
    levels = np.arange(975, 1801, 25)
    truth = rng.uniform(1100, 1700, 4000)
    fired = _fired(levels, truth, 8, False, rng, noise_codes=15.0)
    est = threshold.estimate_threshold(levels, [8] * len(levels), fired, 'bias_pr', (1, 4000))
    error = est.level.ravel() - truth
    assert abs(error.mean()) < 1.5 and error.std() < 8.0     # sub-step (25 codes) precision


def test_lowest_firing_pr_and_status_flags():
    levels = [1800, 1500, 1200, 1000]            # given in any order
    thresholds = [1350.0, 900.0, 1900.0]         # inside, below range (saturated), none
    fired = _fired(levels, thresholds, 1, False)
    est = threshold.estimate_threshold(levels, [1] * 4, fired, 'bias_pr', (1, 3))
    assert float(est.level[0, 0]) == pytest.approx(1350.0)
    assert est.status.ravel().tolist() == [threshold.VALID, threshold.SATURATED,
                                           threshold.NO_RESPONSE]
    assert np.isnan(est.level[0, 2]) and est.levels.tolist() == [1800, 1500, 1200, 1000]


def test_dropped_events_and_a_spurious_fire_do_not_move_the_estimate():
    levels = np.arange(400, 1001, 50)
    fired = _fired(levels, [760.0], 4, True).astype(float)
    clean = threshold.estimate_threshold(levels, [4] * 13, fired, 'bias_diff_on', (1, 1))
    fired[0:3] -= 3                  # the readout lost 3 of 4 events at the easiest levels
    fired[11] = 1                    # one background event at a hard level
    dirty = threshold.estimate_threshold(levels, [4] * 13, fired, 'bias_diff_on', (1, 1))
    assert float(dirty.level[0, 0]) == pytest.approx(float(clean.level[0, 0]))


def test_repeated_levels_merge():
    levels, flashes = [500, 600, 500], [1, 1, 1]
    fired = np.array([[1, 0], [0, 0], [1, 0]])
    unique, n, f = threshold.merge_levels(levels, flashes, fired)
    assert unique.tolist() == [500, 600] and n.tolist() == [2, 1]
    assert f[:, 0].tolist() == [2, 0]


# --- assembly -----------------------------------------------------------------------------

def _flash_stream(starts_us, pixels, width=8, extra_on=0):
    """Triggers at ``starts_us`` and one ON event per listed pixel 50 µs later."""
    events, triggers = [], []
    for t in starts_us:
        triggers.append((t, 0, 1))
        for k, (x, y) in enumerate(pixels):
            for repeat in range(1 + extra_on):
                events.append((t + 50 + k + 10 * repeat, x, y, 1))
            events.append((t + 3000 + k, x, y, 0))                 # OFF: ignored
    ev = np.array(sorted(events), dtype=EVENT_DTYPE)
    return ev, np.array(triggers, dtype=TRIGGER_DTYPE)


def test_events_are_assigned_to_steps_by_effective_time_and_settle():
    asm = assembly.SweepAssembler(8, 4, 1000, settle_time_us=200, count_events=True)
    asm.set_segment(0, None)
    asm.set_segment(1000, (0, 500))
    asm.set_segment(3100, (0, 600))          # change mid-flash 3: flash 3 straddles
    asm.set_segment(5000, None)
    ev, tr = _flash_stream([1000, 2000, 3000, 4000], [(1, 0), (2, 3)], extra_on=2)
    asm.add(ev[:7], tr[:2])                  # packets split anywhere
    asm.add(ev[7:], tr[2:])
    asm.flush(6000)
    first, second = asm.steps[(0, 500)], asm.steps[(0, 600)]
    # flash at 1000 is settling (< 1000 + 200), 2000 counts; 3000 straddles the 3100 change;
    # 4000 is the first of step 600 (>= 3100 + 200)
    assert first.flashes == 1 and second.flashes == 1
    assert asm.counters['flashes_settling'] == 1 and asm.counters['flashes_straddling'] == 1
    assert first.fired.reshape(4, 8)[0, 1] == 1 and first.fired.sum() == 2
    assert first.on_counts.reshape(4, 8)[3, 2] == 3          # three ON in the flash
    assert asm.capture_span_us() == 5000 - 2000


def test_flash_limit_and_period_timing():
    asm = assembly.SweepAssembler(8, 4, 1000, flash_timing='period')
    asm.set_segment(0, (0, 500), max_flashes=2)
    ev, _ = _flash_stream([0, 1000, 2000, 3000], [(0, 0)])
    asm.add(ev)
    asm.flush(4000)
    assert asm.steps[(0, 500)].flashes == 2 and asm.counters['flashes_surplus'] >= 1


def test_merged_by_sums_steps():
    asm = assembly.SweepAssembler(4, 1, 1000)
    asm.set_segment(0, (0, (1, 2, 3)))
    asm.set_segment(2000, (0, (9, 2, 3)))
    ev, tr = _flash_stream([0, 1000, 2000], [(0, 0)], width=4)
    asm.add(ev, tr)
    asm.flush(3000)
    merged = asm.merged_by(lambda key: (key[0], key[1][1]))
    assert list(merged.steps) == [(0, 2)] and merged.steps[(0, 2)].flashes == 3


# --- normalisation, counting --------------------------------------------------------------

def test_relative_reflectance_against_the_panel_is_analytic():
    ref = np.full((2, 2), 1100.0, np.float32)
    level = np.array([[1100.0, 1400.0], [np.nan, 1100.0 - 300 * np.log10(0.5 / 0.99)]])
    out = normalise.relative_reflectance(level, 'bias_pr', ref)
    assert out[0, 0] == pytest.approx(0.99) and out[0, 1] == pytest.approx(0.099)
    assert np.isnan(out[1, 0]) and out[1, 1] == pytest.approx(0.5, rel=1e-5)
    on = normalise.relative_reflectance(np.array([[449.0]]), 'bias_diff_on',
                                        np.array([[599.0]]))
    assert on[0, 0] == pytest.approx(0.99 * 150 / 300)
    counts = normalise.counting_response(np.array([0, 5, 10, 20]), 10, (2, 2))
    assert counts.ravel().tolist() == [0.0, 0.25, 0.5, 1.0]


def test_reference_map_round_trip_and_hole_filling(tmp_path):
    level = np.full((3, 4, 5), 1200.0, np.float32)
    level[1, 0, 0] = np.nan
    ref = normalise.ReferenceMap('bias_pr', BANDS, level, operating_biases={'bias_fo': 1800})
    ref.save(tmp_path / 'ref.npz')
    back = normalise.ReferenceMap.load(tmp_path / 'ref.npz')
    assert back.band_names == BANDS and back.operating_biases == {'bias_fo': 1800}
    assert back.band_level('G', (4, 5))[0, 0] == pytest.approx(1200.0)
    with pytest.raises(normalise.ReferenceError, match="no band 'NIR650'"):
        back.band_level('NIR650')
    (tmp_path / 'bad.npz').write_bytes(b'not a zip')
    with pytest.raises(normalise.ReferenceError, match='bad.npz'):
        normalise.ReferenceMap.load(tmp_path / 'bad.npz')


# --- adaptive -----------------------------------------------------------------------------

def test_informative_range_follows_the_reference_and_the_bias_law():
    settings = adaptive.AdaptiveSettings(min_reflectance=0.0099, margin_fraction=0.0)
    ref = np.full((10, 10), 1100.0)
    lo, hi = adaptive.informative_range(1800, 975, 'bias_pr', ref, settings)
    # 0.99 → 1100; 0.0099 is a hundred times darker: 600 codes easier (higher pr)
    assert (lo, hi) == (1700, 1100)
    assert adaptive.informative_range(1800, 975, 'bias_pr', None, settings) == (1800, 975)
    levels = adaptive.coarse_levels(1700, 1100, 7, settings)
    assert levels == [1100, 1200, 1300, 1400, 1500, 1600, 1700]


def test_refinement_splits_the_most_crowded_interval():
    used = [1000, 1100, 1200, 1300]
    estimates = np.concatenate([np.full(90, 1150.0), np.full(10, 1250.0)])
    new = adaptive.refinement_levels(used, estimates, 2, 'bias_pr')
    assert new[0] == 1150 and len(new) == 2


# --- colour -------------------------------------------------------------------------------

def test_isotonic_curve_and_white_balance():
    assert cc.isotonic_increasing([1, 3, 2, 4]).tolist() == [1, 2.5, 2.5, 4]
    curve = cc.fit_curve([0.1, 0.2, 0.4], [0.05, 0.2, 0.5])
    assert curve(np.array([0.1, 0.2, 0.4])) == pytest.approx([0.05, 0.2, 0.5], rel=1e-5)
    values = curve(np.linspace(0.01, 2.0, 50))
    assert np.all(np.diff(values) > 0)                         # monotone incl. extrapolation
    assert cc.fit_white_balance([1.0, 2.0], [2.0, 4.0]) == pytest.approx(2.0)


def test_chart_ground_truth_and_ideal_bound():
    lab, xyz = cc.chart_reference()
    assert lab.shape == (24, 3) and 90 < lab[18, 0] < 100      # white patch L* ≈ 96
    assert cc.delta_e_1976(lab, lab).max() == 0.0
    ideal = chart.chart_delta_e(chart.ideal_patch_rgb())
    assert ideal['raw'] == pytest.approx(7.99, abs=0.05)       # three laser lines
    perfect_grey = chart.chart_delta_e(chart.ideal_patch_rgb() * 0.5)
    assert perfect_grey['raw'] > 15 and perfect_grey['wb'] < 8.5   # wb undoes a gain


def test_colour_calibration_file_round_trip_and_errors(tmp_path):
    greys = {b: cc.grey_reflectance(w, 2.0) * 0.8 for b, w in zip(BANDS, (638, 520, 450))}
    cal = cc.fit_colour_calibration(greys, {b: (w, 2.0) for b, w in zip(BANDS, (638, 520, 450))},
                                    sweep_bias='bias_pr', operating_biases={'bias_fo': 1800},
                                    reference_file='ref.npz')
    assert cal.channels['R'].white_balance == pytest.approx(1.25)
    path = tmp_path / 'colour.yaml'
    cal.save(path)
    back = cc.ColourCalibration.load(path)
    assert back.operating_biases == {'bias_fo': 1800}
    assert back.reference_path() == tmp_path / 'ref.npz'
    x = np.float32(greys['G'][2])
    assert back.apply('G', x) == pytest.approx(cc.grey_reflectance(520, 2.0)[2], rel=1e-4)
    assert back.apply('NIR650', x) == x                      # unknown band: unchanged
    path.write_text(path.read_text().replace('white_balance: 1.25', 'white_balance: abc'))
    with pytest.raises(cc.CalibrationFileError, match="key 'channels.R'"):
        cc.ColourCalibration.load(path)
    (tmp_path / 'other.yaml').write_text('format: something_else\n')
    with pytest.raises(cc.CalibrationFileError, match="key 'format'"):
        cc.ColourCalibration.load(tmp_path / 'other.yaml')


def test_rgb_band_picking():
    assert chart.rgb_band_indices([450, 520, 638]) == (2, 1, 0)
    assert chart.rgb_band_indices([650, 700, 850]) is None
