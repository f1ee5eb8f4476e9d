"""Event-pixel model of the virtual rig: photocurrent → log photoreceptor → change detector.

The model of DESIGN §5, in closed form (no time stepping). Reference: ``docs/physics.md``,
which lists every parameter with its formula, unit, default and the source of the default.

Signal chain of one pixel, all in natural-log units of photocurrent:

1. Photocurrent ``I = I_pulse + I_ambient + I_dark`` [pA] (:func:`sensor_collection_m2`
   converts irradiance × responsivity into a pixel photocurrent).
2. Log photoreceptor followed by a first-order low-pass whose cutoff grows with the
   photocurrent and is capped by the source follower (:func:`cutoff_hz`):
   ``1/f_c = 1/(k_pr · I) + 1/f_fo`` with ``k_pr`` set by ``bias_pr`` and ``f_fo`` by
   ``bias_fo``. During a rectangular light pulse of log step
   ``ΔL = ln((I_p + I_dc)/I_dc)`` and length ``τ_p`` the filtered signal follows
   ``V(t) = ΔL (1 − exp(−t/τ_on))``, ``τ_on = 1/(2π f_c(I_p + I_dc))``; after the pulse it
   decays as ``V_peak exp(−(t − τ_p)/τ_off)``, ``τ_off = 1/(2π f_c(I_dc))``.
3. Change detector: an ON event when ``V − r ≥ θ_on``, an OFF event when ``r − V ≥ θ_off``
   (``r`` = reference level), thresholds ``θ = κ · |bias_diff_on/off − bias_diff|`` times a
   per-pixel mismatch factor. After an event the detector is held in reset for the
   refractory period (``bias_refr``); the new reference is the signal at its end, so any
   change during the hold is lost (DVS pixel behaviour). Event times follow from inverting
   the exponentials (:func:`pulse_events`).
4. Temporal noise decides *whether* an event near threshold fires (comparator noise of
   ``noise_sigma`` log units), latency ``latency_us(I_rel)`` (the calibration's TimeMap
   law) and Gaussian jitter decide *when* it is seen; background activity adds leak /
   shot-noise events whose rate grows with the light; the readout serialises events at
   ``readout_rate_mev_s`` and drops them when its FIFO overflows (:func:`readout`).

Units: photocurrent [pA], time [µs], frequency [Hz], log contrast [natural-log units].
Pure numpy (+ scipy for the normal quantile table); numba is optional, only for the exact
readout loop under overload.
"""

import math
from dataclasses import asdict, dataclass

import numpy as np

from evspec_driver.core import biases as bias_rules
from evspec_driver.core import calibration as cal

__all__ = [
    'PixelParams', 'PhysicsSwitches', 'PulseTemplate', 'PixelError', 'DEFAULT_PARAMS',
    'DEFAULT_SWITCHES', 'sensor_collection_m2', 'contrast_per_code', 'contrast_thresholds',
    'photoreceptor_gain_hz_per_pa', 'source_follower_cutoff_hz', 'cutoff_hz',
    'time_constant_us', 'refractory_period_us', 'log_step', 'pulse_peak',
    'periodic_baseline',
    'pulse_events', 'mismatch_factors', 'background_rate_hz', 'latency_us',
    'jitter_sigma_us', 'readout', 'readout_ns', 'readout_service_ns', 'NO_EVENT_NS',
    'normal_quantiles', 'standard_normal_fast', 'uniform_u16',
    'highest_firing_diff_on',
]

TWO_PI = 2.0 * math.pi
PA = 1e-12  # [A] per pA


class PixelError(ValueError):
    """An invalid pixel parameter or input array (names the parameter)."""


