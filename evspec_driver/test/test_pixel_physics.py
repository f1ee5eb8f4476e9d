"""Pixel physics of the virtual rig (core/pixel.py): analytic answers and the DESIGN §5 laws."""

import math
from dataclasses import replace

import numpy as np
import pytest

from evspec_driver.core import biases as bias_rules
from evspec_driver.core import calibration as cal
from evspec_driver.core import pixel as px

DEFAULTS = dict(bias_rules.DEFAULT_BIASES)
REFLECTANCES = np.geomspace(0.005, 0.9, 10)   # more than two decades
SCAN_PULSE_US = 0.02                           # laser spot dwell on one pixel: 20 ns
PULSE_PA_PER_R = 1.0e4                         # spot photocurrent per unit reflectance [pA]
AMBIENT_PA_PER_R = 0.4                         # ambient photocurrent per unit reflectance


def _biases(**changes):
    b = dict(DEFAULTS)
    b.update(changes)
    return b


def _pulse_template(reflectance, biases, switches, pulse_us=SCAN_PULSE_US,
                    params=px.DEFAULT_PARAMS):
    """Events of one pixel of reflectance R under the same geometry (pure pixel chain)."""
    r = np.atleast_1d(np.asarray(reflectance, dtype=np.float64))
    i_p = PULSE_PA_PER_R * r
    i_dc = AMBIENT_PA_PER_R * r + (params.dark_current_fa * 1e-3 if switches.dark_current
                                   else 0.0)
    delta = px.log_step(i_p, i_dc)
    tau_on = px.time_constant_us(i_p + i_dc, biases, params, switches)
    tau_off = px.time_constant_us(i_dc, biases, params, switches)
    th_on, th_off = px.contrast_thresholds(biases, params)
    return px.pulse_events(delta, pulse_us, tau_on, tau_off, th_on, th_off,
                           px.refractory_period_us(biases, params, switches))


def _fires(reflectance, biases, switches, **kw):
    """Bool per reflectance: the pixel emits at least one ON event (noise-free)."""
    tmpl = _pulse_template(reflectance, biases, switches, **kw)
    out = np.zeros(np.atleast_1d(reflectance).size, bool)
    out[tmpl.pixel[(tmpl.polarity == 1) & (tmpl.margin >= 0)]] = True
    return out


def _highest_firing(name, values, switches, reflectances=REFLECTANCES, **fixed):
    """Highest bias value of a sweep at which each reflectance still fires (NaN: never)."""
    best = np.full(reflectances.size, np.nan)
    for v in values:
        fires = _fires(reflectances, _biases(**{name: int(v)}, **fixed), switches)
        best[fires] = v
    return best


def _lowest_firing(name, values, switches, reflectances=REFLECTANCES, **fixed):
    """Lowest bias value of a sweep at which each reflectance fires (NaN: never)."""
    best = np.full(reflectances.size, np.nan)
    for v in sorted(values, reverse=True):
        fires = _fires(reflectances, _biases(**{name: int(v)}, **fixed), switches)
        best[fires] = v
    return best


def test_default_thresholds_are_a_quarter_log_unit():
    on, off = px.contrast_thresholds(DEFAULTS)
    assert on == pytest.approx(0.25)
    assert 0.2 <= off <= 0.3
    assert off == pytest.approx(0.25 * (299 - 221) / (384 - 299))
    higher, _ = px.contrast_thresholds(_biases(bias_diff_on=500))
    assert higher == pytest.approx(0.25 * (500 - 299) / 85)


