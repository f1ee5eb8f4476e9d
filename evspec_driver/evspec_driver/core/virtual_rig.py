"""The virtual rig: scene + calibration + biases + projector state → events, triggers, EVT3.

:class:`VirtualRig` is the simulated backend of the driver (DESIGN §5). Per frame it returns
a :class:`RigFrame` with the CD events (``EVENT_DTYPE``, sorted by ``t``), the projector's
EXT_TRIGGER edges (``TRIGGER_DTYPE``), the EVT 3.0 bytes a Gen3.1 camera would send for
them (the codec's :class:`~evspec_driver.core.evt3.Evt3Encoder`) and per-frame ground truth.

Time: sensor time is one absolute microsecond clock. Frame ``k`` starts at
``start_time_us + k · frame_period_us`` (rounded to whole µs) while the frame period stays
the same; SCAN and laser FLASH frames last one vsync period, a flood FLASH frame one chopper
period. The clock runs on across the EVT3 24-bit rollover (the encoder handles it).

Work split: the scene is ray cast once per pose (:meth:`Scene.render`, cached). For every
(biases, projector state, ambient) the rig builds once, for the lit pixels, every event a
pulse can cause with its noise-free time (:func:`pixel.pulse_events` on the pulses of
:func:`projector.pixel_pulses`) plus latency and jitter sizes. A frame then only draws the
comparator noise of the events near threshold, the timing jitter and the background
activity, sorts by a 16-bit time key (numpy's radix sort), applies the readout limit and
encodes. Events a frame causes after its end (slow OFF tails, latency) are carried into
the next frames.

Changes: :meth:`VirtualRig.set_biases` and :meth:`VirtualRig.set_projector` take an
``effective_time_us``; a change applies to the pulses that start at or after it (inside a
frame too) and to the frames after. Deterministic for a seed: frame ``k`` draws from
``SeedSequence([seed, k])``, the threshold mismatch from the seed alone.

No rclpy, no message packages.
"""

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np

from evspec_driver.core import biases as bias_rules
from evspec_driver.core import calibration as cal
from evspec_driver.core import pixel as px
from evspec_driver.core import projector as pj
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE

__all__ = ['VirtualRig', 'RigFrame', 'RigError', 'validate_biases', 'KEY_LIMIT_US']

KEY_LIMIT_US = 65535          # the per-frame sort key is uint16 [µs after the frame start]
_STATIC_CACHE_SIZE = 8


class RigError(ValueError):
    """An invalid rig request (ROI, pose, schedule time, frame count)."""


# The rig checks bias sets with the driver's own rules (one implementation).
validate_biases = bias_rules.apply_biases


@dataclass
class RigFrame:
    """One simulated frame.

    ``events``: ``EVENT_DTYPE`` (n,) sorted by t [µs]; ``triggers``: ``TRIGGER_DTYPE`` (k,);
    ``evt3``: the EVT 3.0 bytes of both (None if not encoded); ``t_start_us`` /
    ``t_end_us``: frame interval [µs] (events may lie slightly past the end when carried
    readout delays push them, never before the start); ``biases`` / ``projector``: the
    state in force at the frame start; ``stats``: counters (``on``, ``off``,
    ``background``, ``carried_in``, ``carried_out``, ``readout_dropped``,
    ``beyond_horizon``, ``max_readout_delay_us``) and timings ``sim_ms``, ``encode_ms``.
    """

    index: int
    t_start_us: int
    t_end_us: int
    events: np.ndarray
    triggers: np.ndarray
    evt3: bytes
    biases: dict
    projector: pj.ProjectorState
    stats: dict = field(default_factory=dict)


@dataclass
class _Static:
    """Per-(biases, projector, ambient) precomputed arrays of the lit pixels."""

    key: tuple
    n_lit: int
    # always-firing events (no noise decision), in template order
    a_t: np.ndarray
    a_sigma: np.ndarray
    a_x: np.ndarray
    a_y: np.ndarray
    a_p: np.ndarray
    a_start: np.ndarray
    # candidate events (noise decides), in template order
    s_t: np.ndarray
    s_sigma: np.ndarray
    s_x: np.ndarray
    s_y: np.ndarray
    s_p: np.ndarray
    s_start: np.ndarray
    s_margin: np.ndarray
    s_zslot: np.ndarray
    s_gslot: np.ndarray
    s_gmargin: np.ndarray
    n_slots: int
    noise_sigma: float
    # background activity over the ROI
    ba_x: np.ndarray
    ba_y: np.ndarray
    ba_cdf: np.ndarray
    ba_rate_hz: float
    # per lit pixel truth
    lit_pixels: np.ndarray
    photocurrent_pa: np.ndarray
    dc_pa: np.ndarray
    peak_log: np.ndarray
    latency_us: np.ndarray
    pulse_us: np.ndarray
    scan_time_us: np.ndarray
    build_ms: float