@dataclass(frozen=True)
class PhysicsSwitches:
    """Which effects of the pixel model are simulated (all on by default).

    ``bandwidth``: photocurrent-dependent low-pass (off: instantaneous, Matsuda's ideal
    pixel); ``dark_current``; ``ambient`` light; ``mismatch`` (per-pixel thresholds);
    ``temporal_noise`` (comparator noise near threshold); ``refractory`` (reset hold);
    ``background_activity`` (leak / shot-noise events); ``latency`` (TimeMap law);
    ``jitter`` (timing noise); ``readout_limit`` (serial readout + FIFO drops);
    ``steady_state`` (pulses repeat every frame: each starts from the periodic baseline of
    :func:`periodic_baseline` instead of a fully relaxed pixel).
    """

    bandwidth: bool = True
    dark_current: bool = True
    ambient: bool = True
    mismatch: bool = True
    temporal_noise: bool = True
    refractory: bool = True
    background_activity: bool = True
    latency: bool = True
    jitter: bool = True
    readout_limit: bool = True
    steady_state: bool = True

    @classmethod
    def ideal(cls):
        """Return Matsuda's ideal pixel: only log compression and thresholds (+ ambient)."""
        return cls(bandwidth=False, dark_current=False, ambient=True, mismatch=False,
                   temporal_noise=False, refractory=False, background_activity=False,
                   latency=False, jitter=False, readout_limit=False, steady_state=False)

    def as_dict(self):
        """Return the switches as a plain dict (JSON friendly)."""
        return asdict(self)


@dataclass(frozen=True)
class PixelParams:
    """Parameters of the pixel model; units in the names; sources in ``docs/physics.md``.

    Bias-dependent quantities are given at the Gen3.1 default biases and scale by one
    decade per ``*_codes_per_decade`` bias codes (subthreshold bias currents are exponential
    in the bias code). ``latency_offset_us`` / ``latency_coeffs`` of ``None`` take the
    calibration's TimeMap, so a calibration fit recovers exactly the simulated law.
    """

    # optics and photodiode
    pixel_pitch_um: float = 15.0
    fill_factor: float = 0.25
    f_number: float = 1.4
    optics_transmission: float = 0.9
    dark_current_fa: float = 0.5
    # photoreceptor and source follower (low-pass)
    pr_hz_per_pa: float = 9.0e3
    pr_codes_per_decade: float = 300.0
    fo_cutoff_hz: float = 2.0e6
    fo_codes_per_decade: float = 250.0
    # change detector
    contrast_on_default: float = 0.25
    mismatch_sigma: float = 0.03
    noise_sigma: float = 0.02
    noise_span_sigmas: float = 4.0
    refractory_us: float = 100.0
    refr_codes_per_decade: float = 250.0
    max_events_per_pulse: int = 64
    # background activity
    ba_rate_hz: float = 0.05
    ba_rate_hz_per_pa: float = 0.02
    ba_on_fraction: float = 0.7
    # latency and jitter
    latency_offset_us: float = None
    latency_coeffs: tuple = None
    jitter_floor_us: float = 0.5
    jitter_fraction: float = 0.1
    # readout
    readout_rate_mev_s: float = 50.0
    fifo_depth_events: int = 8192

    def __post_init__(self):
        positive = ('pixel_pitch_um', 'fill_factor', 'f_number', 'optics_transmission',
                    'pr_hz_per_pa', 'pr_codes_per_decade', 'fo_cutoff_hz',
                    'fo_codes_per_decade', 'contrast_on_default', 'refr_codes_per_decade',
                    'readout_rate_mev_s', 'noise_span_sigmas')
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise PixelError(f'PixelParams.{name} must be a finite number > 0, got {value!r}')
        nonnegative = ('dark_current_fa', 'mismatch_sigma', 'noise_sigma', 'refractory_us',
                       'ba_rate_hz', 'ba_rate_hz_per_pa', 'jitter_floor_us', 'jitter_fraction')
        for name in nonnegative:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise PixelError(f'PixelParams.{name} must be a finite number >= 0, got {value!r}')
        if not 0.0 <= self.ba_on_fraction <= 1.0:
            raise PixelError(f'PixelParams.ba_on_fraction must be in [0, 1], '
                             f'got {self.ba_on_fraction!r}')
        if self.fill_factor > 1.0 or self.optics_transmission > 1.0:
            raise PixelError('PixelParams.fill_factor and optics_transmission must be <= 1')
        if int(self.max_events_per_pulse) < 1 or int(self.fifo_depth_events) < 1:
            raise PixelError('PixelParams.max_events_per_pulse and fifo_depth_events must be '
                             '>= 1')

    def as_dict(self):
        """Return the parameters as a plain dict (JSON friendly)."""
        out = asdict(self)
        if out['latency_coeffs'] is not None:
            out['latency_coeffs'] = list(out['latency_coeffs'])
        return out

    def time_map(self, calib_time_map=None):
        """Return the simulated latency law: these overrides, else ``calib_time_map``."""
        base = calib_time_map if calib_time_map is not None else cal.TimeMap()
        offset = base.latency_offset_us if self.latency_offset_us is None \
            else float(self.latency_offset_us)
        coeffs = base.latency_coeffs if self.latency_coeffs is None \
            else tuple(float(c) for c in self.latency_coeffs)
        return cal.TimeMap(latency_offset_us=offset, latency_coeffs=tuple(coeffs))


