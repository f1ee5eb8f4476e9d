"""Training and evaluation data: seeded canopy scenes seen by the virtual rig.

Every sample is what ``segmentation_node`` would receive for one scene — an rgb8 colour
image (``spectral/rgb``) and a 32FC1 depth image (``depth/image``, NaN = none) — plus the
per-pixel ground-truth labels of the renderer (0 background, 1 leaf, 2 branch).

Scenes (:func:`paper_split`): 31 canopy scenes, seeds 0–30, split 21 train / 10 test as in
the paper; each seed also draws its distance in [0.8, 1.2] m. :func:`extra_training_specs`
adds a larger seeded training set (seeds from 1000; never overlaps the test seeds).

Where the inputs come from (an :class:`InputSource`):

- ``pipeline`` (:class:`PipelineSource`): the rig's event stream through the public core
  of ``evspec_depth`` (depth: one simulated SCAN frame → ``DepthEstimator``,
  :func:`depth_from_rig_events`) and ``evspec_spectral`` (colour: the adapter point
  :data:`SPECTRAL_ENTRY_POINT`), exactly as the nodes would produce them. Found at run time
  (:func:`pipeline_status`); an input whose pipeline is not there comes from the fallback
  and the source's name says so (``pipeline_depth``: depth from the pipeline only).
- ``physical`` (:class:`PhysicalSource`): the fallback. Colour = the rig's own pixel model
  under R / G / B laser flashes (``VirtualRig.pixel_truth``: the photoreceptor's swing,
  bandwidth-limited, for every pixel), turned into the threshold-sweep estimate a spectral
  pipeline makes — per-pixel threshold mismatch, temporal noise over repeated flashes,
  quantisation to the sweep's bias step, no estimate below the lowest threshold — and
  mapped back to relative reflectance × shading by a monotone response curve fitted once
  on a calibration scene. Depth = ground truth where the point is lit *and* the white scan
  makes the pixel fire, within the depth node's default 0.2–3 m, plus triangulation noise
  σ_z = 5 mm · (z / 1 m)², holes at depth edges (mixed pixels) and 1 % random dropouts.
- ``auto``: each input from its pipeline when available, else from ``physical``.

Rendered samples are cached as ``.npz`` in a cache folder keyed by source, seed and
distance. No rclpy, no message packages.
"""

import hashlib
import importlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ['SceneSpec', 'Sample', 'InputSource', 'PhysicalSource', 'PipelineSource',
           'PipelineUnavailable', 'paper_split', 'extra_training_specs', 'pipeline_status',
           'make_source', 'load_samples', 'encode_rgb8', 'depth_from_rig_events',
           'DEFAULT_CACHE']

PAPER_SCENES = 31
PAPER_TRAIN = 21
EXTRA_FIRST_SEED = 1000
DISTANCE_RANGE_M = (0.8, 1.2)
DEFAULT_CACHE = Path.home() / '.cache' / 'evspec_segmentation'
DEPTH_RANGE_M = (0.2, 3.0)          # evspec_depth's default min_depth_m / max_depth_m
CALIBRATION_SEED = 99991            # the scene the fallback's response curve is fitted on


@dataclass(frozen=True)
class SceneSpec:
    """One canopy scene: ``seed``, ``distance_m`` [m], ``split`` ('train' / 'test')."""

    seed: int
    distance_m: float
    split: str = 'train'

    @property
    def name(self):
        return f'canopy_s{self.seed}_d{self.distance_m:.3f}'


@dataclass
class Sample:
    """A rendered scene: the node's two inputs and the ground truth.

    ``rgb``: (H, W, 3) uint8 (``spectral/rgb``); ``depth``: (H, W) float32 [m], NaN = none
    (``depth/image``); ``label``: (H, W) uint8 0 background / 1 leaf / 2 branch;
    ``spec``: :class:`SceneSpec`; ``source``: which input source made it.
    """

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    spec: SceneSpec
    source: str


def _distance(seed):
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E6D]))
    return round(float(rng.uniform(*DISTANCE_RANGE_M)), 3)


def paper_split():
    """Return ``(train, test)`` lists of :class:`SceneSpec`: seeds 0–20 and 21–30."""
    specs = [SceneSpec(s, _distance(s), 'train' if s < PAPER_TRAIN else 'test')
             for s in range(PAPER_SCENES)]
    return specs[:PAPER_TRAIN], specs[PAPER_TRAIN:]


