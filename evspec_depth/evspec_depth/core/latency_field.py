"""Per-scan latency field: how late every pixel fires after the spot crosses it [µs].

Why a field: event latency grows as light drops (the rig's time map law
``latency(I) = a + Σ c_i I^-(i+1)``), and ``I`` depends on the unknown reflectance of each
surface, so latency cannot be computed per pixel from the calibration alone. It can be
measured from the scan itself: per pixel the scan model predicts, for each line parity, the
time of the beam's passage up to a whole number of line pairs (the epipolar sample fixes
the phase within a line: ``phase_even`` / ``phase_odd``). So every pixel votes for two
latency values modulo ``2 · line_period`` — one of them is right. Inside a block of pixels
on one surface the right value is common to all votes, the wrong ones scatter with the
phase (they fall at ``L ± 2 φ T``); the histogram peak per block is the latency modulo
``2T``.

Two ambiguities remain, both resolved here:

- near the camera's centre column (``φ ≈ 0.5``) the two wrong clusters merge at ``L + T``
  and tie with ``L``: such blocks are *ambiguous* and take, of the two, the value nearer to
  the median of the unambiguous blocks around them;
- the multiple of ``2T``: the latency law gives a floor, the latency of the brightest
  possible surface (``reflectance_max`` × 99 % panel, facing the projector) at the block's
  distance from the projector; the field takes the smallest value at or above
  ``floor − tolerance``. This holds while a surface is less than ``2T`` (≈ 36 µs) later than
  that floor — true for the lab scenes; very dark or far surfaces (a canopy's soil at 3 m)
  break it (README, "Not done / known limits").
"""

from dataclasses import dataclass

import numpy as np

from .backend import numba_kernels, resolve_backend

HOUGH_BINS = 72
SMOOTHING = np.array([0.25, 0.6, 1.0, 0.6, 0.25])


@dataclass(frozen=True)
class LatencyPrior:
    """Floor of the latency law used to pick the multiple of two line periods.

    ``offset_us``, ``coeffs``: the calibration's time-map law; ``reflectance_max``: the
    brightest surface expected, relative to the 99 % panel; ``tolerance_us``: how far below
    the floor a measured latency may lie (jitter, readout).
    """

    offset_us: float
    coeffs: tuple
    reflectance_max: float = 1.0
    tolerance_us: float = 4.0

    @classmethod
    def from_calibration(cls, calib, reflectance_max=1.0, tolerance_us=4.0):
        tm = calib.scan.time_map
        return cls(float(tm.latency_offset_us), tuple(float(c) for c in tm.latency_coeffs),
                   float(reflectance_max), float(tolerance_us))

    def floor_us(self, distance2_m2):
        """Latency [µs] of the brightest surface at squared projector distance(s) [m²]."""
        return self.law_us(np.asarray(distance2_m2, np.float64) / self.reflectance_max)

    def law_us(self, inverse_current):
        """Evaluate the time-map law [µs] at ``1 / I`` (array): ``a + Σ c_i (1/I)^(i+1)``."""
        x = np.asarray(inverse_current, np.float64)
        out = np.full(x.shape, self.offset_us)
        power = np.ones_like(x)
        for c in self.coeffs:
            power = power * x
            out = out + c * power
        return out

    @property
    def has_law(self):
        """Tell whether the law depends on light (some coefficient is > 0)."""
        return any(c > 0 for c in self.coeffs)

    def inverse_current(self, latency_us):
        """``1 / I`` at which the law gives ``latency_us`` (array; 0 at or below the offset).

        Bisection on the monotone law (coefficients ≥ 0).
        """
        target = np.asarray(latency_us, np.float64)
        positive = [c for c in self.coeffs if c != 0]
        if len(self.coeffs) == 1 and positive:
            return np.maximum((target - self.offset_us) / self.coeffs[0], 0.0)
        hi = np.ones_like(target)
        for _ in range(60):
            short = self.law_us(hi) < target
            if not short.any():
                break
            hi = np.where(short, hi * 2.0, hi)
        lo = np.zeros_like(target)
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            below = self.law_us(mid) < target
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return np.where(target > self.offset_us, 0.5 * (lo + hi), 0.0)


class LatencyField:
    """Latency estimate of one scan.

    ``pixel_us`` (H, W) float32 [µs]; ``block_us`` (nby, nbx) float64 [µs] (NaN = a block
    without votes, filled from its neighbours in ``pixel_us``); ``ambiguous`` (nby, nbx)
    bool; ``votes`` (nby, nbx) pixels per block; ``inverse_reflectance`` (H, W) float32
    [1/m²] ``1/q`` with ``q = I · d²`` the effective reflectance of each block's surface,
    for the per-pixel distance correction (None without a light-dependent law).

    Both per-pixel maps are the bilinear upsampling (:func:`upsample_blocks`) of the filled
    block grids ``filled_us`` / ``filled_inverse`` (nby, nbx) float64, made on first use:
    the numba decode interpolates each row itself from the grids and never needs them.
    """

    def __init__(self, shape, block_us, ambiguous, votes, block, filled_us,
                 filled_inverse=None, backend=None):
        self.shape = tuple(shape)
        self.block_us = block_us
        self.ambiguous = ambiguous
        self.votes = votes
        self.block = int(block)
        self.filled_us = filled_us
        self.filled_inverse = filled_inverse
        self._backend = backend
        self._pixel_us = None
        self._inverse = None

    def _upsampled(self, grid):
        return upsample_blocks(grid, self.shape, self.block, self._backend)

    @property
    def pixel_us(self):
        """Return the latency per pixel (H, W) float32 [µs] (upsampled on first use)."""
        if self._pixel_us is None:
            self._pixel_us = self._upsampled(self.filled_us)
        return self._pixel_us

    @property
    def inverse_reflectance(self):
        """Return ``1/q`` per pixel (H, W) float32 [1/m²], or None (upsampled on first use)."""
        if self._inverse is None and self.filled_inverse is not None:
            self._inverse = self._upsampled(self.filled_inverse)
        return self._inverse

    @property
    def corrects_distance(self):
        """Tell whether the field carries the per-pixel distance correction (``1/q``)."""
        return self.filled_inverse is not None