DEFAULT_PARAMS = PixelParams()
DEFAULT_SWITCHES = PhysicsSwitches()


def _bias(biases, name):
    if biases is None:
        return bias_rules.DEFAULT_BIASES[name]
    try:
        return float(biases[name])
    except KeyError:
        return float(bias_rules.DEFAULT_BIASES[name])


def _scale(biases, name, codes_per_decade):
    """Return ``10 ** ((bias − default) / codes_per_decade)`` (dimensionless)."""
    return 10.0 ** ((_bias(biases, name) - bias_rules.DEFAULT_BIASES[name]) / codes_per_decade)


def sensor_collection_m2(params=DEFAULT_PARAMS):
    """Effective collection area [m²]: pixel power = radiance·π × this, for a Lambertian scene.

    A Lambertian surface of reflectance R under irradiance E images onto the pixel with
    power ``R · E · A_pix · FF · T / (4 N²)``; the responsivity table (``SceneRender.response``
    [A/W]) already holds ``R · QE · λ/1239.84``, so photocurrent [A] =
    ``response · E · sensor_collection_m2()``.
    """
    area = (params.pixel_pitch_um * 1e-6) ** 2
    return area * params.fill_factor * params.optics_transmission / (4.0 * params.f_number ** 2)


def contrast_per_code(params=DEFAULT_PARAMS):
    """Log-contrast threshold per bias code κ [ln units / code]: θ_on(defaults) = default."""
    d = bias_rules.DEFAULT_BIASES
    return params.contrast_on_default / (d['bias_diff_on'] - d['bias_diff'])


def contrast_thresholds(biases=None, params=DEFAULT_PARAMS):
    """Nominal ON / OFF contrast thresholds [ln units] for a bias set.

    ``θ_on = κ (bias_diff_on − bias_diff)``, ``θ_off = κ (bias_diff − bias_diff_off)``; a
    non-positive distance (not allowed by the bias rules) is clamped to one code.
    """
    k = contrast_per_code(params)
    diff = _bias(biases, 'bias_diff')
    on = max(_bias(biases, 'bias_diff_on') - diff, 1.0)
    off = max(diff - _bias(biases, 'bias_diff_off'), 1.0)
    return k * on, k * off


def photoreceptor_gain_hz_per_pa(biases=None, params=DEFAULT_PARAMS):
    """Photoreceptor bandwidth per photocurrent ``k_pr`` [Hz/pA], scaled by ``bias_pr``."""
    return params.pr_hz_per_pa * _scale(biases, 'bias_pr', params.pr_codes_per_decade)


def source_follower_cutoff_hz(biases=None, params=DEFAULT_PARAMS):
    """Cap of the photoreceptor bandwidth set by the source follower ``f_fo`` [Hz]."""
    return params.fo_cutoff_hz * _scale(biases, 'bias_fo', params.fo_codes_per_decade)


def cutoff_hz(photocurrent_pa, biases=None, params=DEFAULT_PARAMS, switches=DEFAULT_SWITCHES):
    """Low-pass cutoff [Hz] at photocurrent(s) [pA]: ``1/f = 1/(k_pr I) + 1/f_fo``.

    Two cascaded poles approximated by one with the summed time constant. ``inf`` when
    ``switches.bandwidth`` is off. Array in, float64 array out (same shape).
    """
    i = np.asarray(photocurrent_pa, dtype=np.float64)
    if not switches.bandwidth:
        return np.full_like(i, np.inf)
    k = photoreceptor_gain_hz_per_pa(biases, params)
    f_fo = source_follower_cutoff_hz(biases, params)
    with np.errstate(divide='ignore'):
        return 1.0 / (1.0 / (k * np.maximum(i, 0.0)) + 1.0 / f_fo)