class VirtualRig:
    """Simulated camera + projector on a scene (see the module docstring).

    ``scene``: :class:`scenes.Scene` or a scene name (built with ``scene_params``);
    ``calib``: :class:`calibration.Calibration` or a config name (``'portable'``, ``'lab'``);
    ``biases``: Gen3.1 bias overrides (dict); ``projector``: :class:`projector.ProjectorState`
    (default SCAN white on a laser rig, FLASH of the first band on a flood rig);
    ``seed``: int; ``pixel_params`` / ``switches`` / ``illumination``: model parameters;
    ``ambient_lux``: ambient illuminance [lx] (None: the rig kind's default); ``pose``:
    optional 4×4 scene → camera transform; ``start_time_us``: sensor time of frame 0 [µs];
    ``roi``: ``(x0, y0, width, height)`` pixels to simulate (None = full sensor); ``encode``:
    produce EVT 3.0 bytes per frame; ``backend``: codec / readout backend (None = default).
    """

    def __init__(self, scene, calib='portable', *, biases=None, projector=None, seed=0,
                 pixel_params=None, switches=None, illumination=None, ambient_lux=None,
                 pose=None, start_time_us=0, roi=None, encode=True, backend=None,
                 scene_params=None):
        from evspec_driver.core import scenes  # lazy: scenes imports open3d on use
        self.calibration = cal.load_calibration(calib)
        if isinstance(scene, str):
            scene = scenes.make_scene(scene, **(scene_params or {}))
        self.scene = scene
        self.params = pixel_params or px.DEFAULT_PARAMS
        self.switches = switches or px.DEFAULT_SWITCHES
        self.illumination = illumination or pj.DEFAULT_ILLUMINATION
        self.seed = int(seed)
        self.backend = backend
        cam = self.calibration.camera
        self.width, self.height = int(cam.width), int(cam.height)
        if ambient_lux is None:
            ambient_lux = pj.default_ambient_lux(self.calibration, self.illumination)
        if not (math.isfinite(ambient_lux) and ambient_lux >= 0):
            raise RigError(f'ambient_lux must be >= 0 [lx], got {ambient_lux!r}')
        self.ambient_lux = float(ambient_lux)
        self.roi = self._check_roi(roi)
        if int(start_time_us) < 0:
            raise RigError(f'start_time_us must be >= 0, got {start_time_us!r}')
        self.start_time_us = int(start_time_us)

        self._biases = validate_biases(dict(bias_rules.DEFAULT_BIASES), dict(biases or {}))
        if projector is None:
            if 'SCAN' in self.calibration.projector_modes:
                projector = pj.ProjectorState('SCAN')
            else:
                projector = pj.ProjectorState('FLASH', band=self.calibration.bands[0].name)
        self._projector = projector.validate(self.calibration)
        self._schedule = []          # [(t_us, order, kind, value)] not yet in force
        self._order = 0
        self._mismatch = px.mismatch_factors((self.height, self.width), self.seed,
                                             self.params.mismatch_sigma)
        self._static_cache = OrderedDict()
        self._light_cache = OrderedDict()
        self._pose = None
        self._render = None
        self.set_pose(pose)

        self.frame_index = 0
        self._clock_us = float(self.start_time_us)
        self._pending = _empty_pending()          # (t_ns absolute, x, y, p) not yet read
        self._held = np.empty(0, EVENT_DTYPE)     # read out, but after the frame end
        self._readout_free_ns = px.NO_EVENT_NS
        self._encoder = None
        if encode:
            from evspec_driver.core.evt3 import Evt3Encoder
            self._encoder = Evt3Encoder(width=self.width, height=self.height, backend=backend)
        self.totals = {'frames': 0, 'events': 0, 'on': 0, 'off': 0, 'background': 0,
                       'triggers': 0, 'readout_dropped': 0, 'beyond_horizon': 0}

    # ------------------------------------------------------------------ configuration

    def _check_roi(self, roi):
        if roi is None:
            return (0, 0, self.width, self.height)
        try:
            x0, y0, w, h = (int(v) for v in roi)
        except (TypeError, ValueError):
            raise RigError(f'roi must be (x0, y0, width, height), got {roi!r}') from None
        if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > self.width \
                or y0 + h > self.height:
            raise RigError(f'roi {roi!r} must lie inside the {self.width}x{self.height} '
                           'sensor with a positive size')
        return (x0, y0, w, h)

    @property
    def render(self):
        """Return the cached :class:`scenes.SceneRender` of the current pose."""
        return self._render

    @property
    def biases(self):
        """Bias set in force at the next frame start (dict name → int)."""
        return dict(self._state_at(self._clock_us)[0])

    @property
    def projector(self):
        """Projector state in force at the next frame start."""
        return self._state_at(self._clock_us)[1]

    @property
    def time_us(self):
        """Sensor time [µs] at which the next frame starts."""
        return int(math.floor(self._clock_us + 0.5))

    def frame_period_us(self, state=None):
        """Frame period [µs] for a projector state (default: the one in force next)."""
        return pj.frame_period_us(self.calibration, state or self.projector)

    def set_pose(self, pose):
        """Set the scene pose (4×4 scene → camera, None = identity); renders (cached)."""
        if pose is not None:
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
                raise RigError('pose must be a finite 4x4 matrix')
        self._pose = pose
        self._render = self.scene.render(self.calibration, pose=pose)
        self._static_cache.clear()
        self._light_cache.clear()
        x0, y0, w, h = self.roi
        roi_mask = np.zeros((self.height, self.width), bool)
        roi_mask[y0:y0 + h, x0:x0 + w] = True
        self._roi_flat = np.flatnonzero(roi_mask)
        self._lit_flat = np.flatnonzero(self._render.lit & roi_mask)

    def _schedule_time(self, effective_time_us):
        if effective_time_us is None:
            return float(self._clock_us)
        t = float(effective_time_us)
        if not math.isfinite(t) or t < self._clock_us - 0.5:
            raise RigError(f'effective_time_us {effective_time_us} is before the next frame '
                           f'start {self.time_us} us (the past cannot change)')
        return t

    def set_biases(self, changes=None, effective_time_us=None, **kw):
        """Change biases from sensor time ``effective_time_us`` (None: next frame start).

        ``changes``: dict name → int (and/or keyword arguments). Validated against the
        Gen3.1 ranges and cross-rules as a whole (:class:`biases.BiasError`). Returns the
        full bias set that will be in force.
        """
        changes = dict(changes or {}, **kw)
        t = self._schedule_time(effective_time_us)
        base = self._state_at(t)[0]
        updated = validate_biases(base, changes)
        self._add_change(t, 'biases', updated)
        return dict(updated)

    def set_projector(self, state=None, effective_time_us=None, **kw):
        """Change the projector state from ``effective_time_us`` (None: next frame start).

        ``state``: a :class:`projector.ProjectorState`, or keyword fields (``mode``,
        ``band``, ``power``, ``pulse_us``, ``image``) changed on the state in force then.
        Returns the validated state.
        """
        t = self._schedule_time(effective_time_us)
        if state is None:
            cur = self._state_at(t)[1]
            fields = {'mode': cur.mode, 'band': cur.band, 'power': cur.power,
                      'pulse_us': cur.pulse_us, 'image': cur.image}
            fields.update(kw)
            state = pj.ProjectorState(**fields)
        elif kw:
            raise RigError('give a ProjectorState or keyword fields, not both')
        state.validate(self.calibration)
        self._add_change(t, 'projector', state)
        return state

    def _add_change(self, t, kind, value):
        # a later request for the same kind at an earlier-or-equal time supersedes
        self._schedule = [c for c in self._schedule if not (c[2] == kind and c[0] >= t)]
        self._schedule.append((t, self._order, kind, value))
        self._order += 1
        self._schedule.sort(key=lambda c: (c[0], c[1]))

    def _state_at(self, t):
        b, p = self._biases, self._projector
        for (tc, _, kind, value) in self._schedule:
            if tc > t:
                break
            if kind == 'biases':
                b = value
            else:
                p = value
        return b, p

    def _commit_until(self, t):
        keep = []
        for c in self._schedule:
            if c[0] <= t:
                if c[2] == 'biases':
                    self._biases = c[3]
                else:
                    self._projector = c[3]
            else:
                keep.append(c)
        self._schedule = keep

    # ------------------------------------------------------------------ static build

    def _reference_photocurrent_pa(self, state, collection):
        """Photocurrent of the 99 % panel at 1 m, normal incidence, full band power [pA]."""
        from evspec_driver.core import spectra
        calib = self.calibration
        il = calib.illumination
        table = spectra.material_band_table(
            calib.bands, 'response', il.source_spectrum,
            il.source_temperature_k if il.source_temperature_k else 3000.0)
        resp = table[spectra.material_id('reference_99')].astype(np.float64)
        full = pj.band_weights(calib, pj.ProjectorState(state.mode, state.band, 1.0))
        if not full.any():
            full = np.array([b.power for b in calib.bands], dtype=np.float64)
        j = pj.source_intensity_w_sr(calib, self.illumination)
        if il.kind == 'flood':
            overlap = 1.0
        else:
            pc, pp = calib.camera, calib.projector
            nom_s, nom_l = (pp.fx / pc.fx, pp.fy / pc.fy) if calib.scan.slow_axis == 'y' \
                else (pp.fy / pc.fx, pp.fx / pc.fy)
            il_p = self.illumination
            overlap = min(1.0, il_p.spot_samples / nom_s) * min(1.0, il_p.spot_lines / nom_l)
        return collection * j * overlap * float(np.sum(full * resp)) / px.PA

    def _relative_photocurrent(self, state, lit, i_p, i_dc, collection):
        """Return the ``I`` of the latency law for lit pixels (relative to the 99 % panel, 1 m).

        ``SceneRender.relative_photocurrent()`` (response / reference response · cosθ/d²)
        weighted by the projector power and image gain of the bands on, over the full band
        power — the quantity a calibration fit sees; without it (older renders) the pulse
        photocurrent over that of the reference panel.
        """
        render, calib = self._render, self.calibration
        if not hasattr(render, 'relative_photocurrent'):
            return (i_p + i_dc) / self._reference_photocurrent_pa(state, collection)
        nb = len(calib.bands)
        rel = render.relative_photocurrent().reshape(-1, nb)[lit].astype(np.float64)
        w = pj.band_weights(calib, state)
        full = pj.band_weights(calib, pj.ProjectorState(state.mode, state.band, 1.0))
        if state.image is not None:
            g = np.asarray(pj.projected_gain(render, state.image))
            g = g.reshape(self.width * self.height, -1)
            rel = rel * g[lit].astype(np.float64)
        return rel @ w / max(float(full.sum()), 1e-30)

    def _static(self, biases, state):
        key = (tuple(sorted(biases.items())), state.key(), self.ambient_lux)
        hit = self._static_cache.get(key)
        if hit is not None:
            self._static_cache.move_to_end(key)
            return hit
        st = self._build_static(key, biases, state)
        self._static_cache[key] = st
        while len(self._static_cache) > _STATIC_CACHE_SIZE:
            self._static_cache.popitem(last=False)
        return st

    def _light(self, state):
        """Bias-independent light of a projector state (cached): photocurrents, timing."""
        key = (state.key(), self.ambient_lux)
        hit = self._light_cache.get(key)
        if hit is not None:
            self._light_cache.move_to_end(key)
            return hit
        calib, params, sw = self.calibration, self.params, self.switches
        render = self._render
        nb = len(calib.bands)
        collection = px.sensor_collection_m2(params)
        resp_all = render.response.reshape(-1, nb)
        w = pj.band_weights(calib, state)
        amb_w = w if w.sum() > 0 else np.ones(nb)
        amb_w = amb_w / amb_w.sum()
        e_amb = pj.ambient_irradiance_w_m2(self.ambient_lux, self.illumination) \
            if sw.ambient else 0.0
        i_dark = params.dark_current_fa * 1e-3 if sw.dark_current else 0.0
        roi = self._roi_flat
        dc_roi = collection * e_amb * (resp_all[roi].astype(np.float64) @ amb_w) / px.PA \
            + i_dark
        light = {'dc_roi': dc_roi, 'ba_x': (roi % self.width).astype(np.uint16),
                 'ba_y': (roi // self.width).astype(np.uint16)}
        lit = self._lit_flat if state.mode != 'OFF' else np.empty(0, np.int64)
        empty = np.empty(0)
        light.update(lit=np.empty(0, np.int64), i_p=empty, i_dc=empty, start=empty,
                     duration=empty, scan_t=empty, latency=empty, jitter=empty,
                     x=np.empty(0, np.uint16), y=np.empty(0, np.uint16))
        if lit.size:
            pulses = pj.pixel_pulses(render, calib, state, pixels=lit, params=self.illumination)
            i_p = collection * np.einsum('ij,ij->i', pulses.irradiance_w_m2,
                                         resp_all[lit].astype(np.float64)) / px.PA
            on_px = np.flatnonzero(i_p > 0)
            # pixels in pulse-time order: every chain of the template is then time sorted,
            # which keeps the per-frame sort cache friendly
            on_px = on_px[np.argsort(pulses.start_us[on_px], kind='stable')]
            lit, i_p = lit[on_px], i_p[on_px]
            dc_full = np.zeros(self.width * self.height)
            dc_full[roi] = dc_roi
            i_dc = dc_full[lit]
            tm = params.time_map(calib.scan.time_map)
            lat = px.latency_us(self._relative_photocurrent(state, lit, i_p, i_dc, collection),
                                tm, sw)
            light.update(lit=lit, i_p=i_p, i_dc=i_dc, start=pulses.start_us[on_px],
                         duration=pulses.duration_us[on_px],
                         scan_t=pulses.nominal_scan_us[on_px], latency=lat,
                         jitter=px.jitter_sigma_us(lat, tm, params, sw).astype(np.float32),
                         x=(lit % self.width).astype(np.uint16),
                         y=(lit // self.width).astype(np.uint16))
        self._light_cache[key] = light
        while len(self._light_cache) > _STATIC_CACHE_SIZE:
            self._light_cache.popitem(last=False)
        return light

    def _build_static(self, key, biases, state):
        t0 = time.perf_counter()
        calib, params, sw = self.calibration, self.params, self.switches
        light = self._light(state)
        lit = light['lit']
        sigma = params.noise_sigma if sw.temporal_noise else 0.0
        if lit.size:
            i_p, i_dc, dur = light['i_p'], light['i_dc'], light['duration']
            delta = px.log_step(i_p, i_dc)
            tau_on = px.time_constant_us(i_p + i_dc, biases, params, sw)
            tau_off = px.time_constant_us(i_dc, biases, params, sw)
            th_on, th_off = px.contrast_thresholds(biases, params)
            if sw.mismatch:
                th_on = th_on * self._mismatch[0].reshape(-1)[lit]
                th_off = th_off * self._mismatch[1].reshape(-1)[lit]
            if sw.steady_state:
                baseline = px.periodic_baseline(delta, dur, pj.frame_period_us(calib, state),
                                                tau_on, tau_off)
            else:
                baseline = np.zeros_like(delta)
            tmpl = px.pulse_events(delta - baseline, dur, tau_on, tau_off, th_on, th_off,
                                   px.refractory_period_us(biases, params, sw), sigma,
                                   params.noise_span_sigmas, params.max_events_per_pulse,
                                   decay_offset_log=baseline)
        else:
            tmpl = px.pulse_events(np.empty(0), 0.0, 0.0, 0.0, 1.0, 1.0)
            sigma = 0.0

        e_pix = tmpl.pixel
        e_start = light['start'][e_pix]
        e_t = e_start + tmpl.t_us + light['latency'][e_pix]

        # noise classification: candidate events need one normal per (pixel, chain) slot
        if sigma > 0:
            sure = params.noise_span_sigmas * sigma
            first_m = tmpl.first_on_margin[e_pix]
            own = tmpl.margin < sure
            gate = (tmpl.chain == 1) & (first_m < sure)
            cand = own | gate
            used = np.zeros(2 * max(int(lit.size), 1), bool)
            own_key = e_pix[own].astype(np.int64) * 2 + tmpl.chain[own]
            gate_key = e_pix[gate].astype(np.int64) * 2
            used[own_key] = True
            used[gate_key] = True
            slot_of = np.cumsum(used, dtype=np.int64) - 1
            n_slots = int(slot_of[-1] + 1) if used.size else 0
            zslot = np.full(e_pix.size, -1, np.int32)
            gslot = np.full(e_pix.size, -1, np.int32)
            zslot[own] = slot_of[own_key]
            gslot[gate] = slot_of[gate_key]
        else:
            first_m = np.zeros(e_pix.size, np.float32)
            cand = np.zeros(e_pix.size, bool)
            zslot = gslot = np.full(e_pix.size, -1, np.int32)
            n_slots = 0
        a = np.flatnonzero(~cand)
        s = np.flatnonzero(cand)
        pa, ps = e_pix[a], e_pix[s]

        ba_cdf = np.cumsum(px.background_rate_hz(light['dc_roi'], params, sw))
        st = _Static(
            key=key, n_lit=int(lit.size),
            a_t=e_t[a], a_sigma=light['jitter'][pa], a_x=light['x'][pa], a_y=light['y'][pa],
            a_p=tmpl.polarity[a], a_start=e_start[a],
            s_t=e_t[s], s_sigma=light['jitter'][ps], s_x=light['x'][ps], s_y=light['y'][ps],
            s_p=tmpl.polarity[s], s_start=e_start[s], s_margin=tmpl.margin[s],
            s_zslot=zslot[s], s_gslot=gslot[s], s_gmargin=first_m[s],
            n_slots=n_slots, noise_sigma=float(sigma),
            ba_x=light['ba_x'], ba_y=light['ba_y'],
            ba_cdf=ba_cdf, ba_rate_hz=float(ba_cdf[-1]) if ba_cdf.size else 0.0,
            lit_pixels=lit, photocurrent_pa=light['i_p'], dc_pa=light['i_dc'],
            peak_log=tmpl.peak if lit.size else np.empty(0), latency_us=light['latency'],
            pulse_us=light['duration'], scan_time_us=light['scan_t'], build_ms=0.0)
        st.build_ms = 1e3 * (time.perf_counter() - t0)
        return st

    # ------------------------------------------------------------------ frames

    def _segments(self, t_start, t_end):
        """States in force during [t_start, t_end): [(biases, state, lo_us, hi_us)] relative."""
        segs = []
        b, p = self._state_at(t_start)
        lo = 0.0
        for (tc, _, kind, value) in self._schedule:
            if tc <= t_start:
                continue
            if tc >= t_end:
                break
            rel = tc - t_start
            if rel > lo:
                segs.append((b, p, lo, rel))
                lo = rel
            if kind == 'biases':
                b = value
            else:
                p = value
        segs.append((b, p, lo, np.inf))
        return segs

    @staticmethod
    def _segment(st, lo, hi):
        """Return the events of ``st`` whose pulse starts in [lo, hi) µs (usually all)."""
        if lo <= 0.0 and hi == np.inf:
            return st
        a = np.flatnonzero((st.a_start >= lo) & (st.a_start < hi))
        s = np.flatnonzero((st.s_start >= lo) & (st.s_start < hi))
        return replace(st, a_t=st.a_t[a], a_sigma=st.a_sigma[a], a_x=st.a_x[a],
                       a_y=st.a_y[a], a_p=st.a_p[a], a_start=st.a_start[a], s_t=st.s_t[s],
                       s_sigma=st.s_sigma[s], s_x=st.s_x[s], s_y=st.s_y[s], s_p=st.s_p[s],
                       s_start=st.s_start[s], s_margin=st.s_margin[s],
                       s_zslot=st.s_zslot[s], s_gslot=st.s_gslot[s],
                       s_gmargin=st.s_gmargin[s])

    def _pulse_events_numpy(self, st, ranges, z, u):
        """Select and jitter the events of one segment → (t_ns, x, y, p) (numpy path)."""
        a0, a1, s0, s1 = ranges
        if s1 > s0:
            sig = np.float32(st.noise_sigma)
            zs = st.s_zslot[s0:s1]
            gs = st.s_gslot[s0:s1]
            ok = (zs < 0) | (st.s_margin[s0:s1] >= sig * z[np.maximum(zs, 0)])
            ok &= (gs < 0) | (st.s_gmargin[s0:s1] >= sig * z[np.maximum(gs, 0)])
            pick = np.flatnonzero(ok) + s0
        else:
            pick = np.empty(0, np.int64)
        t = np.concatenate([st.a_t[a0:a1], st.s_t[pick]])
        x = np.concatenate([st.a_x[a0:a1], st.s_x[pick]])
        y = np.concatenate([st.a_y[a0:a1], st.s_y[pick]])
        p = np.concatenate([st.a_p[a0:a1], st.s_p[pick]])
        if self.switches.jitter and t.size:
            sigma = np.concatenate([st.a_sigma[a0:a1], st.s_sigma[pick]])
            t = t + sigma * px.normal_quantiles()[u[:t.size]]
        return np.floor(t * 1000.0).astype(np.int64), x, y, p

    def _background(self, st, length, rng):
        """Background-activity events of one frame → (t_ns, x, y, p)."""
        if st.ba_rate_hz <= 0:
            return (np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.uint16),
                    np.empty(0, np.uint8))
        n = int(rng.poisson(st.ba_rate_hz * length * 1e-6))
        u = rng.random(n) * st.ba_cdf[-1]
        i = np.minimum(np.searchsorted(st.ba_cdf, u, side='right'), st.ba_cdf.size - 1)
        t = rng.random(n) * length
        p = (rng.random(n) < self.params.ba_on_fraction).astype(np.uint8)
        return np.floor(t * 1000.0).astype(np.int64), st.ba_x[i], st.ba_y[i], p

    def _use_numba(self):
        if self.backend == 'numpy':
            return False
        kernels = _frame_kernels()
        if kernels is None and self.backend == 'numba':
            raise RigError("backend 'numba' requested but numba is not importable")
        return kernels is not None

    def frame(self, encode=None):
        """Simulate the next frame and advance the clock → :class:`RigFrame`."""
        t_wall = time.perf_counter()
        k = self.frame_index
        b0, p0 = self._state_at(self._clock_us)
        period = pj.frame_period_us(self.calibration, p0)
        t_start = int(math.floor(self._clock_us + 0.5))
        t_end = int(math.floor(self._clock_us + period + 0.5))
        length = t_end - t_start
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, k]))

        segs = self._segments(float(t_start), float(t_end))
        statics = [(self._static(b, p), lo, hi) for (b, p, lo, hi) in segs]
        z = px.standard_normal_fast(rng, max(st.n_slots for st, _, _ in statics))
        plan = []
        for st, lo, hi in statics:
            seg = self._segment(st, lo, hi)
            ranges = (0, seg.a_t.size, 0, seg.s_t.size)
            plan.append((seg, ranges, px.uniform_u16(rng, seg.a_t.size + seg.s_t.size)))
        ba = self._background(statics[0][0], length, rng)
        pend = self._pending
        carried_in = int(pend[0].size)
        offset_ns = t_start * 1000
        length_ns = length * 1000
        horizon_ns = min(KEY_LIMIT_US, 3 * length) * 1000
        readout_on = bool(self.switches.readout_limit)
        service = px.readout_service_ns(self.params.readout_rate_mev_s)
        limit = int(self.params.fifo_depth_events) * service
        free_ns = self._readout_free_ns - offset_ns if self._readout_free_ns > px.NO_EVENT_NS \
            else px.NO_EVENT_NS

        if self._use_numba():
            kern = _frame_kernels()
            cap = carried_in + sum(int(u.size) for _, _, u in plan) + int(ba[0].size)
            buf_t = np.empty(cap, np.int64)
            buf_x = np.empty(cap, np.uint16)
            buf_y = np.empty(cap, np.uint16)
            buf_p = np.empty(cap, np.uint8)
            buf_k = np.empty(cap, np.int32)
            counts = np.zeros(length + 2, np.int64)   # [0]: events after the frame end
            pos = carried_in
            buf_t[:pos] = pend[0] - offset_ns
            buf_x[:pos], buf_y[:pos], buf_p[:pos] = pend[1], pend[2], pend[3]
            kern.histogram(buf_t, buf_k, counts, 0, pos, length_ns)
            lut = px.normal_quantiles()
            for st, (a0, a1, s0, s1), u in plan:
                pos = kern.select(st.a_t, st.a_sigma, st.a_x, st.a_y, st.a_p, a0, a1,
                                  st.s_t, st.s_sigma, st.s_x, st.s_y, st.s_p, st.s_margin,
                                  st.s_zslot, st.s_gslot, st.s_gmargin, s0, s1, z,
                                  np.float32(st.noise_sigma), u, lut,
                                  bool(self.switches.jitter), buf_t, buf_x, buf_y, buf_p,
                                  buf_k, counts, length_ns, pos)
            nb = int(ba[0].size)
            buf_t[pos:pos + nb] = ba[0]
            buf_x[pos:pos + nb], buf_y[pos:pos + nb], buf_p[pos:pos + nb] = ba[1], ba[2], ba[3]
            kern.histogram(buf_t, buf_k, counts, pos, pos + nb, length_ns)
            pos += nb
            ev = np.empty(pos, EVENT_DTYPE)
            carry_t = np.empty(pos, np.int64)
            carry_x = np.empty(pos, np.uint16)
            carry_y = np.empty(pos, np.uint16)
            carry_p = np.empty(pos, np.uint8)
            res = kern.sort_readout(buf_t[:pos], buf_x[:pos], buf_y[:pos], buf_p[:pos],
                                    buf_k[:pos], counts, horizon_ns, t_start, readout_on,
                                    service, limit, free_ns, ev['t'], ev['x'], ev['y'],
                                    ev['p'], carry_t, carry_x, carry_y, carry_p)
            n_out, n_carry, beyond, dropped, free_next, max_delay_ns = (int(v) for v in res)
            ev = ev[:n_out]
            self._pending = (carry_t[:n_carry] + offset_ns, carry_x[:n_carry].copy(),
                             carry_y[:n_carry].copy(), carry_p[:n_carry].copy())
        else:
            parts = [(pend[0] - offset_ns,) + tuple(pend[1:])]
            for st, ranges, u in plan:
                parts.append(self._pulse_events_numpy(st, ranges, z, u))
            parts.append(ba)
            t_ns = np.concatenate([q[0] for q in parts])
            x = np.concatenate([q[1] for q in parts])
            y = np.concatenate([q[2] for q in parts])
            p = np.concatenate([q[3] for q in parts])
            np.maximum(t_ns, 0, out=t_ns)
            inside = t_ns < length_ns
            beyond = 0
            if not inside.all():
                later = ~inside
                keep_later = later & (t_ns < horizon_ns)
                beyond = int(np.count_nonzero(later) - np.count_nonzero(keep_later))
                self._pending = (t_ns[keep_later] + offset_ns, x[keep_later], y[keep_later],
                                 p[keep_later])
                t_ns, x, y, p = t_ns[inside], x[inside], y[inside], p[inside]
            else:
                self._pending = _empty_pending()
            order = np.argsort((t_ns // 1000).astype(np.uint16), kind='stable')
            t_sorted = t_ns[order]
            dropped, max_delay_ns = 0, 0
            if readout_on and t_sorted.size:
                t_out, kept, free_next, dropped = px.readout_ns(
                    t_sorted, service, self.params.fifo_depth_events, free_ns, self.backend)
                if dropped:
                    order, t_out, t_sorted = order[kept], t_out[kept], t_sorted[kept]
                max_delay_ns = int(np.max(t_out - t_sorted)) if t_out.size else 0
            else:
                t_out, free_next = t_sorted, free_ns
            ev = np.empty(order.size, EVENT_DTYPE)
            ev['t'] = t_out // 1000 + t_start
            ev['x'] = x[order]
            ev['y'] = y[order]
            ev['p'] = p[order]
        if readout_on and free_next > px.NO_EVENT_NS:
            self._readout_free_ns = free_next + offset_ns

        if self._held.size:
            ev = np.concatenate([self._held, ev])
        if ev.size and int(ev['t'][-1]) >= t_end:       # read out after the frame end
            cut = int(np.searchsorted(ev['t'], t_end, side='left'))
            self._held = ev[cut:].copy()
            ev = ev[:cut]
        else:
            self._held = np.empty(0, EVENT_DTYPE)

        offsets = pj.trigger_offsets_us(self.calibration, p0)
        trig = np.zeros(len(offsets), TRIGGER_DTYPE)
        trig['t'] = [t_start + int(round(o)) for o in offsets]
        trig['id'] = pj.TRIGGER_CHANNEL
        trig['p'] = 1
        sim_ms = 1e3 * (time.perf_counter() - t_wall)

        data, encode_ms = self._encode(ev, trig, encode)
        n_on = int(np.count_nonzero(ev['p']))
        stats = {'events': int(ev.size), 'on': n_on, 'off': int(ev.size) - n_on,
                 'background': int(ba[0].size), 'carried_in': carried_in,
                 'carried_out': int(self._pending[0].size + self._held.size),
                 'readout_dropped': int(dropped), 'beyond_horizon': int(beyond),
                 'max_readout_delay_us': max_delay_ns / 1000.0, 'triggers': int(trig.size),
                 'sim_ms': sim_ms, 'encode_ms': encode_ms,
                 'static_build_ms': float(sum(st.build_ms for st, _, _ in statics))}
        for st, _, _ in statics:
            st.build_ms = 0.0   # report a build once
        for name in ('events', 'on', 'off', 'background', 'readout_dropped',
                     'beyond_horizon', 'triggers'):
            self.totals[name] += stats[name]
        self.totals['frames'] += 1

        self._clock_us += period
        self._commit_until(self._clock_us)
        self.frame_index += 1
        return RigFrame(index=k, t_start_us=t_start, t_end_us=t_end, events=ev, triggers=trig,
                        evt3=data, biases=dict(b0), projector=p0, stats=stats)

    def _encode(self, ev, trig, encode):
        if not ((encode is None and self._encoder is not None) or encode):
            return None, 0.0
        if self._encoder is None:
            from evspec_driver.core.evt3 import Evt3Encoder
            self._encoder = Evt3Encoder(width=self.width, height=self.height,
                                        backend=self.backend)
        t_enc = time.perf_counter()
        data = self._encoder.encode(ev, trig)
        return data, 1e3 * (time.perf_counter() - t_enc)

    def frames(self, count, encode=None):
        """Simulate ``count`` consecutive frames, yielding each (:meth:`frame`)."""
        if int(count) < 0:
            raise RigError(f'frame count must be >= 0, got {count!r}')
        for _ in range(int(count)):
            yield self.frame(encode=encode)

    def flush(self, encode=None):
        """Events still held or carried after the last frame, as a final :class:`RigFrame`.

        The tail of slow OFF events (index -1, no triggers), read out like a frame; None when
        nothing is left. Does not advance the clock or the frame counter.
        """
        t_pend, x, y, p = self._pending
        if not t_pend.size and not self._held.size:
            return None
        order = np.argsort(t_pend, kind='stable')
        t_ns = t_pend[order]
        if self.switches.readout_limit and t_ns.size:
            service = px.readout_service_ns(self.params.readout_rate_mev_s)
            t_out, kept, free_next, _ = px.readout_ns(t_ns, service,
                                                      self.params.fifo_depth_events,
                                                      self._readout_free_ns, self.backend)
            self._readout_free_ns = free_next
            order, t_ns = order[kept], t_out[kept]
        ev = np.empty(order.size, EVENT_DTYPE)
        ev['t'] = t_ns // 1000
        ev['x'], ev['y'], ev['p'] = x[order], y[order], p[order]
        ev = np.concatenate([self._held, ev])
        self._held = np.empty(0, EVENT_DTYPE)
        self._pending = _empty_pending()
        trig = np.zeros(0, TRIGGER_DTYPE)
        data, _ = self._encode(ev, trig, encode)
        n_on = int(np.count_nonzero(ev['p']))
        self.totals['events'] += int(ev.size)
        self.totals['on'] += n_on
        self.totals['off'] += int(ev.size) - n_on
        t0 = int(ev['t'][0]) if ev.size else self.time_us
        t1 = int(ev['t'][-1]) + 1 if ev.size else t0
        return RigFrame(index=-1, t_start_us=t0, t_end_us=t1, events=ev, triggers=trig,
                        evt3=data, biases=self.biases, projector=self.projector,
                        stats={'events': int(ev.size), 'on': n_on, 'off': int(ev.size) - n_on})

    # ------------------------------------------------------------------ ground truth

    def pixel_truth(self, biases=None, projector=None):
        """Per-pixel simulated quantities for a state (default: the one in force next).

        Returns a dict of (H, W) float32 images (NaN where not lit): ``photocurrent_pa``
        pulse photocurrent, ``dc_photocurrent_pa`` ambient + dark, ``peak_log`` noise-free
        peak swing [ln units], ``latency_us``, ``pulse_us`` pulse length,
        ``scan_time_us`` nominal time the spot passes the pixel centre after the frame start
        [µs] (NaN for a flood), ``expected_time_us`` scan time + latency.
        """
        b, p = self._state_at(self._clock_us)
        st = self._static(biases or b, projector or p)
        out = {}
        for name, values in (('photocurrent_pa', st.photocurrent_pa),
                             ('dc_photocurrent_pa', st.dc_pa), ('peak_log', st.peak_log),
                             ('latency_us', st.latency_us), ('pulse_us', st.pulse_us),
                             ('scan_time_us', st.scan_time_us)):
            img = np.full(self.width * self.height, np.nan, np.float32)
            if st.lit_pixels.size:
                img[st.lit_pixels] = values
            out[name] = img.reshape(self.height, self.width)
        out['expected_time_us'] = out['scan_time_us'] + out['latency_us']
        return out

    def ground_truth(self):
        """Return the static ground truth of the pose: dict of (H, W[, B]) arrays + band names.

        ``depth`` float32 [m] (NaN none), ``label`` uint8, ``material_id`` uint16,
        ``reflectance`` float32 (H, W, B), ``lit`` bool, ``projector_line`` /
        ``projector_sample`` float32, ``cos_incidence`` float32, ``projector_distance``
        float32 [m], ``band_names`` tuple.
        """
        r = self._render
        return {'depth': r.depth, 'label': r.label, 'material_id': r.material_id,
                'reflectance': r.reflectance, 'lit': r.lit,
                'projector_line': r.projector_line, 'projector_sample': r.projector_sample,
                'cos_incidence': r.cos_incidence,
                'projector_distance': r.projector_distance, 'band_names': r.band_names}

    def describe(self):
        """JSON-friendly description of the rig configuration (for tools and logs)."""
        return {'scene': self.scene.name, 'scene_params': _jsonable(self.scene.params),
                'rig': self.calibration.name, 'seed': self.seed,
                'width': self.width, 'height': self.height, 'roi': list(self.roi),
                'ambient_lux': self.ambient_lux, 'start_time_us': self.start_time_us,
                'biases': self.biases, 'projector': self.projector.as_dict(),
                'band_names': list(self.calibration.band_names),
                'pixel_params': self.params.as_dict(), 'switches': self.switches.as_dict(),
                'illumination': self.illumination.as_dict(),
                'lit_pixels': int(self._lit_flat.size),
                'render_ms': float(self._render.render_ms)}


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _empty_pending():
    return (np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.uint16),
            np.empty(0, np.uint8))


# --------------------------------------------------------------------------------------
# numba kernels of the per-frame work (same arithmetic as the numpy path, so both give the
# same events bit for bit)


def _select_loop(a_t, a_sigma, a_x, a_y, a_p, a0, a1, s_t, s_sigma, s_x, s_y, s_p, s_margin,
                 s_zslot, s_gslot, s_gmargin, s0, s1, z, noise_sigma, u, lut, jitter,
                 out_t, out_x, out_y, out_p, out_key, counts, length_ns, pos):
    k = 0
    for j in range(a0, a1):
        t = a_t[j]
        if jitter:
            t = t + a_sigma[j] * lut[u[k]]
        k += 1
        tn = max(np.int64(np.floor(t * 1000.0)), 0)
        out_t[pos] = tn
        out_x[pos] = a_x[j]
        out_y[pos] = a_y[j]
        out_p[pos] = a_p[j]
        key = tn // 1000 if tn < length_ns else -1
        out_key[pos] = key
        counts[key + 1] += 1
        pos += 1
    for j in range(s0, s1):
        zs = s_zslot[j]
        if zs >= 0 and s_margin[j] < noise_sigma * z[zs]:
            continue
        gs = s_gslot[j]
        if gs >= 0 and s_gmargin[j] < noise_sigma * z[gs]:
            continue
        t = s_t[j]
        if jitter:
            t = t + s_sigma[j] * lut[u[k]]
        k += 1
        tn = max(np.int64(np.floor(t * 1000.0)), 0)
        out_t[pos] = tn
        out_x[pos] = s_x[j]
        out_y[pos] = s_y[j]
        out_p[pos] = s_p[j]
        key = tn // 1000 if tn < length_ns else -1
        out_key[pos] = key
        counts[key + 1] += 1
        pos += 1
    return pos


def _histogram_loop(t_ns, keys, counts, lo, hi, length_ns):
    for i in range(lo, hi):
        tn = t_ns[i]
        if tn < 0:
            tn = 0
            t_ns[i] = 0
        key = tn // 1000 if tn < length_ns else -1
        keys[i] = key
        counts[key + 1] += 1


def _sort_readout_loop(t_ns, x, y, p, keys, counts, horizon_ns, t_start_us, readout_on,
                       service, limit, free, ev_t, ev_x, ev_y, ev_p, carry_t, carry_x,
                       carry_y, carry_p):
    n = t_ns.shape[0]
    bins = counts.shape[0] - 1
    counts[0] = 0                       # it counted the events after the frame end
    for b in range(1, bins + 1):
        counts[b] += counts[b - 1]
    m = counts[bins]
    st = np.empty(m, np.int64)
    sx = np.empty(m, np.uint16)
    sy = np.empty(m, np.uint16)
    sp = np.empty(m, np.uint8)
    n_carry = 0
    beyond = 0
    for i in range(n):
        key = keys[i]
        if key >= 0:
            j = counts[key]
            counts[key] = j + 1
            st[j] = t_ns[i]
            sx[j] = x[i]
            sy[j] = y[i]
            sp[j] = p[i]
        elif t_ns[i] < horizon_ns:
            carry_t[n_carry] = t_ns[i]
            carry_x[n_carry] = x[i]
            carry_y[n_carry] = y[i]
            carry_p[n_carry] = p[i]
            n_carry += 1
        else:
            beyond += 1
    n_out = 0
    dropped = 0
    max_delay = 0
    for j in range(m):
        ti = st[j]
        to = ti
        if readout_on:
            start = free if free > ti else ti
            if start - ti > limit:
                dropped += 1
                continue
            to = start
            free = start + service
            if start - ti > max_delay:
                max_delay = start - ti
        ev_t[n_out] = to // 1000 + t_start_us
        ev_x[n_out] = sx[j]
        ev_y[n_out] = sy[j]
        ev_p[n_out] = sp[j]
        n_out += 1
    return n_out, n_carry, beyond, dropped, free, max_delay


class _Kernels:
    def __init__(self, select, histogram, sort_readout):
        self.select = select
        self.histogram = histogram
        self.sort_readout = sort_readout


_KERNELS = None


def _frame_kernels():
    """Return the numba-compiled frame kernels, or None when numba is not importable."""
    global _KERNELS
    if _KERNELS is None:
        try:
            import numba
        except ImportError:
            _KERNELS = False
        else:
            jit = numba.njit(cache=True, nogil=True)
            _KERNELS = _Kernels(jit(_select_loop), jit(_histogram_loop),
                                jit(_sort_readout_loop))
    return _KERNELS or None