def extra_training_specs(count, first_seed=EXTRA_FIRST_SEED):
    """Return ``count`` further training scenes (seeds ``first_seed`` …)."""
    if first_seed < PAPER_SCENES:
        raise ValueError(f'extra seeds must start at >= {PAPER_SCENES} (test seeds are '
                         f'{PAPER_TRAIN}..{PAPER_SCENES - 1})')
    return [SceneSpec(s, _distance(s), 'train') for s in range(first_seed, first_seed + count)]


def encode_rgb8(relative):
    """Encode relative reflectance × shading (1 = 99 % panel at 1 m) as sRGB-like rgb8.

    ``relative``: (H, W, 3) float, NaN / ≤ 0 = black. ``v = 255 · clip(x, 0, 1)^(1/2.2)``.
    """
    x = np.nan_to_num(np.asarray(relative, dtype=np.float64), nan=0.0)
    return np.round(255.0 * np.clip(x, 0.0, 1.0) ** (1.0 / 2.2)).astype(np.uint8)


class InputSource:
    """Makes the (colour, depth) inputs of a scene; subclasses set ``name``."""

    name = 'base'

    def describe(self):
        """Return a JSON-friendly description of the source (for cache keys and reports)."""
        return {'name': self.name}

    def cache_key(self, spec):
        """Return a file-name-safe key of ``spec`` under this source."""
        blob = json.dumps([self.describe(), spec.seed, spec.distance_m], sort_keys=True)
        return f'{spec.name}_{self.name}_{hashlib.sha1(blob.encode()).hexdigest()[:10]}'

    def render(self, spec):
        """Return the :class:`Sample` of ``spec``."""
        raise NotImplementedError


# ---------------------------------------------------------------------------- physical


def _mismatch_on(rig):
    """Return the rig's fixed per-pixel ON-threshold mismatch factors (H, W) float32."""
    from evspec_driver.core import pixel as px
    return px.mismatch_factors((rig.height, rig.width), rig.seed, rig.params.mismatch_sigma)[0]