def time_constant_us(photocurrent_pa, biases=None, params=DEFAULT_PARAMS,
                     switches=DEFAULT_SWITCHES):
    """Low-pass time constant τ = 1/(2π f_c) [µs] (0 when bandwidth is off), float64."""
    i = np.asarray(photocurrent_pa, dtype=np.float64)
    if not switches.bandwidth:
        return np.zeros_like(i)
    k = photoreceptor_gain_hz_per_pa(biases, params)
    f_fo = source_follower_cutoff_hz(biases, params)
    with np.errstate(divide='ignore'):
        return 1e6 / TWO_PI * (1.0 / (k * np.maximum(i, 0.0)) + 1.0 / f_fo)


def refractory_period_us(biases=None, params=DEFAULT_PARAMS, switches=DEFAULT_SWITCHES):
    """Refractory (reset hold) period [µs]; higher ``bias_refr`` = shorter; 0 when off."""
    if not switches.refractory:
        return 0.0
    return params.refractory_us / _scale(biases, 'bias_refr', params.refr_codes_per_decade)


def log_step(pulse_pa, dc_pa):
    """Log step of a light pulse ``ΔL = ln((I_p + I_dc)/I_dc)`` [ln units], float64.

    ``dc_pa`` must be > 0 (ambient + dark current): a pixel in total darkness has no
    defined log step; :class:`PixelError` otherwise.
    """
    ip = np.asarray(pulse_pa, dtype=np.float64)
    idc = np.asarray(dc_pa, dtype=np.float64)
    if np.any(idc <= 0):
        raise PixelError('the steady photocurrent (ambient + dark) must be > 0 pA; switch '
                         'dark_current or ambient on')
    return np.log1p(np.maximum(ip, 0.0) / idc)