def _block_grid(shape, block):
    height, width = shape
    return -(-height // block), -(-width // block)


def block_hough(tmap, geometry, block, nbins=HOUGH_BINS, row_step=1, backend=None):
    """Vote histograms ``(nby·nbx, nbins)`` and block time sums / counts of a time map.

    Every ``row_step``-th column votes (2 halves the cost; all rows vote, because
    consecutive rows see lines of both parities, which the alias test needs).
    """
    nby, nbx = _block_grid(tmap.shape, block)
    hist = np.zeros((nby * nbx, nbins), np.float32)
    tsum = np.zeros(nby * nbx, np.float64)
    tcount = np.zeros(nby * nbx, np.int32)
    if resolve_backend(backend) == 'numba':
        numba_kernels().block_hough(tmap, geometry.phase_even_us, geometry.phase_odd_us,
                                    geometry.scan_start_us, geometry.line_period_us, block,
                                    nbx, int(row_step), hist, tsum, tcount)
        return hist, tsum, tcount
    sub = np.zeros(tmap.shape, bool)
    sub[:, ::row_step] = True
    v, u = np.nonzero(np.isfinite(tmap) & sub)
    t = tmap[v, u].astype(np.float64)
    b = (v // block) * nbx + u // block
    period = 2.0 * geometry.line_period_us
    a0 = np.mod(t - geometry.scan_start_us - geometry.phase_even_us[v, u], period)
    a1 = np.mod(t - geometry.scan_start_us - geometry.phase_odd_us[v, u]
                - geometry.line_period_us, period)
    scale = nbins / period
    for a in (a0, a1):
        i = np.minimum((a * scale).astype(np.int64), nbins - 1)
        hist += np.bincount(b * nbins + i, minlength=hist.size).reshape(hist.shape)
    tsum[:] = np.bincount(b, weights=t, minlength=tsum.size)
    tcount[:] = np.bincount(b, minlength=tcount.size)
    return hist, tsum, tcount


def _smooth_circular(hist):
    n = hist.shape[1]
    padded = np.concatenate([hist[:, -2:], hist, hist[:, :2]], axis=1)
    out = SMOOTHING[2] * hist
    for offset, w in ((1, SMOOTHING[1]), (2, SMOOTHING[0])):
        out += w * (padded[:, 2 - offset:2 - offset + n] + padded[:, 2 + offset:2 + offset + n])
    return out


def _refined_peak(hs, peak):
    """Sub-bin position of ``peak`` (per row) by a parabola through its neighbours."""
    nbins = hs.shape[1]
    rows = np.arange(hs.shape[0])
    y0 = hs[rows, (peak - 1) % nbins]
    y1 = hs[rows, peak]
    y2 = hs[rows, (peak + 1) % nbins]
    den = y0 - 2 * y1 + y2
    with np.errstate(divide='ignore', invalid='ignore'):
        delta = np.where(den < 0, 0.5 * (y0 - y2) / den, 0.0)
    return peak + np.clip(delta, -0.5, 0.5) + 0.5


class BlockModel:
    """Block-centre rays, phases and the decode used by the latency floor rule."""

    def __init__(self, geometry, projector_centre_m, block):
        self.geometry = geometry
        self.block = block
        nby, nbx = _block_grid(geometry.shape, block)
        vc = np.minimum(np.arange(nby) * block + block // 2, geometry.height - 1)
        uc = np.minimum(np.arange(nbx) * block + block // 2, geometry.width - 1)
        self.shape = (nby, nbx)
        grid_v, grid_u = np.meshgrid(vc, uc, indexing='ij')
        self.ray = np.stack([geometry.ray_x[grid_v, grid_u], geometry.ray_y[grid_v, grid_u],
                             np.ones((nby, nbx), np.float32)], axis=-1).astype(np.float64)
        self.phase = np.stack([geometry.phase_even_us[grid_v, grid_u],
                               geometry.phase_odd_us[grid_v, grid_u]]).astype(np.float64)
        self.ray_a = geometry.ray_a[grid_v, grid_u].astype(np.float64)
        self.ray_b = geometry.ray_b[grid_v, grid_u].astype(np.float64)
        self.centre = np.asarray(projector_centre_m, np.float64)
        # per block, flat and contiguous, for the numba kernels (blocks,) float64
        self.flat = {
            'phase_even': np.ascontiguousarray(self.phase[0].ravel()),
            'phase_odd': np.ascontiguousarray(self.phase[1].ravel()),
            'ray_a': np.ascontiguousarray(self.ray_a.ravel()),
            'ray_b': np.ascontiguousarray(self.ray_b.ravel()),
            'ray_x': np.ascontiguousarray(self.ray[..., 0].ravel()),
            'ray_y': np.ascontiguousarray(self.ray[..., 1].ravel()),
        }

    def row_window(self, start, stop):
        """Return the model of block rows ``[start, stop)`` (the arrays sliced, shared)."""
        sub = object.__new__(BlockModel)
        sub.geometry, sub.block, sub.centre = self.geometry, self.block, self.centre
        sub.shape = (int(stop - start), self.shape[1])
        sub.ray = self.ray[start:stop]
        sub.phase = self.phase[:, start:stop]
        sub.ray_a, sub.ray_b = self.ray_a[start:stop], self.ray_b[start:stop]
        nbx = self.shape[1]
        sub.flat = {name: values[start * nbx:stop * nbx] for name, values in self.flat.items()}
        return sub

    def kernel_arguments(self):
        """Block arrays and scan constants in the order the numba block kernels take."""
        g = self.geometry
        f = self.flat
        return (f['phase_even'], f['phase_odd'], f['ray_a'], f['ray_b'], f['ray_x'],
                f['ray_y'], self.centre, float(g.scan_start_us), float(g.line_period_us),
                int(g.lines), float(g.line_centre), float(g.line_focal),
                float(g.coef_alpha), float(g.coef_beta))

    def distance2(self, block_time_us, latency_us):
        """Squared projector distance [m²] of the point a block's mean time decodes to."""
        g = self.geometry
        tc = block_time_us - latency_us
        inv = 1.0 / g.line_period_us
        ke = 2.0 * np.floor((tc - self.phase[0] - g.scan_start_us) * inv * 0.5 + 0.5)
        ko = 2.0 * np.floor(((tc - self.phase[1] - g.scan_start_us) * inv - 1.0) * 0.5
                            + 0.5) + 1.0
        re = np.abs(tc - (g.scan_start_us + ke * g.line_period_us + self.phase[0]))
        ro = np.abs(tc - (g.scan_start_us + ko * g.line_period_us + self.phase[1]))
        k = np.clip(np.where(re <= ro, ke, ko), 0, g.lines - 1)
        b = (k - g.line_centre) / g.line_focal
        with np.errstate(divide='ignore', invalid='ignore'):
            z = (g.coef_alpha + g.coef_beta * b) / (self.ray_a + self.ray_b * b)
        z = np.where(np.isfinite(z) & (z > 0), z, 1.0)
        return self.distance2_at_depth(np.clip(z, 0.05, 50.0))

    def distance2_at_depth(self, depth_m):
        """Squared projector distance [m²] of block-centre points at ``depth_m`` (nby, nbx)."""
        p = self.ray * np.asarray(depth_m, np.float64)[..., None] - self.centre
        return np.sum(p * p, axis=-1)


def unwrap_to_floor(value_mod, distance2_of, prior, period):
    """Smallest ``value_mod + m · period`` (m ≥ 0) at or above the block's latency floor.

    ``distance2_of(latency)``: squared projector distance [m²] per block for a latency.
    """
    latency = np.array(value_mod, np.float64)
    for _ in range(2):       # the floor depends (weakly) on the depth the latency decodes
        floor = prior.floor_us(distance2_of(latency))
        m = np.maximum(np.ceil((floor - prior.tolerance_us - value_mod) / period), 0.0)
        latency = value_mod + m * period
    return latency


def _neighbour_median(values, valid, radius, where=None):
    """Median of ``values`` over the valid cells in a (2r+1)² window (NaN if none).

    Computed only at the cells of ``where`` (all when None); NaN elsewhere.
    """
    nby, nbx = values.shape
    padded = np.full((nby + 2 * radius, nbx + 2 * radius), np.nan)
    padded[radius:radius + nby, radius:radius + nbx] = np.where(valid, values, np.nan)
    out = np.full(values.shape, np.nan)
    iy, ix = np.nonzero(np.ones(values.shape, bool) if where is None else where)
    if not iy.size:
        return out
    d = np.arange(2 * radius + 1)
    gy = iy[:, None, None] + d[None, :, None]
    gx = ix[:, None, None] + d[None, None, :]
    window = np.sort(padded[gy, gx].reshape(iy.size, -1), axis=1)   # NaN sort last
    count = np.count_nonzero(np.isfinite(window), axis=1)
    rows = np.arange(iy.size)
    lo = window[rows, np.maximum((count - 1) // 2, 0)]
    hi = window[rows, np.maximum(count // 2, 0)]
    out[iy, ix] = np.where(count > 0, 0.5 * (lo + hi), np.nan)
    return out


def _fill_missing(values, backend=None):
    """Replace NaN cells by the mean of valid neighbours, growing outwards.

    Each round, every missing cell with a valid 3 × 3 neighbour takes their mean (of the
    round's start); the numba kernel sums them in the same order (bit for bit).
    """
    if resolve_backend(backend) == 'numba':
        out = np.empty(values.shape)
        numba_kernels().fill_missing(np.ascontiguousarray(values, np.float64), out)
        return out
    out = values.copy()
    missing = ~np.isfinite(out)
    if missing.all():
        return np.zeros_like(out)
    for _ in range(max(out.shape)):
        if not missing.any():
            break
        padded = np.pad(np.where(missing, 0.0, out), 1)
        weight = np.pad((~missing).astype(np.float64), 1)
        acc = np.zeros_like(out)
        cnt = np.zeros_like(out)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                acc += padded[dy:dy + out.shape[0], dx:dx + out.shape[1]]
                cnt += weight[dy:dy + out.shape[0], dx:dx + out.shape[1]]
        grow = missing & (cnt > 0)
        out[grow] = acc[grow] / cnt[grow]
        missing = missing & ~grow
    return out


def upsample_blocks(block_values, shape, block, backend=None):
    """Bilinear upsampling of a block grid to ``shape`` (H, W) float32.

    Block centres at ``b·block + (block − 1)/2`` px, the edge cells held beyond them
    (OpenCV's ``INTER_LINEAR`` rule for an integer scale, written out: ``cv2.resize``
    woke its thread pool on every scan — 0.1 to 1.6 ms of the latency stage on these
    2 vCPUs, depending on the host's load — and used the second core).
    """
    values = np.ascontiguousarray(block_values, np.float64)
    out = np.empty(shape, np.float32)
    if resolve_backend(backend) == 'numba':
        numba_kernels().upsample_blocks(values, int(block), out)
        return out
    y0, y1, wy = _upsample_taps(shape[0], block, values.shape[0])
    x0, x1, wx = _upsample_taps(shape[1], block, values.shape[1])
    top = values[y0][:, x0] * (1.0 - wx) + values[y0][:, x1] * wx
    bottom = values[y1][:, x0] * (1.0 - wx) + values[y1][:, x1] * wx
    out[:] = top * (1.0 - wy[:, None]) + bottom * wy[:, None]
    return out


def _upsample_taps(size, block, cells):
    """Per pixel: lower cell, upper cell and the upper's weight (edges held)."""
    f = (np.arange(size) + 0.5) / block - 0.5
    lo = np.floor(f).astype(np.int64)
    w = f - lo
    low, high = lo < 0, lo >= cells - 1
    lo = np.clip(lo, 0, cells - 1)
    w[low | high] = 0.0
    return lo, np.minimum(lo + 1, cells - 1), w


def _peaks(hist, period, alias_ratio, backend=None):
    """Return the main peak, its alias (``+T``) and whether they tie, per block [µs]."""
    if resolve_backend(backend) == 'numba':
        n = hist.shape[0]
        c1, c2, tie = np.empty(n), np.empty(n), np.empty(n, np.bool_)
        numba_kernels().block_peaks(np.ascontiguousarray(hist, np.float32), float(period),
                                    float(alias_ratio), c1, c2, tie)
        return c1, c2, tie
    nbins = hist.shape[1]
    hs = _smooth_circular(hist.astype(np.float64))
    rows = np.arange(hs.shape[0])
    peak = np.argmax(hs, axis=1)
    h1 = hs[rows, peak]
    alias_bins = (peak[:, None] + nbins // 2 + np.arange(-2, 3)[None, :]) % nbins
    ha = hs[rows[:, None], alias_bins]
    j = np.argmax(ha, axis=1)
    apeak = alias_bins[rows, j]
    c1 = _refined_peak(hs, peak) / nbins * period
    c2 = _refined_peak(hs, apeak) / nbins * period
    return c1, c2, ha[rows, j] > alias_ratio * h1


def resolve_blocks(hist, votes, distance2_of, model, prior, period, min_votes=8,
                   alias_ratio=0.7, neighbour_radius=3, time_offset_us=0.0, backend=None,
                   block_time_us=None, distance2_m2=None):
    """Block latencies [µs] (nby, nbx) from vote histograms (NaN = too few votes).

    ``distance2_of(latency)`` → squared projector distance of each block's surface for a
    trial latency (the floor rule); ``neighbour_radius`` > 0 lets ambiguous blocks follow
    their unambiguous neighbours (0: floor rule only). Returns ``(latency, ambiguous)``.
    Instead of ``distance2_of`` (None), ``block_time_us`` (nby, nbx) [µs] gives the mean
    vote time per block (``model.distance2``), or ``distance2_m2`` (nby, nbx) [m²] a fixed
    distance; with either the numba backend resolves all blocks in one kernel (the same
    numbers).
    """
    nby, nbx = model.shape
    if distance2_of is None:
        if distance2_m2 is not None:
            def distance2_of(lat):
                return distance2_m2
        else:
            def distance2_of(lat):
                return model.distance2(block_time_us, lat)
        if resolve_backend(backend) == 'numba':
            return _resolve_blocks_numba(hist, votes, model, prior, min_votes, alias_ratio,
                                         neighbour_radius, time_offset_us, block_time_us,
                                         distance2_m2)
    c1, c2, tie = _peaks(hist, period, alias_ratio, backend)
    c1 = np.mod(c1.reshape(nby, nbx) + time_offset_us, period)
    c2 = np.mod(c2.reshape(nby, nbx) + time_offset_us, period)
    valid = votes >= min_votes
    ambiguous = valid & tie.reshape(nby, nbx)
    l1 = unwrap_to_floor(c1, distance2_of, prior, period)
    latency = np.where(valid, l1, np.nan)
    if ambiguous.any():
        l2 = unwrap_to_floor(c2, distance2_of, prior, period)
        floor_choice = np.minimum(l1, l2)
        choice = floor_choice
        if neighbour_radius > 0:
            # follow the unambiguous neighbours only when they are decisive (< T/4 away)
            ref = _neighbour_median(latency, valid & ~ambiguous, neighbour_radius, ambiguous)
            cands = np.stack([l1, l2, l1 + period, l2 + period])
            dist = np.abs(cands - ref[None])
            best = np.argmin(dist, axis=0)
            pick = np.take_along_axis(cands, best[None], axis=0)[0]
            decisive = np.isfinite(ref) & (np.min(dist, axis=0) < 0.125 * period)
            choice = np.where(decisive, pick, floor_choice)
        latency = np.where(ambiguous, choice, latency)
    return latency, ambiguous


def _resolve_blocks_numba(hist, votes, model, prior, min_votes, alias_ratio,
                          neighbour_radius, time_offset_us, block_time_us, distance2_m2):
    nby, nbx = model.shape
    latency = np.empty(nby * nbx)
    ambiguous = np.empty(nby * nbx, np.bool_)
    fixed = (np.zeros(0) if distance2_m2 is None
             else np.ascontiguousarray(distance2_m2, np.float64).ravel())
    tmean = (np.zeros(nby * nbx) if block_time_us is None
             else np.ascontiguousarray(block_time_us, np.float64).ravel())
    numba_kernels().resolve_blocks(
        np.ascontiguousarray(hist, np.float32),
        np.ascontiguousarray(votes).ravel(), tmean, fixed, *model.kernel_arguments(),
        float(prior.offset_us), np.asarray(prior.coeffs, np.float64),
        float(prior.reflectance_max), float(prior.tolerance_us), int(min_votes),
        float(alias_ratio), int(neighbour_radius), float(time_offset_us), nby, nbx,
        latency, ambiguous)
    return latency.reshape(nby, nbx), ambiguous.reshape(nby, nbx)


def _block_inverse_reflectance(model, prior, tmean, filled, latency, backend):
    """``1/q`` per block (nby, nbx) [1/m²]: ``(1/I) / d²``, NaN where ``latency`` is."""
    if resolve_backend(backend) == 'numba' and len(prior.coeffs) == 1 and prior.coeffs[0]:
        out = np.empty(filled.size)
        numba_kernels().block_inverse_reflectance(
            np.ascontiguousarray(tmean, np.float64).ravel(),
            np.ascontiguousarray(filled, np.float64).ravel(),
            np.ascontiguousarray(latency, np.float64).ravel(), *model.kernel_arguments(),
            float(prior.offset_us), float(prior.coeffs[0]), out)
        return out.reshape(filled.shape)
    d2 = model.distance2(tmean, filled)
    w = prior.inverse_current(filled) / np.maximum(d2, 1e-6)
    return np.where(np.isfinite(latency), w, np.nan)


INVERSE_DEPTH_BIN = 0.05
"""Width [1/m] of the inverse-depth bins of the layer split (5 % of depth at 1 m)."""
INVERSE_DEPTH_BINS = 100
LAYER_STEP = 2
LAYER_MIN_VOTES = 16
"""Pixels a block's second depth layer needs (its depth bins see ``// LAYER_STEP²`` of
them) and its latency votes. 16 for the 20 of sessions 6–18 (session 19, five seeds,
``depth_eval``): more of the 1–2 px twigs get their own latency — branch 1 m 0.562 →
0.517 cm, bright 0.465 → 0.450, twigs' completeness 0.82 → 0.84 / 0.84 → 0.86, the wires
0.000–0.002 better, every lit pixel as good or better; 12 gave the branch at 1 m 0.506 /
0.426 but the branch at 0.5 m 0.245 → 0.260 (doc/measurements.md, "Near rule")."""


LAYER_EXTEND_MIN_PIXELS = 2
"""Sampled pixels (every ``LAYER_STEP``-th: ≈ 8 of the block's) a bin of a block without
a layer of its own needs to take an adjacent layer block's latency (:func:`extend_layers`)."""
LAYER_EXTEND_SEPARATION_BINS = 3
"""That bin lies at least this many bins (0.15 m⁻¹) nearer than the block's dominant one."""


def extend_layers(layer, depth, block, nby, nbx, backend=None):
    """Give blocks next to a layer block that block's layer for their few nearer pixels.

    A 1–2 px twig crossing a block leaves too few pixels there for a second layer of its
    own (``LAYER_MIN_VOTES``), so the block decoded them with the wall's latency, lines
    too late. Where such a block (no layer) has an 8-neighbour with a layer, the nearest
    bin of its own depth histogram that holds ``LAYER_EXTEND_MIN_PIXELS`` sampled pixels,
    lies ``LAYER_EXTEND_SEPARATION_BINS`` nearer than its dominant bin and within
    ``SURFACE_BIN_TOLERANCE`` of a neighbour's layer bin becomes its layer, with the
    latency and reflectance of the neighbour whose bin is nearest (the first in row-major
    order on ties; no chains). Returns ``(LayerField, blocks extended)``.
    """
    nblocks = nby * nbx
    has = ((layer.bin >= 0) & np.isfinite(layer.latency_us)).astype(np.uint8)
    if not has.any():
        return layer, 0
    if resolve_backend(backend) == 'numba':
        out_bin = np.empty(nblocks, np.int32)
        source = np.empty(nblocks, np.int32)
        count = int(numba_kernels().extend_layer_blocks(
            depth, int(block), int(nbx), int(nby), LAYER_STEP, INVERSE_DEPTH_BIN,
            INVERSE_DEPTH_BINS, layer.bin.astype(np.int32), has, LAYER_EXTEND_MIN_PIXELS,
            LAYER_EXTEND_SEPARATION_BINS, SURFACE_BIN_TOLERANCE, out_bin, source))
    else:
        out_bin, source = _extend_layers_numpy(layer.bin, has, depth, block, nby, nbx)
        count = int(np.count_nonzero(out_bin >= 0))
    if not count:
        return layer, 0
    new = out_bin >= 0
    bins = np.where(new, out_bin, layer.bin).astype(np.int32)
    latency = layer.latency_us.copy()
    inverse = layer.inverse_reflectance.copy()
    latency[new] = layer.latency_us[source[new]]
    inverse[new] = layer.inverse_reflectance[source[new]]
    return LayerField(bins, latency, inverse), count


def _extend_layers_numpy(layer_bin, has, depth, block, nby, nbx):
    """:func:`extend_layers`'s blocks and sources, one block at a time (the reference)."""
    out_bin = np.full(nby * nbx, -1, np.int32)
    source = np.full(nby * nbx, -1, np.int32)
    hist = depth_histogram(depth, block, nbx, nby, backend='numpy')
    grid = has.reshape(nby, nbx)
    for by, bx in zip(*np.nonzero(~grid.astype(bool))):
        rows = slice(max(by - 1, 0), min(by + 2, nby))
        cols = slice(max(bx - 1, 0), min(bx + 2, nbx))
        if not grid[rows, cols].any():
            continue
        b = by * nbx + bx
        h = hist[b]
        if not h.any():
            continue
        dominant = int(np.argmax(h))
        ys, xs = np.nonzero(grid[rows, cols])
        neighbours = (ys + rows.start) * nbx + (xs + cols.start)      # row-major order
        for i in range(INVERSE_DEPTH_BINS - 1, dominant + LAYER_EXTEND_SEPARATION_BINS - 1,
                       -1):
            if h[i] < LAYER_EXTEND_MIN_PIXELS:
                continue
            gaps = np.abs(layer_bin[neighbours].astype(np.int64) - i)
            if gaps.min() <= SURFACE_BIN_TOLERANCE:
                out_bin[b] = i
                source[b] = neighbours[int(np.argmin(gaps))]
                break
    return out_bin, source


def depth_histogram(depth, block, nbx, nby, step=LAYER_STEP, backend=None):
    """Per-block histogram (blocks, bins) of inverse depth on every ``step``-th pixel."""
    if resolve_backend(backend) == 'numba':
        hist = np.empty((nby * nbx, INVERSE_DEPTH_BINS), np.int32)    # zeroed by the kernel
        numba_kernels().depth_histogram(depth, block, nbx, step, INVERSE_DEPTH_BIN,
                                        INVERSE_DEPTH_BINS, hist)
        return hist
    hist = np.zeros((nby * nbx, INVERSE_DEPTH_BINS), np.int32)
    sub = np.zeros(depth.shape, bool)
    sub[::step, ::step] = True
    v, u = np.nonzero(sub & np.isfinite(depth) & (depth > 0))
    b = np.minimum((1.0 / depth[v, u] / INVERSE_DEPTH_BIN).astype(np.int64),
                   INVERSE_DEPTH_BINS - 1)
    blk = (v // block) * nbx + u // block
    hist += np.bincount(blk * INVERSE_DEPTH_BINS + b,
                        minlength=hist.size).reshape(hist.shape).astype(np.int32)
    return hist


def second_layer(depth_hist, min_votes, nearer=True, backend=None):
    """Per block the inverse-depth bin of the layer that gets its own latency (-1 = none).

    The dominant bin ±2 is masked; the largest remaining bin (its ±1 neighbours summed)
    with at least ``min_votes`` pixels is the second surface. With ``nearer`` the layer is
    the nearer of the two (the larger inverse depth): the block's own latency is that of
    the surface with the tightest votes — a bright wall even where a dark twig in front of
    it has more pixels — so the thin near object is the one to re-decode.
    """
    if resolve_backend(backend) == 'numba':
        out = np.empty(depth_hist.shape[0], np.int32)
        numba_kernels().second_layer(np.ascontiguousarray(depth_hist, np.int32),
                                     float(min_votes), bool(nearer), out)
        return out
    h = depth_hist.astype(np.float64)
    smooth = h.copy()
    smooth[:, 1:] += h[:, :-1]
    smooth[:, :-1] += h[:, 1:]
    dom = np.argmax(smooth, axis=1)
    n = h.shape[1]
    idx = np.arange(n)[None, :]
    masked = np.where(np.abs(idx - dom[:, None]) <= 2, -1.0, smooth)
    second = np.argmax(masked, axis=1)
    ok = masked[np.arange(h.shape[0]), second] >= min_votes
    if nearer:
        second = np.maximum(second, dom)
    return np.where(ok, second, -1).astype(np.int32)


def estimate_latency_field(tmap, geometry, model, prior, block=16, min_votes=8,
                           alias_ratio=0.7, neighbour_radius=3, time_offset_us=0.0,
                           row_step=1, per_pixel=True, backend=None, votes=None,
                           block_rows=None):
    """Estimate the :class:`LatencyField` of one scan's time map (see the module docstring).

    ``model``: :class:`BlockModel` of the geometry; ``prior``: :class:`LatencyPrior`;
    ``time_offset_us``: added to every latency candidate before the floor rule (used by
    the trigger-less origin search); ``per_pixel``: also return the effective reflectance
    field for the per-pixel distance correction; ``votes``: ``(hist, tsum, tcount)`` of
    :func:`block_hough` when already counted (per packet, ``PartialTimeMap``);
    ``block_rows``: ``(start, stop)``, resolve only those block rows (an early decode's
    field of rows a scan has delivered so far: its grids have ``stop − start`` rows,
    ``shape`` those pixel rows; rows outside do not enter).
    """
    if votes is None:
        votes = block_hough(tmap, geometry, block, row_step=row_step, backend=backend)
    hist, tsum, tcount = votes
    nby, nbx = model.shape
    shape = geometry.shape
    if block_rows is not None:
        start, stop = int(block_rows[0]), int(block_rows[1])
        model = model.row_window(start, stop)
        nby = stop - start
        cells = slice(start * nbx, stop * nbx)
        hist, tsum, tcount = hist[cells], tsum[cells], tcount[cells]
        shape = (min(stop * block, shape[0]) - start * block, shape[1])
    period = 2.0 * geometry.line_period_us
    votes = tcount.reshape(nby, nbx)
    with np.errstate(invalid='ignore', divide='ignore'):
        tmean = np.where(votes > 0, tsum.reshape(nby, nbx) / np.maximum(votes, 1), 0.0)
    latency, ambiguous = resolve_blocks(
        hist, votes, None, model, prior, period,
        min_votes=max(1, min_votes // row_step), alias_ratio=alias_ratio,
        neighbour_radius=neighbour_radius, time_offset_us=time_offset_us, backend=backend,
        block_time_us=tmean)
    filled = _fill_missing(latency, backend)
    filled_inverse = None
    if per_pixel and prior.has_law:
        # 1/q = (1/I) / d²: linear in the latency excess, so it interpolates like the field
        w = _block_inverse_reflectance(model, prior, tmean, filled, latency, backend)
        filled_inverse = _fill_missing(w, backend)
    return LatencyField(shape, latency, ambiguous, votes, block, filled, filled_inverse,
                        backend)


@dataclass
class LayerField:
    """Latency of a second surface per block (the thin object in front of a wall).

    ``bin`` (blocks,) int32 log-depth bin of the layer (-1 = none), ``latency_us`` /
    ``inverse_reflectance`` (blocks,) float64 (NaN = none).
    """

    bin: np.ndarray
    latency_us: np.ndarray
    inverse_reflectance: np.ndarray

    @property
    def count(self):
        return int(np.count_nonzero(np.isfinite(self.latency_us)))


def estimate_layer(tmap, depth, geometry, model, prior, block=16, min_votes=LAYER_MIN_VOTES,
                   nearer=True, backend=None, surfaces=True, extend=True):
    """Latency of each block's second depth layer (:class:`LayerField`).

    ``depth`` (H, W) float32 [m]: the first decode's depth (±1 line). Pixels whose
    inverse-depth bin lies within ±1 of the block's second layer vote in a second Hough;
    that layer's latency is resolved with the floor rule (and its layer neighbours), then,
    with ``surfaces``, per connected layer surface (:func:`resolve_layer_surfaces`); with
    ``extend``, blocks next to a layer block with too few nearer pixels for a layer of
    their own take its layer (:func:`extend_layers`).
    """
    nby, nbx = model.shape
    bin_votes = max(2, min_votes // (LAYER_STEP * LAYER_STEP))
    if resolve_backend(backend) == 'numba':
        # histogram and second layer fused per block (the same bins)
        layer_bin = np.empty(nby * nbx, np.int32)
        numba_kernels().layer_bins(depth, block, nbx, nby, LAYER_STEP, INVERSE_DEPTH_BIN,
                                   INVERSE_DEPTH_BINS, float(bin_votes), bool(nearer),
                                   layer_bin)
    else:
        dh = depth_histogram(depth, block, nbx, nby, backend=backend)
        layer_bin = second_layer(dh, bin_votes, nearer, backend)
    nblocks = nby * nbx
    nan = np.full(nblocks, np.nan)
    if not (layer_bin >= 0).any():
        return LayerField(layer_bin, nan, nan.copy())
    hist, votes = layer_hough(tmap, depth, geometry, block, nbx, layer_bin, backend)
    period = 2.0 * geometry.line_period_us
    z = 1.0 / ((np.maximum(layer_bin, 0) + 0.5) * INVERSE_DEPTH_BIN)
    d2 = model.distance2_at_depth(z.reshape(nby, nbx))
    votes = votes.reshape(nby, nbx)
    latency, _ = resolve_blocks(hist, votes, None, model, prior, period,
                                min_votes=min_votes, alias_ratio=0.7, neighbour_radius=2,
                                backend=backend, distance2_m2=d2)
    if surfaces:
        latency = resolve_layer_surfaces(latency, layer_bin.reshape(nby, nbx), hist, d2,
                                         tmap, depth, geometry, prior, block, backend)
    latency = np.where((layer_bin.reshape(nby, nbx) >= 0), latency, np.nan).ravel()
    inv = np.full(nblocks, np.nan)
    if prior.has_law:
        with np.errstate(invalid='ignore'):
            inv = prior.inverse_current(np.nan_to_num(latency)) / np.maximum(d2.ravel(), 1e-6)
        inv = np.where(np.isfinite(latency), inv, np.nan)
    layer = LayerField(layer_bin, latency, inv)
    if extend:
        layer, _ = extend_layers(layer, depth, block, nby, nbx, backend)
    return layer


def layer_hough(tmap, depth, geometry, block, nbx, layer_bin, backend=None):
    """Vote histograms of the pixels in each block's second layer: ``(hist, votes)``."""
    nbins = HOUGH_BINS
    nblocks = layer_bin.size
    hist = np.zeros((nblocks, nbins), np.float32)
    votes = np.zeros(nblocks, np.int32)
    if resolve_backend(backend) == 'numba':
        numba_kernels().layer_hough(tmap, depth, geometry.phase_even_us,
                                    geometry.phase_odd_us, geometry.scan_start_us,
                                    geometry.line_period_us, block, nbx, layer_bin,
                                    INVERSE_DEPTH_BIN, hist, votes)
        return hist, votes
    v, u = np.nonzero(np.isfinite(tmap) & np.isfinite(depth) & (depth > 0))
    b = (v // block) * nbx + u // block
    zb = (1.0 / depth[v, u] / INVERSE_DEPTH_BIN).astype(np.int64)
    target = layer_bin[b]
    keep = (target >= 0) & (np.abs(zb - target) <= 1)
    v, u, b = v[keep], u[keep], b[keep]
    t = tmap[v, u].astype(np.float64)
    period = 2.0 * geometry.line_period_us
    a0 = np.mod(t - geometry.scan_start_us - geometry.phase_even_us[v, u], period)
    a1 = np.mod(t - geometry.scan_start_us - geometry.phase_odd_us[v, u]
                - geometry.line_period_us, period)
    for a in (a0, a1):
        i = np.minimum((a * nbins / period).astype(np.int64), nbins - 1)
        hist += np.bincount(b * nbins + i, minlength=hist.size).reshape(hist.shape)
    votes[:] = np.bincount(b, minlength=nblocks)
    return hist, votes


SURFACE_BIN_TOLERANCE = 3
"""Inverse-depth bins (0.05 1/m each) two adjacent layer blocks may differ by and still be
one surface (:func:`layer_surfaces`)."""
SURFACE_MIN_BLOCKS = 3
"""Layer blocks a surface needs before :func:`resolve_layer_surfaces` decides it as a whole."""


def layer_surfaces(valid, bins, tolerance=SURFACE_BIN_TOLERANCE, backend=None):
    """Label the connected surfaces of the layer blocks: ``(labels, count)``.

    ``valid`` (nby, nbx) bool, ``bins`` (nby, nbx) int inverse-depth bins; two valid
    8-neighbours are linked when their bins differ by at most ``tolerance``. ``labels``
    (nby, nbx) int32, -1 where not valid; surfaces numbered in row-major order of their
    first block.
    """
    nby, nbx = valid.shape
    labels = np.full((nby, nbx), -1, np.int32)
    if resolve_backend(backend) == 'numba':
        count = numba_kernels().layer_surfaces(np.ascontiguousarray(valid),
                                               np.ascontiguousarray(bins, np.int32),
                                               int(tolerance), labels)
        return labels, int(count)
    count = 0
    for by, bx in zip(*np.nonzero(valid)):
        if labels[by, bx] >= 0:
            continue
        labels[by, bx] = count
        stack = [(by, bx)]
        while stack:
            y, x = stack.pop()
            for yy in range(max(y - 1, 0), min(y + 2, nby)):
                for xx in range(max(x - 1, 0), min(x + 2, nbx)):
                    if (valid[yy, xx] and labels[yy, xx] < 0
                            and abs(int(bins[yy, xx]) - int(bins[y, x])) <= tolerance):
                        labels[yy, xx] = count
                        stack.append((yy, xx))
        count += 1
    return labels, count


def parity_roughness(tmap, depth, geometry, block, layer_bin, hypothesis_us, backend=None):
    """Per block: how much the layer pixels' implied latency jumps between rows.

    For a trial latency ``h`` of its block, a pixel's implied latency is its Hough vote
    nearest ``h`` (modulo ``2T``) minus ``h``. Returns ``(rough, rough_alias, pairs)``
    (blocks,) float64, float64, int64: the sums over vertically adjacent pixel pairs of the
    layer (same block, selected as in :func:`layer_hough`) of ``min(|d_i − d_j|, T)`` under
    ``h`` and under ``h + T``, and the number of pairs. ``hypothesis_us`` (blocks,) float64
    (NaN = skip the block).

    Why it decides what the histogram cannot: near the centre column (phase ``φ ≈ ½``) the
    wrong hypothesis ``L + T`` collects as many votes as ``L``, but it explains a pixel on
    an even line and one on an odd line with latencies ``2(2φ − 1)T`` apart — a
    row-alternating roughness the true latency does not have (adjacent rows see lines of
    alternating parity). Over one block the difference is weak (a few µs against the
    jitter); summed over a whole surface it is decisive.
    """
    nblocks = layer_bin.size
    rough = np.zeros(nblocks)
    rough_alias = np.zeros(nblocks)
    pairs = np.zeros(nblocks, np.int64)
    g = geometry
    if resolve_backend(backend) == 'numba':
        numba_kernels().parity_roughness(
            tmap, depth, g.phase_even_us, g.phase_odd_us, g.scan_start_us,
            g.line_period_us, block, -(-g.width // block), layer_bin,
            np.ascontiguousarray(hypothesis_us, np.float64), INVERSE_DEPTH_BIN, rough,
            rough_alias, pairs)
        return rough, rough_alias, pairs
    height, width = tmap.shape
    nbx = -(-width // block)
    v, u = np.mgrid[0:height, 0:width]
    b = (v // block) * nbx + u // block
    with np.errstate(invalid='ignore', divide='ignore'):
        zb = np.where(depth > 0, np.floor(1.0 / depth.astype(np.float64) / INVERSE_DEPTH_BIN),
                      -10)
    target = layer_bin[b]
    h = np.asarray(hypothesis_us, np.float64)[b]
    selected = ((target >= 0) & (depth > 0) & (np.abs(zb - target) <= 1) & np.isfinite(h)
                & np.isfinite(tmap))
    period = 2.0 * g.line_period_us
    t = tmap.astype(np.float64)
    vote_even = t - g.scan_start_us - g.phase_even_us
    vote_odd = t - g.scan_start_us - g.phase_odd_us - g.line_period_us
    pair = selected[:-1] & selected[1:] & ((v[1:] % block) != 0)
    where = b[1:][pair]
    half = g.line_period_us

    def wrapped(x):                 # into [-T, T), as the kernel computes it
        return x - period * np.floor(x / period) - half

    for shift, out in ((0.0, rough), (half, rough_alias)):
        hh = np.where(selected, h + shift, 0.0)
        de = wrapped(vote_even - hh + half)
        do = wrapped(vote_odd - hh + half)
        d = np.where(np.abs(de) <= np.abs(do), de, do)
        jump = np.minimum(np.abs(d[1:] - d[:-1]), half)[pair]
        out[:] = np.bincount(where, weights=jump, minlength=nblocks)
    pairs[:] = np.bincount(where, minlength=nblocks)
    return rough, rough_alias, pairs


def resolve_layer_surfaces(latency, layer_bin, hist, distance2_m2, tmap, depth, geometry,
                           prior, block, backend=None):
    """Decide the layer latency of each connected layer surface as a whole [µs].

    Thin dark objects (a branch at 1 m) lie near the camera's centre column, where every
    block's ``L`` / ``L + T`` tie is decided by the floor rule alone — for dark bark the
    wrong one (a line too far: the branch at 1 m read 1.27 cm RMSE). Per surface
    (:func:`layer_surfaces`, at least :data:`SURFACE_MIN_BLOCKS` blocks): the summed votes
    give a reference latency; every block takes its candidate (its latency + a multiple of
    ``T``, at or above its floor) nearest the reference; then :func:`parity_roughness`,
    summed over the surface, picks between that alignment and the alignment one ``T`` away
    (the lower value of the two that stays at or above every block's floor).
    ``latency`` (nby, nbx) float64 (NaN = none), ``layer_bin`` (nby, nbx), ``hist``
    (blocks, bins), ``distance2_m2`` (nby, nbx). Returns the new latency (nby, nbx).
    """
    valid = np.isfinite(latency) & (layer_bin >= 0)
    if not valid.any():
        return latency
    labels, count = layer_surfaces(valid, layer_bin, backend=backend)
    flat = labels.ravel()
    inside = flat >= 0
    size = np.bincount(flat[inside], minlength=count)
    decided = size >= SURFACE_MIN_BLOCKS
    if not decided.any():
        return latency
    T = geometry.line_period_us
    period = 2.0 * T
    lab = flat[inside]
    order = np.argsort(lab, kind='stable')
    starts = np.concatenate([[0], np.cumsum(size)[:-1]])
    pooled = np.add.reduceat(hist.reshape(flat.size, -1)[inside][order], starts, axis=0)
    c1, _, _ = _peaks(pooled, period, 1.0, backend)
    d2 = np.bincount(lab, weights=distance2_m2.ravel()[inside], minlength=count) \
        / np.maximum(size, 1)
    ref = unwrap_to_floor(np.mod(c1, period), lambda lat: d2, prior, period)
    floor = (prior.floor_us(distance2_m2) - prior.tolerance_us).ravel()
    lat = latency.ravel()
    member = np.zeros(flat.size, bool)
    member[inside] = decided[lab]
    comp = np.where(member, flat, 0)
    # the candidate nearest the surface's reference, at or above the block's floor
    m = np.maximum(np.ceil((floor - lat) / T), np.round((ref[comp] - lat) / T))
    aligned = np.where(member, lat + m * T, np.nan)
    rough, rough_alias, _ = parity_roughness(tmap, depth, geometry, block,
                                             layer_bin.ravel().astype(np.int32), aligned,
                                             backend)
    sums = np.bincount(comp[member], weights=rough[member], minlength=count)
    sums_alias = np.bincount(comp[member], weights=rough_alias[member], minlength=count)
    lower_ok = np.bincount(comp[member], weights=(aligned - T < floor)[member],
                           minlength=count) == 0
    shift = np.where(sums_alias < sums, np.where(lower_ok, -T, T), 0.0)
    out = np.where(member, aligned + shift[comp], lat)
    return out.reshape(latency.shape)