class PhysicalSource(InputSource):
    """The physically based fallback described in the module docstring.

    ``sweep_step_codes``: bias step of the simulated threshold sweep [codes];
    ``flashes_per_step``: flashes per step (a pixel counts as firing if any flash fires);
    ``depth_sigma_m_at_1m``: triangulation noise at 1 m [m] (∝ z²); ``dropout``: fraction
    of depth pixels lost at random; ``seed``: noise seed (combined with the scene seed).
    """

    name = 'physical'

    def __init__(self, sweep_step_codes=4, flashes_per_step=3, depth_sigma_m_at_1m=0.005,
                 dropout=0.01, edge_jump_m=0.05, seed=0, calibration='portable'):
        self.sweep_step_codes = int(sweep_step_codes)
        self.flashes_per_step = int(flashes_per_step)
        self.depth_sigma_m_at_1m = float(depth_sigma_m_at_1m)
        self.dropout = float(dropout)
        self.edge_jump_m = float(edge_jump_m)
        self.seed = int(seed)
        self.calibration = calibration
        self._curves = None

    def describe(self):
        """Return the source's parameters (JSON-friendly)."""
        return {'name': self.name, 'sweep_step_codes': self.sweep_step_codes,
                'flashes_per_step': self.flashes_per_step,
                'depth_sigma_m_at_1m': self.depth_sigma_m_at_1m, 'dropout': self.dropout,
                'edge_jump_m': self.edge_jump_m, 'seed': self.seed,
                'calibration': str(self.calibration), 'version': 1}

    @staticmethod
    def _rig(seed, distance_m, calibration):
        from evspec_driver.core import scenes, virtual_rig
        scene = scenes.make_scene('canopy', seed=int(seed), distance_m=float(distance_m))
        return virtual_rig.VirtualRig(scene, calibration, seed=int(seed), encode=False)

    @staticmethod
    def _band_swings(rig):
        """Noise-free photoreceptor swing [ln] per band flash: (H, W, B) float32, NaN unlit."""
        from evspec_driver.core import projector as pj
        names = rig.calibration.band_names
        return np.stack([rig.pixel_truth(projector=pj.ProjectorState('FLASH', band=b))
                         ['peak_log'] for b in names], axis=2), names

    def response_curves(self):
        """Monotone curves swing [ln] → relative photocurrent per band, fitted once.

        Fitted on the calibration canopy scene (seed :data:`CALIBRATION_SEED`, 1 m):
        lit pixels binned by swing, the median ``relative_photocurrent`` per bin, made
        non-decreasing. Returns a list of ``(swing_knots, relative_knots)`` per band.
        """
        if self._curves is None:
            rig = self._rig(CALIBRATION_SEED, 1.0, self.calibration)
            swings, _ = self._band_swings(rig)
            rel = rig.render.relative_photocurrent()
            curves = []
            for b in range(swings.shape[2]):
                s, r = swings[..., b].ravel(), rel[..., b].ravel()
                ok = np.isfinite(s) & (s > 0)
                order = np.argsort(s[ok])
                s_sorted, r_sorted = s[ok][order], r[ok][order]
                bins = np.array_split(np.arange(s_sorted.size), 200)
                knots_s = np.array([s_sorted[i].mean() for i in bins if i.size])
                knots_r = np.maximum.accumulate(np.array([np.median(r_sorted[i])
                                                          for i in bins if i.size]))
                curves.append((np.concatenate([[0.0], knots_s]),
                               np.concatenate([[0.0], knots_r])))
            self._curves = curves
        return self._curves

    def _colour(self, rig, rng):
        from evspec_driver.core import pixel as px
        swings, _ = self._band_swings(rig)
        kappa = px.contrast_per_code(rig.params)
        diff = float(rig.biases['bias_diff'])
        lowest = 374.0                              # Gen3.1 lowest bias_diff_on [code]
        highest = 1800.0
        mismatch_on = _mismatch_on(rig)
        sigma = rig.params.noise_sigma
        step = self.sweep_step_codes
        rel = np.zeros(swings.shape, np.float32)
        for b, (knots_s, knots_r) in enumerate(self.response_curves()):
            s = swings[..., b]
            lit = np.isfinite(s)
            # best of F flashes: the largest of F comparator noise draws
            z = rng.standard_normal((self.flashes_per_step,) + s.shape).max(axis=0)
            code = diff + np.floor((np.where(lit, s, 0.0) + sigma * z) /
                                   (kappa * mismatch_on))
            code = np.minimum(code, highest)
            fired = lit & (code >= lowest)
            code_q = lowest + np.floor((code - lowest) / step) * step
            swing_est = (code_q + 0.5 * step - diff) * kappa
            estimate = np.interp(swing_est, knots_s, knots_r)
            rel[..., b] = np.where(fired, estimate, 0.0)
        return encode_rgb8(rel)

    def _depth(self, rig, rng):
        from evspec_driver.core import pixel as px
        render = rig.render
        truth = render.depth
        swing = rig.pixel_truth()['peak_log']                 # the white scan
        theta_on, _ = px.contrast_thresholds(rig.biases, rig.params)
        sigma = rig.params.noise_sigma
        fires = np.isfinite(swing) & (np.nan_to_num(swing) + sigma * rng.standard_normal(
            swing.shape) >= theta_on * _mismatch_on(rig))
        z = truth.astype(np.float64)
        noisy = z + rng.standard_normal(z.shape) * self.depth_sigma_m_at_1m * z ** 2
        valid = fires & render.lit & np.isfinite(z)
        valid &= (noisy >= DEPTH_RANGE_M[0]) & (noisy <= DEPTH_RANGE_M[1])
        # mixed pixels at depth edges: half of them are rejected by the pipeline
        zf = np.nan_to_num(z, nan=100.0)
        jump = np.zeros(z.shape, bool)
        jump[:, 1:] |= np.abs(np.diff(zf, axis=1)) > self.edge_jump_m
        jump[:, :-1] |= np.abs(np.diff(zf, axis=1)) > self.edge_jump_m
        jump[1:] |= np.abs(np.diff(zf, axis=0)) > self.edge_jump_m
        jump[:-1] |= np.abs(np.diff(zf, axis=0)) > self.edge_jump_m
        valid &= ~(jump & (rng.random(z.shape) < 0.5))
        valid &= rng.random(z.shape) >= self.dropout
        return np.where(valid, noisy, np.nan).astype(np.float32)

    def render(self, spec):
        """Render ``spec`` through the fallback model → :class:`Sample`."""
        rig = self._rig(spec.seed, spec.distance_m, self.calibration)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(spec.seed),
                                                            0x706879]))
        rgb = self._colour(rig, rng)
        depth = self._depth(rig, rng)
        return Sample(rgb=rgb, depth=depth, label=np.array(rig.render.label, np.uint8),
                      spec=spec, source=self.name)