def pulse_peak(delta_log, pulse_us, tau_on_us):
    """Peak of the low-passed signal at the end of a pulse: ``ΔL (1 − exp(−τ_p/τ_on))``."""
    dl = np.asarray(delta_log, dtype=np.float64)
    tp = np.asarray(pulse_us, dtype=np.float64)
    ton = np.asarray(tau_on_us, dtype=np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        frac = np.where(ton > 0, -np.expm1(-tp / np.where(ton > 0, ton, 1.0)), 1.0)
    return dl * np.where(tp > 0, frac, 0.0)


def highest_firing_diff_on(peak_log, params=DEFAULT_PARAMS, biases=None):
    """Highest ``bias_diff_on`` [code] whose nominal θ_on a swing ``peak_log`` still reaches.

    Analytic inverse of :func:`contrast_thresholds` (no mismatch, no noise), clipped to the
    Gen3.1 range; ``bias_diff`` from ``biases`` (default 299). Returns int64 array.
    """
    diff = _bias(biases, 'bias_diff')
    spec = bias_rules.BIAS_SPECS['bias_diff_on']
    codes = np.floor(np.asarray(peak_log, dtype=np.float64) / contrast_per_code(params) + 1e-9)
    return np.clip(diff + codes, spec.min_value - 1, spec.max_value).astype(np.int64)


@dataclass(frozen=True)
class PulseTemplate:
    """Every event a set of pixels can emit for one light pulse, before noise and jitter.

    Per event (E,): ``pixel`` int32 index into the input arrays; ``polarity`` uint8 (1 ON);
    ``t_us`` float64 time after the pulse start [µs] (noise-free crossing time);
    ``margin`` float32 [ln units] how far the signal passes the threshold (< 0: the event
    only fires with favourable noise); ``chain`` uint8 0 = ON chain (rise), 1 = OFF chain
    (decay); ``ordinal`` uint8 rank inside its chain. An event fires when
    ``margin ≥ noise_sigma · z`` with one standard normal ``z`` per (pixel, chain) and pulse,
    and OFF events only if the pixel's first ON fired. Per pixel (N,): ``peak`` float64 the
    noise-free peak swing [ln units], ``first_on_margin`` float32 (NaN: no event at all).
    """

    pixel: np.ndarray
    polarity: np.ndarray
    t_us: np.ndarray
    margin: np.ndarray
    chain: np.ndarray
    ordinal: np.ndarray
    peak: np.ndarray
    first_on_margin: np.ndarray
    noise_sigma: float
    noise_span: float

    @property
    def size(self):
        return int(self.pixel.size)


def _rise_value(t, dl, ton):
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        return np.where(ton > 0, dl * -np.expm1(-t / np.where(ton > 0, ton, 1.0)), dl)


def _decay_value(t, peak, tp, toff, offset):
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        safe = np.where(toff > 0, toff, 1.0)
        decayed = (peak + offset) * np.exp(-(t - tp) / safe) - offset
        return np.where(toff > 0, decayed, np.where(t <= tp, peak, -offset))


def _value(t, dl, peak, tp, ton, toff, offset):
    return np.where(t <= tp, _rise_value(t, dl, ton), _decay_value(t, peak, tp, toff, offset))


def periodic_baseline(delta_log, pulse_us, period_us, tau_on_us, tau_off_us):
    """Level [ln units] the low-passed signal starts each pulse from in a periodic pulse train.

    A pulse of log step ΔL and length τ_p repeating every ``period_us`` T drives the
    first-order low-pass into a periodic steady state. With ``a = exp(−τ_p/τ_on)`` and
    ``b = exp(−(T − τ_p)/τ_off)`` the signal (above the dark level) is ``V_low =
    ΔL (1 − a) b / (1 − a b)`` when a pulse starts and ``V_high = V_low + (ΔL − V_low)(1 − a)``
    when it ends. 0 when the pixel relaxes fully between pulses (``τ_off ≪ T − τ_p``, the
    laser scan) and up to most of ΔL for a dark pixel flashed at 100 Hz. float64 array.
    """
    dl = np.asarray(delta_log, dtype=np.float64)
    tp = np.asarray(pulse_us, dtype=np.float64)
    ton = np.asarray(tau_on_us, dtype=np.float64)
    toff = np.asarray(tau_off_us, dtype=np.float64)
    rest = np.maximum(np.asarray(period_us, dtype=np.float64) - tp, 0.0)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        a = np.where(ton > 0, np.exp(-tp / np.where(ton > 0, ton, 1.0)), 0.0)
        b = np.where(toff > 0, np.exp(-rest / np.where(toff > 0, toff, 1.0)), 0.0)
        low = dl * (1.0 - a) * b / (1.0 - a * b)
    return np.where(np.isfinite(low), np.maximum(low, 0.0), 0.0)


def pulse_events(delta_log, pulse_us, tau_on_us, tau_off_us, theta_on, theta_off,
                 refractory_us=0.0, noise_sigma=0.0, noise_span=4.0, max_events=64,
                 decay_offset_log=0.0):
    """Closed-form event template of a rectangular light pulse (see the module docstring).

    Inputs are arrays (N,) or scalars broadcast to N: ``delta_log`` ΔL [ln units],
    ``pulse_us`` τ_p [µs], ``tau_on_us`` / ``tau_off_us`` low-pass time constants during /
    after the pulse [µs] (0 = instantaneous), ``theta_on`` / ``theta_off`` per-pixel
    thresholds [ln units]; ``refractory_us`` scalar hold [µs] (0: the reference moves to the
    crossed level, no hold); ``noise_sigma`` [ln units] comparator noise (events within
    ``noise_span`` sigmas below threshold are kept as candidates); ``max_events`` per chain;
    ``decay_offset_log`` (N,) or scalar [ln units] the periodic baseline ``V_low`` of
    :func:`periodic_baseline`: the pulse then rises by ``delta_log = ΔL − V_low`` above its
    start level and decays towards ``−V_low`` (it is back at the start level when the next
    pulse begins, so OFF levels must stay above 0).

    Rise: the k-th ON event crosses ``r_k + θ_on`` at ``t = −τ_on ln(1 − level/ΔL)``; the
    reference after the hold is ``r_{k+1} = V(t + t_refr)``. Decay: the j-th OFF event
    crosses ``r_j − θ_off`` at ``t = τ_p + τ_off ln((V_peak + V_low)/(level + V_low))``
    (levels must stay above 0). Returns a :class:`PulseTemplate`; events of one pixel are in time
    order within each chain.
    """
    dl = np.atleast_1d(np.asarray(delta_log, dtype=np.float64))
    n = dl.size

    def arr(a):
        out = np.broadcast_to(np.asarray(a, dtype=np.float64), (n,))
        return np.ascontiguousarray(out)

    tp, ton, toff = arr(pulse_us), arr(tau_on_us), arr(tau_off_us)
    thon, thoff = arr(theta_on), arr(theta_off)
    offset = arr(decay_offset_log)
    refr = float(refractory_us)
    sigma = float(noise_sigma)
    floor = -float(noise_span) * sigma
    peak = pulse_peak(dl, tp, ton)

    parts = []   # (pixel, polarity, t, margin, chain, ordinal)
    first_margin = np.full(n, np.nan, np.float32)
    off_ref = np.full(n, np.nan)
    off_release = np.full(n, np.nan)

    # ON chain (rising edge of the pulse)
    act = np.flatnonzero(peak > 0)
    r = np.zeros(act.size)
    for k in range(int(max_events)):
        if act.size == 0:
            break
        target = r + thon[act]
        pk = peak[act]
        margin = pk - target
        keep = margin >= floor if sigma > 0 else margin >= 0
        if not keep.all():
            act, target, margin, pk, r = act[keep], target[keep], margin[keep], pk[keep], r[keep]
        if act.size == 0:
            break
        d, on = dl[act], ton[act]
        level = np.minimum(target, pk)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = np.where(level < pk,
                         np.where(on > 0, -on * np.log1p(-level / d), 0.0), tp[act])
        t = np.minimum(t, tp[act])
        parts.append((act, 1, t, margin, 0, k))
        if k == 0:
            first_margin[act] = margin
        release = t + refr
        if refr > 0:
            ref_next = _value(release, d, peak[act], tp[act], on, toff[act], offset[act])
        else:
            ref_next = target
        off_ref[act] = ref_next
        off_release[act] = release
        cont = (release < tp[act]) & (margin >= 0) & (target < pk)
        if refr == 0:
            cont = (margin >= 0) & (target < pk)
        act, r = act[cont], ref_next[cont]

    # OFF chain (decay after the pulse), only for pixels that emitted an ON candidate
    act = np.flatnonzero(np.isfinite(off_ref))
    r = off_ref[act]
    prev_release = off_release[act]
    vmin = max(0.25 * sigma, 1e-4)
    for j in range(int(max_events)):
        if act.size == 0:
            break
        target = r - thoff[act]
        margin = target
        keep = margin >= floor if sigma > 0 else margin > 0
        if not keep.all():
            act, target, margin, prev_release = (act[keep], target[keep], margin[keep],
                                                 prev_release[keep])
        if act.size == 0:
            break
        pk, off_tau, tpa, off = peak[act], toff[act], tp[act], offset[act]
        level = np.minimum(np.maximum(target, vmin), pk)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = np.where(off_tau > 0, tpa + off_tau * np.log((pk + off) / (level + off)), tpa)
        t = np.maximum(t, np.maximum(prev_release, tpa))
        parts.append((act, 0, t, margin, 1, j))
        release = t + refr
        if refr > 0:
            ref_next = _decay_value(release, pk, tpa, off_tau, off)
        else:
            ref_next = target
        cont = margin > 0
        act, r, prev_release = act[cont], ref_next[cont], release[cont]

    if parts:
        pixel = np.concatenate([p[0] for p in parts]).astype(np.int32)
        polarity = np.concatenate([np.full(p[0].size, p[1], np.uint8) for p in parts])
        t_us = np.concatenate([p[2] for p in parts])
        margin = np.concatenate([p[3] for p in parts]).astype(np.float32)
        chain = np.concatenate([np.full(p[0].size, p[4], np.uint8) for p in parts])
        ordinal = np.concatenate([np.full(p[0].size, min(p[5], 255), np.uint8)
                                  for p in parts])
    else:
        pixel = np.empty(0, np.int32)
        polarity = np.empty(0, np.uint8)
        t_us = np.empty(0)
        margin = np.empty(0, np.float32)
        chain = np.empty(0, np.uint8)
        ordinal = np.empty(0, np.uint8)
    return PulseTemplate(pixel=pixel, polarity=polarity, t_us=t_us, margin=margin,
                         chain=chain, ordinal=ordinal, peak=peak,
                         first_on_margin=first_margin, noise_sigma=sigma,
                         noise_span=float(noise_span))


def mismatch_factors(shape, seed, sigma):
    """Draw the fixed per-pixel threshold mismatch ``(on, off)``, float32 arrays of ``shape``.

    ``1 + sigma · N(0, 1)`` drawn from the seed alone (so a crop or a new pose keeps each
    pixel's thresholds), clipped to [0.5, 1.5].
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D69736D]))
    g = rng.standard_normal((2,) + tuple(shape), dtype=np.float32)
    f = np.clip(1.0 + np.float32(sigma) * g, 0.5, 1.5)
    return f[0], f[1]


def background_rate_hz(dc_pa, params=DEFAULT_PARAMS, switches=DEFAULT_SWITCHES):
    """Background-activity rate per pixel [Hz]: ``ba_rate_hz + ba_rate_hz_per_pa · I_dc``."""
    idc = np.asarray(dc_pa, dtype=np.float64)
    if not switches.background_activity:
        return np.zeros_like(idc)
    return params.ba_rate_hz + params.ba_rate_hz_per_pa * np.maximum(idc, 0.0)


def latency_us(photocurrent_rel, time_map, switches=DEFAULT_SWITCHES):
    """Event latency [µs] at relative photocurrent(s): calibration's TimeMap law.

    ``latency_offset_us + Σ_i latency_coeffs[i] · I_rel^-(i+1)`` (:func:`calibration.latency_us`),
    capped at 1 s for vanishing light; 0 when ``switches.latency`` is off.
    """
    i_rel = np.asarray(photocurrent_rel, dtype=np.float64)
    if not switches.latency:
        return np.zeros_like(i_rel)
    return np.minimum(cal.latency_us(time_map, i_rel), 1e6)


def jitter_sigma_us(latency, time_map, params=DEFAULT_PARAMS, switches=DEFAULT_SWITCHES):
    """Return the timing jitter σ [µs]: ``jitter_floor_us + jitter_fraction · (lat − offset)``.

    The light-dependent part of the latency sets the jitter, so jitter grows as light
    drops. 0 when ``switches.jitter`` is off.
    """
    lat = np.asarray(latency, dtype=np.float64)
    if not switches.jitter:
        return np.zeros_like(lat)
    excess = np.maximum(lat - time_map.latency_offset_us, 0.0) if switches.latency \
        else np.zeros_like(lat)
    return params.jitter_floor_us + params.jitter_fraction * excess


_NORMAL_LUT = None


def normal_quantiles():
    """Table of 65536 standard-normal quantiles at ``(i + 0.5)/65536``, float32 (cached)."""
    global _NORMAL_LUT
    if _NORMAL_LUT is None:
        from scipy.special import ndtri
        lut = ndtri((np.arange(65536, dtype=np.float64) + 0.5) / 65536.0).astype(np.float32)
        lut.setflags(write=False)
        _NORMAL_LUT = lut
    return _NORMAL_LUT


def standard_normal_fast(rng, size):
    """Draw standard normals (float32) by table look-up of 16-bit uniforms.

    ~5× faster than ``Generator.standard_normal``; quantised to 1/65536 in probability
    (|z| ≤ 4.3). Deterministic for the generator state.
    """
    return normal_quantiles()[uniform_u16(rng, size)]


def uniform_u16(rng, size):
    """``size`` uniform uint16 draws from ``rng`` (its raw bytes; fast, deterministic)."""
    size = int(size)
    if size == 0:
        return np.empty(0, np.uint16)
    return np.frombuffer(rng.bytes(2 * size), dtype=np.uint16)


def _readout_loop(t, service, limit, free, t_out, keep):
    """Exact FIFO readout over integer times [ns]; returns when the readout is next free."""
    n = t.shape[0]
    for i in range(n):
        start = free if free > t[i] else t[i]
        if start - t[i] > limit:
            keep[i] = False
            t_out[i] = t[i]
        else:
            keep[i] = True
            t_out[i] = start
            free = start + service
    return free


_readout_numba = None


def _readout_kernel(backend):
    global _readout_numba
    if backend == 'numpy':
        return _readout_loop
    if _readout_numba is None:
        try:
            import numba
            _readout_numba = numba.njit(cache=True, nogil=True)(_readout_loop)
        except ImportError:
            _readout_numba = False
    if _readout_numba is False:
        if backend == 'numba':
            raise PixelError("readout backend 'numba' requested but numba is not importable")
        return _readout_loop
    return _readout_numba


NO_EVENT_NS = -(1 << 62)   # "readout free since forever" [ns]


def readout_service_ns(rate_mev_s):
    """Readout time per event [ns] (integer, >= 1) at ``rate_mev_s`` [Mev/s]."""
    return max(1, int(round(1000.0 / float(rate_mev_s))))


def readout_ns(t_ns, service_ns, fifo_depth, free_ns=NO_EVENT_NS, backend=None):
    """Serialise events through the readout with a bounded FIFO, on integer ns (exact).

    ``t_ns``: int64 (n,) arrival times [ns] in the order the arbiter serves them (sorted).
    Each event leaves at ``t_out_i = max(t_i, t_out_{i−1} + service_ns)``; an event that
    would wait longer than ``fifo_depth · service_ns`` finds the FIFO full: it is dropped and
    does not occupy the readout. ``free_ns``: when the readout is next free (carried across
    calls). Without drops the recursion is vectorised as
    ``t_out_i = i·s + max(free_ns, cummax_j(t_j − j·s))`` (exact in integers); from the first
    drop on, the sequential loop runs (numba when available, else Python).

    Returns ``(t_out_ns, keep, free_next_ns, dropped)``: int64 (n,), bool (n,), int, int.
    """
    t = np.ascontiguousarray(t_ns, dtype=np.int64)
    n = t.size
    service = int(service_ns)
    limit = int(fifo_depth) * service
    if n == 0:
        return t.copy(), np.ones(0, bool), int(free_ns), 0
    ramp = np.arange(n, dtype=np.int64) * service
    base = np.maximum.accumulate(t - ramp)
    t_out = ramp + np.maximum(base, np.int64(free_ns))
    keep = np.ones(n, bool)
    over = np.flatnonzero(t_out - t > limit)
    if over.size == 0:
        return t_out, keep, int(t_out[-1] + service), 0
    first = int(over[0])
    kernel = _readout_kernel(backend)
    free_at_first = int(t_out[first - 1] + service) if first > 0 else int(free_ns)
    tail_out = np.empty(n - first, np.int64)
    tail_keep = np.empty(n - first, dtype=np.bool_)
    free_next = kernel(t[first:], service, limit, free_at_first, tail_out, tail_keep)
    t_out[first:] = tail_out
    keep[first:] = tail_keep
    return t_out, keep, int(free_next), int(n - first - np.count_nonzero(tail_keep))


def readout(t_arrival_us, rate_mev_s, fifo_depth, free_us=None, backend=None):
    """Apply the readout limit to float times [µs] (1 ns resolution; see :func:`readout_ns`).

    ``t_arrival_us``: float64 (n,) arrival times [µs] in service order; ``rate_mev_s``
    [Mev/s]; ``fifo_depth`` [events]; ``free_us``: when the readout is next free (None: idle).
    Returns ``(t_out_us, keep, free_next_us, dropped)``: float64 (n,), bool (n,), float, int.
    """
    t_ns = np.floor(np.asarray(t_arrival_us, dtype=np.float64) * 1000.0).astype(np.int64)
    free_ns = NO_EVENT_NS if free_us is None else int(math.floor(free_us * 1000.0))
    out, keep, free_next, dropped = readout_ns(t_ns, readout_service_ns(rate_mev_s),
                                               fifo_depth, free_ns, backend)
    return out / 1000.0, keep, free_next / 1000.0, dropped