def test_cutoff_grows_with_photocurrent_and_is_capped_by_bias_fo():
    i = np.geomspace(1e-3, 1e5, 50)
    f = px.cutoff_hz(i, DEFAULTS)
    assert np.all(np.diff(f) > 0)
    # low light: proportional to the photocurrent with the bias_pr gain
    assert f[0] == pytest.approx(px.DEFAULT_PARAMS.pr_hz_per_pa * i[0], rel=1e-3)
    # bright light: the source-follower cap
    assert f[-1] == pytest.approx(px.DEFAULT_PARAMS.fo_cutoff_hz, rel=0.01)
    assert px.cutoff_hz(1e5, _biases(bias_fo=1727)) == pytest.approx(
        10 * px.DEFAULT_PARAMS.fo_cutoff_hz, rel=0.1)
    assert px.cutoff_hz(1e-3, _biases(bias_pr=1550)) == pytest.approx(10 * f[0], rel=1e-3)
    ideal = px.PhysicsSwitches.ideal()
    assert np.isinf(px.cutoff_hz(1.0, DEFAULTS, switches=ideal))
    assert px.time_constant_us(1.0, DEFAULTS, switches=ideal) == 0.0
    tau = px.time_constant_us(i, DEFAULTS)
    assert tau == pytest.approx(1e6 / (2 * math.pi * f))