# ---------------------------------------------------------------------------- pipeline


class PipelineUnavailable(RuntimeError):
    """A pipeline input (depth or colour) whose package does not (yet) offer what is needed."""


def depth_from_rig_events(rig):
    """Depth through ``evspec_depth``'s core: one SCAN frame of ``rig`` → (H, W) float32 [m].

    Simulates the rig's next projector frame (the white scan, the events the camera would
    send) and runs ``evspec_depth.core.pipeline.DepthEstimator.depth_from_events`` on it
    with its default configuration (0.2–3 m), exactly what ``depth_node`` publishes on
    ``depth/image``. NaN = no depth.
    """
    from evspec_depth.core.pipeline import DepthEstimator
    estimator = _ESTIMATORS.get(rig.calibration.name)
    if estimator is None:
        estimator = _ESTIMATORS[rig.calibration.name] = DepthEstimator(rig.calibration)
    frame = rig.frame()
    return estimator.depth_from_events(frame.events, frame.t_start_us).depth


_ESTIMATORS = {}


def _resolve_depth():
    try:
        from evspec_depth.core.pipeline import DepthEstimator
    except ImportError as error:
        raise PipelineUnavailable(f'evspec_depth.core.pipeline.DepthEstimator cannot be '
                                  f'imported ({error})') from None
    if not hasattr(DepthEstimator, 'depth_from_events'):
        raise PipelineUnavailable('evspec_depth DepthEstimator has no depth_from_events()')
    return depth_from_rig_events


def _resolve_rgb():
    module_name, function_name = SPECTRAL_ENTRY_POINT
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise PipelineUnavailable(f'{module_name} cannot be imported ({error})') from None
    function = getattr(module, function_name, None)
    if function is None:
        raise PipelineUnavailable(f'{module_name} has no {function_name}(rig) yet (the '
                                  'adapter point of evspec_segmentation.core.dataset)')
    return function


SPECTRAL_ENTRY_POINT = ('evspec_spectral.core', 'rgb_from_rig')
"""The adapter point of the colour input: ``evspec_spectral.core.rgb_from_rig(rig) -> (H,
W, 3) uint8``, which should run an R, G, B threshold sweep on the virtual rig (bias steps ×
flashes per band, through the spectral core's sweep assembly and threshold estimate) and
return what ``spectral_node`` publishes on ``spectral/rgb`` (it does; where the package
cannot be imported the colour comes from :class:`PhysicalSource`). Depth goes through
``evspec_depth``: :func:`depth_from_rig_events`."""


def pipeline_status():
    """Return ``{'depth': (available, reason), 'rgb': (available, reason)}``."""
    out = {}
    for kind, resolve in (('depth', _resolve_depth), ('rgb', _resolve_rgb)):
        try:
            resolve()
            out[kind] = (True, 'ok')
        except PipelineUnavailable as error:
            out[kind] = (False, str(error))
    return out


class PipelineSource(InputSource):
    """Inputs from the real pipelines run on the virtual rig, per input where available.

    ``depth_fn(rig)`` / ``rgb_fn(rig)``: callables (default: the pipeline functions found
    by :func:`pipeline_status`); ``None`` after resolution means that input comes from the
    physical fallback (``fallback``), and the source's name says so: ``pipeline`` (both
    from the pipelines), ``pipeline_depth`` (depth from ``evspec_depth``, colour from the
    fallback) or ``pipeline_rgb``.
    """

    def __init__(self, depth_fn=None, rgb_fn=None, require_both=False, fallback=None,
                 calibration='portable'):
        status = pipeline_status()
        if depth_fn is None and status['depth'][0]:
            depth_fn = _resolve_depth()
        if rgb_fn is None and status['rgb'][0]:
            rgb_fn = _resolve_rgb()
        missing = [f'{k}: {status[k][1]}' for k, fn in (('depth', depth_fn), ('rgb', rgb_fn))
                   if fn is None]
        if require_both and missing:
            raise PipelineUnavailable('pipeline input source unavailable: ' + '; '.join(missing))
        if depth_fn is None and rgb_fn is None:
            raise PipelineUnavailable('no pipeline input available: ' + '; '.join(missing))
        self.depth_fn, self.rgb_fn = depth_fn, rgb_fn
        self.missing = missing
        self.fallback = fallback or PhysicalSource(calibration=calibration)
        self.calibration = calibration
        self.name = ('pipeline' if depth_fn and rgb_fn else
                     'pipeline_depth' if depth_fn else 'pipeline_rgb')

    def describe(self):
        """Return the source's identity (JSON-friendly)."""
        return {'name': self.name,
                'depth': getattr(self.depth_fn, '__qualname__', 'physical fallback'),
                'rgb': getattr(self.rgb_fn, '__qualname__', 'physical fallback'),
                'fallback': self.fallback.describe(), 'calibration': str(self.calibration)}

    def render(self, spec):
        """Run the pipelines (and the fallback where needed) on the scene → :class:`Sample`."""
        rig = PhysicalSource._rig(spec.seed, spec.distance_m, self.calibration)
        rng = np.random.default_rng(np.random.SeedSequence([self.fallback.seed,
                                                            int(spec.seed), 0x706879]))
        shape = rig.render.depth.shape
        rgb = (np.asarray(self.rgb_fn(rig)) if self.rgb_fn is not None
               else self.fallback._colour(rig, rng))
        depth = (np.asarray(self.depth_fn(rig), dtype=np.float32) if self.depth_fn is not None
                 else self.fallback._depth(rig, rng))
        if depth.shape != shape or rgb.shape != shape + (3,) or rgb.dtype != np.uint8:
            raise PipelineUnavailable(f'pipeline returned depth {depth.shape} / colour '
                                      f'{rgb.shape} {rgb.dtype}; expected {shape} float32 '
                                      f'and {shape + (3,)} uint8')
        return Sample(rgb=rgb, depth=depth, label=np.array(rig.render.label, np.uint8),
                      spec=spec, source=self.name)


def make_source(mode='auto', **kwargs):
    """Return ``(source, note)`` for ``mode`` 'auto' / 'pipeline' / 'physical'.

    'auto': every input from its pipeline where :func:`pipeline_status` finds it, the rest
    from the physical fallback; 'pipeline': both from the pipelines, else
    :class:`PipelineUnavailable`; 'physical': the fallback only. ``note`` says what was
    chosen and why.
    """
    if mode not in ('auto', 'pipeline', 'physical'):
        raise ValueError(f"input source must be auto, pipeline or physical, got {mode!r}")
    if mode == 'physical':
        return PhysicalSource(**kwargs), 'physical fallback (requested)'
    status = pipeline_status()
    if mode == 'pipeline' or any(ok for ok, _ in status.values()):
        source = PipelineSource(require_both=(mode == 'pipeline'), **kwargs)
        parts = [f'{k} from the {"pipeline" if ok else "physical fallback (" + why + ")"}'
                 for k, (ok, why) in status.items()]
        return source, f'{source.name}: ' + '; '.join(parts)
    reasons = '; '.join(f'{k}: {why}' for k, (_, why) in status.items())
    return PhysicalSource(**kwargs), f'physical fallback (pipelines unavailable: {reasons})'


def load_samples(specs, source, cache_dir=DEFAULT_CACHE, progress=None):
    """Render (or read from ``cache_dir``) every spec → list of :class:`Sample`.

    ``cache_dir=None`` disables the cache; ``progress(i, n, spec, cached)`` is called per
    scene.
    """
    out = []
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    for i, spec in enumerate(specs):
        path = cache / f'{source.cache_key(spec)}.npz' if cache is not None else None
        cached = path is not None and path.exists()
        sample = None
        if cached:
            try:
                with np.load(path) as data:
                    sample = Sample(rgb=data['rgb'], depth=data['depth'],
                                    label=data['label'], spec=spec, source=source.name)
            except (OSError, ValueError, KeyError):
                cached = False
        if sample is None:
            sample = source.render(spec)
            if path is not None:
                tmp = path.with_suffix('.tmp.npz')
                np.savez_compressed(tmp, rgb=sample.rgb, depth=sample.depth,
                                    label=sample.label)
                tmp.replace(path)
        if progress is not None:
            progress(i, len(specs), spec, cached)
        out.append(sample)
    return out