def test_pulse_peak_and_crossing_times_match_the_exponential():
    delta, tp, ton, toff, th = 6.0, 0.05, 0.2, 40.0, 0.25
    peak = delta * (1 - math.exp(-tp / ton))
    assert px.pulse_peak(delta, tp, ton) == pytest.approx(peak)
    tmpl = px.pulse_events(delta, tp, ton, toff, th, th, refractory_us=0.0)
    on_t = tmpl.t_us[tmpl.polarity == 1]
    levels = th * np.arange(1, on_t.size + 1)
    assert on_t.size == int(peak // th)
    assert on_t == pytest.approx(-ton * np.log1p(-levels / delta))
    # OFF events: every θ on the way down from the last ON level, t = τ_p + τ_off ln(V_p/v)
    off_t = tmpl.t_us[tmpl.polarity == 0]
    top = levels[-1]
    off_levels = top - th * np.arange(1, off_t.size + 1)
    assert off_levels[-1] > 0 and off_levels[-1] - th <= 0
    assert off_t == pytest.approx(tp + toff * np.log(peak / off_levels))


def test_ideal_pixel_is_blind_to_reflectance():
    """Matsuda's ideal pixel: ΔL = ln(1 + E_p/E_a), the reflectance cancels."""
    ideal = px.PhysicsSwitches.ideal()
    counts = [_pulse_template(r, DEFAULTS, ideal).size for r in REFLECTANCES]
    assert len(set(counts)) == 1 and counts[0] > 2
    best = _highest_firing('bias_diff_on', range(374, 1801, 5), ideal)
    assert np.all(np.isfinite(best))
    assert np.unique(best).size == 1


def test_real_pixel_highest_firing_diff_on_rises_with_reflectance():
    """Bandwidth on: the dark pixel cannot swing as far in a 20 ns pulse."""
    sw = px.PhysicsSwitches()
    best = _highest_firing('bias_diff_on', range(374, 1801, 2), sw)
    assert np.all(np.isfinite(best)), f'every reflectance fires at the lowest threshold: {best}'
    assert np.all(np.diff(best) > 0), f'not strictly monotone over R 0.005..0.9: {best}'
    assert best[-1] - best[0] > 200
    # the analytic inverse agrees with the event chain
    tmpl = _pulse_template(REFLECTANCES, DEFAULTS, sw)
    assert np.all(np.abs(px.highest_firing_diff_on(tmpl.peak) - best) <= 2)


def test_lowest_firing_bias_fo_and_bias_pr_fall_with_reflectance():
    """Sweeping the bandwidth biases instead of the threshold orders reflectances too.

    Over two decades of R the lowest firing bias_fo / bias_pr never rises with R and falls
    strictly over the darker decade, where the photocurrent-limited pole dominates; at the
    bright end the source-follower cap (fo) or the sweep's lower limit (pr) takes over.
    """
    sw = px.PhysicsSwitches()
    refl = np.geomspace(0.009, 0.9, 8)
    fo = _lowest_firing('bias_fo', range(1250, 1801, 5), sw, refl, bias_diff_on=600,
                        bias_refr=1300)
    pr = _lowest_firing('bias_pr', range(975, 1801, 5), sw, refl, bias_diff_on=600)
    for name, best in (('bias_fo', fo), ('bias_pr', pr)):
        assert np.all(np.isfinite(best)), (name, best)
        assert np.all(np.diff(best) <= 0), (name, best)
        assert np.all(np.diff(best[:4]) < 0), (name, best)
        assert best[0] - best[-1] >= 200, (name, best)


def test_refractory_period_suppresses_events_within_it():
    # a 5 ms flood flash on a fast pixel: the rise outlasts several refractory periods
    sw = px.PhysicsSwitches()
    params = px.DEFAULT_PARAMS
    delta, tp, ton, toff = 3.0, 5000.0, 800.0, 2000.0
    th_on, th_off = px.contrast_thresholds(DEFAULTS)
    counts = {}
    for refr_bias in (1300, 1500, 1800):
        refr = px.refractory_period_us(_biases(bias_refr=refr_bias), params, sw)
        tmpl = px.pulse_events(delta, tp, ton, toff, th_on, th_off, refr)
        t = np.sort(tmpl.t_us)
        assert np.all(np.diff(t) >= refr - 1e-9), f'events closer than {refr} us'
        counts[refr_bias] = tmpl.size
    assert px.refractory_period_us(_biases(bias_refr=1300)) > \
        px.refractory_period_us(DEFAULTS) > px.refractory_period_us(_biases(bias_refr=1800))
    assert counts[1300] < counts[1500] < counts[1800]
    no_refr = px.pulse_events(delta, tp, ton, toff, th_on, th_off, 0.0)
    assert np.count_nonzero(no_refr.polarity == 1) == int(
        px.pulse_peak(delta, tp, ton) // th_on)
    assert px.refractory_period_us(DEFAULTS, switches=replace(sw, refractory=False)) == 0.0


def test_refractory_hold_loses_fast_changes():
    # a 20 ns laser pulse: the whole swing happens inside the hold, so one ON event only
    tmpl = px.pulse_events(6.0, 0.02, 0.01, 30.0, 0.25, 0.23,
                           refractory_us=px.refractory_period_us(DEFAULTS))
    assert np.count_nonzero(tmpl.polarity == 1) == 1
    free = px.pulse_events(6.0, 0.02, 0.01, 30.0, 0.25, 0.23, refractory_us=0.0)
    assert np.count_nonzero(free.polarity == 1) > 10


def test_readout_delays_and_drops_a_burst_and_counts_the_drops():
    service = px.readout_service_ns(50.0)
    assert service == 20
    n, depth = 20000, 8192
    t = np.zeros(n, np.int64)
    t = np.concatenate([t, [10_000_000]])            # one lonely event 10 ms later
    for backend in ('numpy', 'numba'):
        out, keep, free, dropped = px.readout_ns(t, service, depth, backend=backend)
        assert dropped == n - depth - 1
        assert np.count_nonzero(keep) == depth + 2
        assert np.array_equal(out[:depth + 1], np.arange(depth + 1) * service)
        assert keep[-1] and out[-1] == 10_000_000       # no queue left: no delay
        assert free == 10_000_000 + service
    # the float wrapper, and a state carried from a previous call
    out_us, keep, free_us, dropped = px.readout(np.array([0.0, 0.0, 0.0]), 50.0, 100,
                                                free_us=1.0)
    assert dropped == 0 and out_us == pytest.approx([1.0, 1.02, 1.04])
    assert free_us == pytest.approx(1.06)


def test_readout_leaves_sparse_events_alone():
    t = np.arange(0, 1_000_000, 100, dtype=np.int64)      # 10 Mev/s < 50 Mev/s
    out, keep, _, dropped = px.readout_ns(t, 20, 8192)
    assert dropped == 0 and keep.all() and np.array_equal(out, t)


def test_latency_grows_as_light_drops_and_jitter_with_it():
    tm = cal.load_calibration('portable').scan.time_map
    i_rel = np.geomspace(1e-3, 10.0, 30)
    lat = px.latency_us(i_rel, tm)
    assert np.all(np.diff(lat) < 0)
    assert lat == pytest.approx(cal.latency_us(tm, i_rel))
    jit = px.jitter_sigma_us(lat, tm)
    assert np.all(np.diff(jit) < 0) and jit[-1] >= px.DEFAULT_PARAMS.jitter_floor_us
    off = replace(px.DEFAULT_SWITCHES, latency=False, jitter=False)
    assert np.all(px.latency_us(i_rel, tm, off) == 0)
    assert np.all(px.jitter_sigma_us(lat, tm, switches=off) == 0)
    # a parameter override replaces the calibration's law
    custom = replace(px.DEFAULT_PARAMS, latency_offset_us=1.0, latency_coeffs=(0.5,))
    assert custom.time_map(tm).latency_coeffs == (0.5,)


def test_periodic_baseline_is_the_steady_state():
    delta, tp, period, ton, toff = 3.0, 5000.0, 10000.0, 2000.0, 30000.0
    low = float(px.periodic_baseline(delta, tp, period, ton, toff))
    high = low + (delta - low) * (1 - math.exp(-tp / ton))
    assert high * math.exp(-(period - tp) / toff) == pytest.approx(low)
    assert px.periodic_baseline(delta, 0.02, 16667.0, 0.1, 100.0) < 1e-12
    # with the baseline the OFF chain ends before the next pulse
    tmpl = px.pulse_events(delta - low, tp, ton, toff, 0.25, 0.23, 100.0,
                           decay_offset_log=low)
    assert tmpl.size and tmpl.t_us.max() < period


def test_background_rate_grows_with_light():
    rate = px.background_rate_hz(np.array([0.0, 1.0, 100.0]))
    assert rate[0] == pytest.approx(px.DEFAULT_PARAMS.ba_rate_hz)
    assert np.all(np.diff(rate) > 0)
    off = replace(px.DEFAULT_SWITCHES, background_activity=False)
    assert np.all(px.background_rate_hz(np.ones(3), switches=off) == 0)


def test_threshold_mismatch_is_fixed_per_seed():
    on, off = px.mismatch_factors((240, 320), 7, 0.03)
    on2, _ = px.mismatch_factors((240, 320), 7, 0.03)
    other, _ = px.mismatch_factors((240, 320), 8, 0.03)
    assert np.array_equal(on, on2) and not np.array_equal(on, other)
    assert on.std() == pytest.approx(0.03, rel=0.05) and on.mean() == pytest.approx(1, abs=1e-3)
    assert abs(np.corrcoef(on.ravel(), off.ravel())[0, 1]) < 0.02


def test_noise_makes_near_threshold_events_candidates():
    tmpl = px.pulse_events([0.2, 1.0], 1.0, 0.0, 0.0, 0.25, 0.25, 0.0, noise_sigma=0.02,
                           noise_span=4.0)
    first = tmpl.first_on_margin
    assert first[0] == pytest.approx(0.2 - 0.25)          # a candidate below threshold
    assert first[1] == pytest.approx(0.75)
    quiet = px.pulse_events([0.2, 1.0], 1.0, 0.0, 0.0, 0.25, 0.25, 0.0)
    assert 0 not in quiet.pixel


def test_fast_normals_are_standard():
    z = px.standard_normal_fast(np.random.default_rng(1), 200_000)
    assert z.dtype == np.float32
    assert abs(float(z.mean())) < 0.01 and float(z.std()) == pytest.approx(1.0, abs=0.01)


def test_collection_area_and_log_step():
    p = px.DEFAULT_PARAMS
    expected = (15e-6) ** 2 * 0.25 * 0.9 / (4 * 1.4 ** 2)
    assert px.sensor_collection_m2(p) == pytest.approx(expected)
    assert px.log_step(9.0, 1.0) == pytest.approx(math.log(10.0))
    with pytest.raises(px.PixelError):
        px.log_step(1.0, 0.0)
    with pytest.raises(px.PixelError):
        px.PixelParams(fill_factor=0.0)
