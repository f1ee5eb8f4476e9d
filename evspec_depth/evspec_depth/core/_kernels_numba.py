"""numba kernels of the depth pipeline (same algorithms as the numpy paths in the modules).

Each kernel is one pass over events or pixels where the numpy path needs several full-array
temporaries. ``nogil=True`` so that a node can run a scan on a worker thread while its
executor keeps spinning. Float modulo is written as ``x − p·floor(x/p)``: numba's ``%`` on
floats follows Python's sign rules through a slow path (≈ 15 ns per call here). Floors
inside vectorised loops are ``np.floor`` (a float): ``math.floor`` returns an int64, and
AVX2 has no packed double → int64 conversion, so LLVM converted those lanes one by one
(decode ≈ 20 % slower; the values are the same).
Importing this module raises ``ImportError`` without numba; the pipeline then uses numpy
(``core.backend.resolve_backend``).
"""

import math

import numba
import numpy as np

STAT_FIRST, STAT_LAST, STAT_MEAN, STAT_ROBUST_MEAN = 0, 1, 2, 3
GATE_MARGIN_US = 0.05
"""Slack [µs] of the decode's envelope-gate flags: a flag is 0 only where the exact float64
gate (line-start table, which uniform starts match to 1e-6 µs) surely refuses. The decode
runs in float32: its residuals carry ≲ 0.005 µs of rounding at scan times up to 17 ms."""

_jit = numba.njit(cache=True, nogil=True, error_model='numpy')


@_jit
def time_map(t, x, y, p, origin_us, window_us, width, height, statistic, cluster_us,
             out_time, out_count):
    """Per-pixel scan time [µs since ``origin_us``] of the ON events in the window.

    ``out_time`` (H·W) float32 is overwritten (NaN = no ON event), ``out_count`` (H·W)
    uint16 counts the ON events used. Returns ``(used, out_of_bounds, outside_window)``.
    """
    npix = width * height
    out_time[:] = np.nan
    out_count[:] = 0
    acc = np.zeros(npix if statistic >= STAT_MEAN else 0, np.float64)
    used = 0
    oob = 0
    outside = 0
    window = np.int64(math.ceil(window_us))
    for i in range(t.size):
        if p[i] == 0:
            continue
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi >= width or yi >= height:
            oob += 1
            continue
        dt = t[i] - origin_us
        if dt < 0 or dt >= window:
            outside += 1
            continue
        rel = np.float32(dt)
        j = yi * width + xi
        c = out_count[j]
        if statistic == STAT_FIRST:
            if c == 0 or rel < out_time[j]:
                out_time[j] = rel
        elif statistic == STAT_LAST:
            if c == 0 or rel > out_time[j]:
                out_time[j] = rel
        else:
            if c == 0:
                out_time[j] = rel          # the first ON: the robust mean's fallback
                acc[j] = 0.0
            acc[j] += rel
        if c < 65535:
            out_count[j] = c + 1
        used += 1
    if statistic >= STAT_MEAN:
        for j in range(npix):
            if out_count[j] > 1:
                m = acc[j] / out_count[j]
                if statistic == STAT_MEAN:
                    out_time[j] = m
                else:
                    acc[j] = m
        if statistic == STAT_ROBUST_MEAN:
            sums = np.zeros(npix, np.float64)
            counts = np.zeros(npix, np.int32)
            for i in range(t.size):
                if p[i] == 0:
                    continue
                xi = np.int64(x[i])
                yi = np.int64(y[i])
                if xi >= width or yi >= height:
                    continue
                dt = t[i] - origin_us
                if dt < 0 or dt >= window:
                    continue
                j = yi * width + xi
                if out_count[j] > 1 and abs(np.float64(dt) - acc[j]) <= cluster_us:
                    sums[j] += dt
                    counts[j] += 1
            for j in range(npix):
                if out_count[j] > 1 and counts[j] > 0:
                    out_time[j] = sums[j] / counts[j]
    return used, oob, outside


@_jit
def block_hough(tmap, phase_even, phase_odd, scan_start_us, line_period_us, block, nbx,
                row_step, hist, tsum, tcount):
    """Histogram per block of every pixel's two latency candidates modulo two line periods.

    ``tmap``, ``phase_*`` (H, W) float32; every ``row_step``-th column votes (all rows:
    consecutive rows see lines of both parities, which the alias test needs).
    ``hist`` (blocks, nbins) float32, ``tsum`` (blocks) float64, ``tcount`` (blocks) int32
    are overwritten.
    """
    hist[:, :] = 0.0
    tsum[:] = 0.0
    tcount[:] = 0
    block_hough_rows(tmap, phase_even, phase_odd, scan_start_us, line_period_us, block, nbx,
                     row_step, hist, tsum, tcount, 0, tmap.shape[0])


@_jit
def block_hough_rows(tmap, phase_even, phase_odd, scan_start_us, line_period_us, block, nbx,
                     row_step, hist, tsum, tcount, row_from, row_to):
    """Add the :func:`block_hough` votes of rows ``[row_from, row_to)`` (not zeroed)."""
    width = tmap.shape[1]
    nbins = hist.shape[1]
    period = 2.0 * line_period_us
    inv_period = 1.0 / period
    for v in range(row_from, row_to):
        brow = (v // block) * nbx
        for bx in range(nbx):
            # one block's votes of the row: its time sum and count kept in registers
            # (the same additions in the same order as one pixel at a time)
            b = brow + bx
            first = (bx * block + row_step - 1) // row_step * row_step   # a voting column
            s = tsum[b]
            n = tcount[b]
            for u in range(first, min((bx + 1) * block, width), row_step):
                tv = tmap[v, u]
                if not (tv == tv):
                    continue
                _vote(tv, phase_even[v, u], phase_odd[v, u], scan_start_us, line_period_us,
                      inv_period, nbins, hist, b, 1.0)
                s += tv
                n += 1
            tsum[b] = s
            tcount[b] = n


@_jit
def block_peaks(hist, period, alias_ratio, out_c1, out_c2, out_tie):
    """Per block: the main peak of the circularly smoothed votes, its alias, a tie flag.

    Smoothing [0.25, 0.6, 1, 0.6, 0.25]; the alias is the best bin within ±2 of the main
    peak + half the bins (``L + T``); values refined by a parabola, in µs in
    ``[0, period)``; ``out_tie`` when the alias reaches ``alias_ratio`` of the peak.
    """
    nblocks, nbins = hist.shape
    hs = np.empty(nbins)
    pad = np.empty(nbins + 4)
    for b in range(nblocks):
        out_c1[b], out_c2[b], out_tie[b] = _block_peak(hist, b, period, alias_ratio, hs, pad)


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _block_peak(hist, b, period, alias_ratio, hs, pad):
    """:func:`block_peaks` of block ``b`` (scratch ``hs`` (bins,), ``pad`` (bins + 4,))."""
    nbins = hist.shape[1]
    for i in range(nbins):
        pad[i + 2] = hist[b, i]
    pad[0] = hist[b, nbins - 2]
    pad[1] = hist[b, nbins - 1]
    pad[nbins + 2] = hist[b, 0]
    pad[nbins + 3] = hist[b, 1]
    for i in range(nbins):
        hs[i] = (pad[i + 2] + 0.6 * (pad[i + 1] + pad[i + 3])
                 + 0.25 * (pad[i] + pad[i + 4]))
    peak = 0
    for i in range(1, nbins):
        if hs[i] > hs[peak]:
            peak = i
    half = nbins // 2
    best = peak + half - 2
    best = best - nbins if best >= nbins else best
    for d in range(-1, 3):
        j = peak + half + d
        j = j - nbins if j >= nbins else j
        if hs[j] > hs[best]:
            best = j
    c1 = 0.0
    c2 = 0.0
    for which in range(2):
        p = peak if which == 0 else best
        y0 = hs[p - 1 if p > 0 else nbins - 1]
        y1 = hs[p]
        y2 = hs[p + 1 if p < nbins - 1 else 0]
        den = y0 - 2.0 * y1 + y2
        delta = 0.5 * (y0 - y2) / den if den < 0.0 else 0.0
        if delta > 0.5:
            delta = 0.5
        elif delta < -0.5:
            delta = -0.5
        value = (p + delta + 0.5) / nbins * period
        if which == 0:
            c1 = value
        else:
            c2 = value
    return c1, c2, hs[best] > alias_ratio * hs[peak]


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _nearest_pass(tc, phase_even, phase_odd, scan_start_us, line_period_us, inv_period):
    """Return (line as float, residual [µs]) of the pass whose predicted time is nearest.

    Uniform line starts (``scan_start + k·T``). Straight-line arithmetic only: LLVM
    vectorises it; a table gather or a loop over parities here costs ~6–15× more.
    """
    ke = 2.0 * np.floor((tc - phase_even - scan_start_us) * inv_period * 0.5 + 0.5)
    ko = 2.0 * np.floor(((tc - phase_odd - scan_start_us) * inv_period - 1.0) * 0.5
                        + 0.5) + 1.0
    re = tc - (scan_start_us + ke * line_period_us + phase_even)
    ro = tc - (scan_start_us + ko * line_period_us + phase_odd)
    if abs(re) <= abs(ro):
        return ke, re
    return ko, ro


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _depth_of_line(line, ray_a, ray_b, line_centre, inv_focal, alpha, beta):
    """Depth [m] of a (fractional) line at one pixel; float32 when every argument is."""
    b = (line - line_centre) * inv_focal
    return (alpha + beta * b) / (ray_a + ray_b * b)


@_jit
def decode_lines(tmap, latency, inverse_reflectance, law_offset, law_coeff, phase_even,
                 phase_odd, scan_start_us, line_period_us, lines, line_centre, line_focal,
                 alpha, beta, ray_a, ray_b, ray_norm2, ray_dot_centre, centre_norm2,
                 out_line, out_resid, out_depth):
    """Integer projector line of every pixel: the pass whose predicted time is nearest.

    ``latency`` (H, W) float32: the block latency field [µs]. ``inverse_reflectance``
    (H, W) float32 [1/m²] or empty (no per-pixel correction): ``1/q`` of the block's
    surface, ``q`` = relative photocurrent × squared projector distance; then a first
    decode with the block latency gives the pixel's squared projector distance ``d²`` (±1
    line is plenty) and the pixel's latency is the one-term law at ``I = q / d²``:
    ``law_offset + law_coeff · d²/q``. Uniform line starts; straight-line code so that
    LLVM vectorises it (the numpy path covers laws of higher order and per-line offsets).
    ``out_line`` int32 (-1 = none), ``out_resid`` float32 [µs] measured − predicted,
    ``out_depth`` float32 [m] depth of the integer line (NaN = none).
    """
    height, width = tmap.shape
    correct = inverse_reflectance.size > 0
    period = line_period_us
    inv_period = 1.0 / period
    inv_focal = 1.0 / line_focal
    top = lines - 1.0
    if correct:
        for v in range(height):
            for u in range(width):
                tv = np.float64(tmap[v, u])
                pe = np.float64(phase_even[v, u])
                po = np.float64(phase_odd[v, u])
                k, r = _nearest_pass(tv - latency[v, u], pe, po, scan_start_us, period,
                                     inv_period)
                z = _depth_of_line(k, ray_a[v, u], ray_b[v, u], line_centre, inv_focal,
                                   alpha, beta)
                d2 = z * z * ray_norm2[v, u] - 2.0 * z * ray_dot_centre[v, u] + centre_norm2
                lat = law_offset + law_coeff * d2 * inverse_reflectance[v, u]
                k2, r2 = _nearest_pass(tv - lat, pe, po, scan_start_us, period, inv_period)
                if z > 0.0:
                    k = k2
                    r = r2
                zk = _depth_of_line(k, ray_a[v, u], ray_b[v, u], line_centre, inv_focal,
                                    alpha, beta)
                ok = (tv == tv) and k >= 0.0 and k <= top and abs(r) <= period and zk > 0.0
                out_line[v, u] = np.int32(k) if ok else -1
                out_resid[v, u] = r if ok else np.nan
                out_depth[v, u] = zk if ok else np.nan
    else:
        for v in range(height):
            for u in range(width):
                tv = np.float64(tmap[v, u])
                k, r = _nearest_pass(tv - latency[v, u], np.float64(phase_even[v, u]),
                                     np.float64(phase_odd[v, u]), scan_start_us, period,
                                     inv_period)
                zk = _depth_of_line(k, ray_a[v, u], ray_b[v, u], line_centre, inv_focal,
                                    alpha, beta)
                ok = (tv == tv) and k >= 0.0 and k <= top and abs(r) <= period and zk > 0.0
                out_line[v, u] = np.int32(k) if ok else -1
                out_resid[v, u] = r if ok else np.nan
                out_depth[v, u] = zk if ok else np.nan


@_jit
def depth_histogram(depth, block, nbx, step, inv_bin, nbins, hist):
    """Per-block histogram of inverse depth on every ``step``-th row and column.

    Bin ``int((1/z) / inv_bin)`` (clipped to ``nbins − 1``) of the finite depths > 0, as
    the numpy path; ``hist`` (blocks, nbins) int32 is overwritten.
    """
    height, width = depth.shape
    hist[:, :] = 0
    for v in range(0, height, step):
        brow = (v // block) * nbx
        for u in range(0, width, step):
            z = depth[v, u]
            if z > 0.0 and z < np.inf:
                b = int((1.0 / z) / inv_bin)
                if b >= nbins:
                    b = nbins - 1
                hist[brow + u // block, b] += 1


@_jit
def layer_hough(tmap, depth, phase_even, phase_odd, scan_start_us, line_period_us, block,
                nbx, layer_bin, inv_bin, hist, votes):
    """Hough votes (as :func:`block_hough`) of the pixels in each block's second layer.

    Only blocks with ``layer_bin[b] ≥ 0`` are visited; a pixel votes when its inverse-depth
    bin lies within ±1 of the block's layer bin. ``hist`` / ``votes`` are overwritten.
    """
    height, width = tmap.shape
    nbins = hist.shape[1]
    inv_period = 1.0 / (2.0 * line_period_us)
    hist[:, :] = 0.0
    votes[:] = 0
    for b in range(layer_bin.size):
        target = layer_bin[b]
        if target < 0:
            continue
        v0 = (b // nbx) * block
        u0 = (b % nbx) * block
        for v in range(v0, min(v0 + block, height)):
            for u in range(u0, min(u0 + block, width)):
                z = depth[v, u]
                if not (z > 0.0):
                    continue
                zb = int((1.0 / z) / inv_bin)
                if abs(zb - target) > 1:
                    continue
                tv = tmap[v, u]
                f0 = (tv - scan_start_us - phase_even[v, u]) * inv_period
                f1 = (tv - scan_start_us - phase_odd[v, u] - line_period_us) * inv_period
                i0 = int((f0 - np.floor(f0)) * nbins)
                i1 = int((f1 - np.floor(f1)) * nbins)
                hist[b, min(i0, nbins - 1)] += 1.0
                hist[b, min(i1, nbins - 1)] += 1.0
                votes[b] += 1


@_jit
def readout_runs(t, threshold, saturated_run, reset_us, state):
    """``readout.ReadoutMonitor.add`` in one pass over the events (``t`` int64 [µs]).

    ``state`` int64 (7,): last µs (−1: none), its count, the open run, busy µs, longest
    run, saturated runs, 1 once a first µs was seen; updated in place.
    """
    cur, count, run = state[0], state[1], state[2]
    busy_total, longest, saturated, seen = state[3], state[4], state[5], state[6]
    for i in range(t.size):
        ti = t[i]
        if seen and ti < cur - reset_us:
            # time went back: close the last µs and its run, start afresh
            if count >= threshold:
                busy_total += 1
                run += 1
                if run > longest:
                    longest = run
            if run >= saturated_run:
                saturated += 1
            seen = 0
            count = 0
            run = 0
        if not seen:
            cur = ti
            seen = 1
        if ti <= cur:
            count += 1
            continue
        # the µs ``cur`` is complete
        if count >= threshold:
            busy_total += 1
            run += 1
            if run > longest:
                longest = run
            if ti > cur + 1:          # idle µs follow: the run ends
                if run >= saturated_run:
                    saturated += 1
                run = 0
        elif run:
            if run >= saturated_run:
                saturated += 1
            run = 0
        cur = ti
        count = 1
    open_run = run + (1 if count >= threshold else 0)
    if open_run > longest:
        longest = open_run
    state[0], state[1], state[2] = cur, count, run
    state[3], state[4], state[5], state[6] = busy_total, longest, saturated, seen


@_jit
def layer_surfaces(valid, bins, tolerance, labels):
    """``latency_field.layer_surfaces`` (labels (nby, nbx) int32 overwritten); the count."""
    nby, nbx = valid.shape
    stack = np.empty(nby * nbx, np.int64)
    labels[:, :] = -1
    count = 0
    for start in range(nby * nbx):
        y0 = start // nbx
        x0 = start - y0 * nbx
        if not valid[y0, x0] or labels[y0, x0] >= 0:
            continue
        labels[y0, x0] = count
        top = 0
        stack[top] = start
        top += 1
        while top > 0:
            top -= 1
            y = stack[top] // nbx
            x = stack[top] - y * nbx
            for yy in range(max(y - 1, 0), min(y + 2, nby)):
                for xx in range(max(x - 1, 0), min(x + 2, nbx)):
                    if (valid[yy, xx] and labels[yy, xx] < 0
                            and abs(bins[yy, xx] - bins[y, x]) <= tolerance):
                        labels[yy, xx] = count
                        stack[top] = yy * nbx + xx
                        top += 1
        count += 1
    return count


@_jit
def _implied_latency(tv, pe, po, scan_start_us, line_period_us, period, h):
    """Return the pixel's Hough vote nearest ``h`` (modulo ``period``) minus ``h`` [µs]."""
    x = tv - scan_start_us - pe - h + line_period_us
    de = x - period * np.floor(x / period) - line_period_us
    x = tv - scan_start_us - po - line_period_us - h + line_period_us
    do = x - period * np.floor(x / period) - line_period_us
    return de if abs(de) <= abs(do) else do


@_jit
def parity_roughness(tmap, depth, phase_even, phase_odd, scan_start_us, line_period_us,
                     block, nbx, layer_bin, hypothesis, inv_bin, rough, rough_alias, pairs):
    """``latency_field.parity_roughness`` (outputs overwritten).

    Per layer block the row-to-row jumps of the implied latency under ``hypothesis[b]``
    and ``hypothesis[b] + T``.
    """
    height, width = tmap.shape
    period = 2.0 * line_period_us
    rough[:] = 0.0
    rough_alias[:] = 0.0
    pairs[:] = 0
    for b in range(layer_bin.size):
        target = layer_bin[b]
        h = hypothesis[b]
        if target < 0 or h != h:
            continue
        v0 = (b // nbx) * block
        u0 = (b % nbx) * block
        v1 = min(v0 + block, height)
        for u in range(u0, min(u0 + block, width)):
            have = False
            d0 = 0.0
            d1 = 0.0
            for v in range(v0, v1):
                z = depth[v, u]
                tv = tmap[v, u]
                ok = z > 0.0 and tv == tv
                if ok:
                    zb = int((1.0 / np.float64(z)) / inv_bin)
                    ok = abs(zb - target) <= 1
                if not ok:
                    have = False
                    continue
                t = np.float64(tv)
                e0 = _implied_latency(t, phase_even[v, u], phase_odd[v, u], scan_start_us,
                                      line_period_us, period, h)
                e1 = _implied_latency(t, phase_even[v, u], phase_odd[v, u], scan_start_us,
                                      line_period_us, period, h + line_period_us)
                if have:
                    rough[b] += min(abs(e0 - d0), line_period_us)
                    rough_alias[b] += min(abs(e1 - d1), line_period_us)
                    pairs[b] += 1
                have = True
                d0 = e0
                d1 = e1


FLOOR_SCREEN_MARGIN_US = 0.01
"""Slack [µs] of :func:`enforce_latency_floor`'s float32 screen (its rounding is ≲ 0.002
µs at scan times < 2^15 µs): every pixel the exact float64 test could move is screened in."""


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _below_floor(t, k, z, pe, po, line_start, n2, dc, centre_norm2, law_offset,
                 law_coeffs, reflectance_max, tolerance_us):
    """Tell whether line ``k`` fails the numpy path's exact (float64) floor test."""
    pk = np.float64(po if k % 2 else pe)
    implied = t - (line_start[k] + pk)
    d2 = z * z * np.float64(n2) - 2.0 * z * np.float64(dc) + centre_norm2
    return implied < _law_us(d2 / reflectance_max, law_offset, law_coeffs) - tolerance_us


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _floor_line(t, k, z, pe, po, line_start, n2, dc, centre_norm2, law_offset, law_coeffs,
                reflectance_max, tolerance_us, a, b, centre32, inv_focal32, alpha32,
                beta32):
    """Latest line ``≤ k`` that passes :func:`_below_floor` (one with a positive depth).

    ``z`` float32 depth of line ``k`` (NaN: none, no move). Returns ``(line, its float32
    depth, pass(k) − pass(line) [µs])`` — the residual's change (0 when it stays).
    """
    new, zn = k, z
    while new >= 1 and zn > 0 and _below_floor(t, new, np.float64(zn), pe, po, line_start,
                                               n2, dc, centre_norm2, law_offset,
                                               law_coeffs, reflectance_max, tolerance_us):
        zk = _depth_of_line(np.float32(new - 1), a, b, centre32, inv_focal32, alpha32,
                            beta32)
        if not (zk > 0 and zk < np.inf):
            break
        new -= 1
        zn = zk
    shift = ((line_start[k] + np.float64(po if k % 2 else pe))
             - (line_start[new] + np.float64(po if new % 2 else pe)))
    return new, zn, shift


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _floor_screen_row(line_row, depth_row, time_row, even_row, odd_row, norm_row, dot_row, s0,
                      period, cn2, inv_rmax32, off32, c1, c2, c3, limit32, flags):
    """Screen one row for the latency floor (float32) into ``flags`` (W,) uint8; count them.

    Every argument but the rows is float32 (a float64 constant would halve the lanes).
    """
    f32 = np.float32
    one = f32(1.0)
    zero = f32(0.0)
    two = f32(2.0)
    count = 0
    for u in range(line_row.size):
        k = line_row[u]
        z = depth_row[u]
        # the parity select on the integer: on a float compare LLVM keeps the two
        # loads as branches and the loop scalar (5x slower)
        passes = s0 + f32(k) * period + (odd_row[u] if k & 1 else even_row[u])
        implied = time_row[u] - passes
        x = (z * z * norm_row[u] - two * z * dot_row[u] + cn2) * inv_rmax32
        floor = off32 + x * (c1 + x * (c2 + x * c3))
        screened = (f32(k) >= one) & (z > zero) & (implied < floor - limit32)
        flags[u] = np.uint8(screened)
        count += np.int32(screened)
    return count


@_jit
def enforce_latency_floor(tmap, line, resid, depth, phase_even, phase_odd, line_start,
                          scan_start_us, line_period_us, ray_a, ray_b, line_centre,
                          line_focal, alpha, beta, ray_norm2, ray_dot_centre, centre_norm2,
                          law_offset, law_coeffs, reflectance_max, tolerance_us, gate,
                          flags, screened_flags, screened_rows):
    """:func:`.lines.enforce_latency_floor` in place; returns how many pixels moved.

    Per row a branch-free float32 screen (uniform line starts ``scan_start_us + k ·
    line_period_us``, which the fast decode requires; the law by Horner's rule: at most
    three coefficients, the caller's numpy path takes more) flags every pixel within
    ``FLOOR_SCREEN_MARGIN_US`` of the floor; the flagged ones take the exact float64 test
    of the numpy path and move a line earlier while they fail it (depth of the new line
    in float32, as :func:`decode_lines_split`). ``gate`` (H, W) uint8 (size 0: none):
    set to 1 where a pixel moved. ``flags`` (W,) uint8 scratch. ``screened_flags`` (H, W)
    uint8 and ``screened_rows`` (H,) int32 (size 0: none): this screen, made already by
    the decode (``floor_flags`` of :func:`decode_lines_split`), used instead.
    """
    presorted = screened_flags.size > 0
    height, width = line.shape
    f32 = np.float32
    centre32 = f32(line_centre)
    inv_focal32 = f32(1.0 / line_focal)
    alpha32 = f32(alpha)
    beta32 = f32(beta)
    s0 = f32(scan_start_us)
    period = f32(line_period_us)
    c = np.zeros(3)
    for i in range(min(law_coeffs.size, 3)):
        c[i] = law_coeffs[i]
    c1, c2, c3 = f32(c[0]), f32(c[1]), f32(c[2])
    off32 = f32(law_offset)
    inv_rmax32 = f32(1.0 / reflectance_max)
    limit32 = f32(tolerance_us - FLOOR_SCREEN_MARGIN_US)
    cn2 = f32(centre_norm2)
    gated = gate.size > 0
    moved = 0
    for v in range(height):
        if presorted:
            count = screened_rows[v]
            row_flags = screened_flags[v]
        else:
            count = _floor_screen_row(line[v], depth[v], tmap[v], phase_even[v],
                                      phase_odd[v], ray_norm2[v], ray_dot_centre[v], s0,
                                      period, cn2, inv_rmax32, off32, c1, c2, c3, limit32,
                                      flags)
            row_flags = flags
        for u in range(width if count else 0):
            if row_flags[u] == 0:
                continue
            k = line[v, u]
            new, zn, shift = _floor_line(
                np.float64(tmap[v, u]), k, depth[v, u], phase_even[v, u], phase_odd[v, u],
                line_start, ray_norm2[v, u], ray_dot_centre[v, u], centre_norm2,
                law_offset, law_coeffs, reflectance_max, tolerance_us, ray_a[v, u],
                ray_b[v, u], centre32, inv_focal32, alpha32, beta32)
            if new == k:
                continue
            resid[v, u] = f32(np.float64(resid[v, u]) + shift)
            line[v, u] = new
            depth[v, u] = zn
            if gated:
                gate[v, u] = 1
            moved += 1
    return moved


@_jit
def redecode_layer(tmap, depth, line, resid, block, nbx, layer_bin, layer_latency,
                   layer_inverse_q, inv_bin, law_offset, law_coeffs, phase_even, phase_odd,
                   line_start, uniform, scan_start_us, line_period_us, line_centre,
                   line_focal, alpha, beta, ray_a, ray_b, ray_norm2, ray_dot_centre,
                   centre_norm2, floor, reflectance_max, tolerance_us, layer_pixels):
    """Decode again, with the layer's latency, the pixels of each block's second layer.

    Updates ``line``, ``resid`` and ``depth`` in place; returns how many pixels changed
    line. The layer latency is corrected per pixel for distance like :func:`decode_lines`.
    With ``floor`` each redecoded pixel then takes the latency floor of
    :func:`enforce_latency_floor` (``reflectance_max``, ``tolerance_us``).
    ``layer_pixels`` (H, W) uint8 (size 0: not kept): set to 1 at every pixel decoded
    again (the envelope's near rule is for them).
    """
    mark = layer_pixels.size > 0
    height, width = tmap.shape
    ncoef = law_coeffs.size
    lines = line_start.size
    inv_period = 1.0 / line_period_us
    inv_focal = 1.0 / line_focal
    centre32, inv_focal32 = np.float32(line_centre), np.float32(inv_focal)
    alpha32, beta32 = np.float32(alpha), np.float32(beta)
    changed = 0
    for b in range(layer_bin.size):
        target = layer_bin[b]
        base = layer_latency[b]
        if target < 0 or not (base == base):
            continue
        iq = layer_inverse_q[b]
        v0 = (b // nbx) * block
        u0 = (b % nbx) * block
        for v in range(v0, min(v0 + block, height)):
            for u in range(u0, min(u0 + block, width)):
                z = depth[v, u]
                if not (z > 0.0):
                    continue
                if abs(int((1.0 / z) / inv_bin) - target) > 1:
                    continue
                lat = base
                if iq == iq and ncoef > 0:
                    x = (z * z * ray_norm2[v, u] - 2.0 * z * ray_dot_centre[v, u]
                         + centre_norm2) * iq
                    lat = law_offset
                    power = 1.0
                    for i in range(ncoef):
                        power *= x
                        lat += law_coeffs[i] * power
                k, r = _nearest_pass(np.float64(tmap[v, u]) - lat, phase_even[v, u],
                                     phase_odd[v, u], scan_start_us, line_period_us,
                                     inv_period)
                if k < 0 or k >= lines:
                    continue
                if not uniform:
                    r = r + (scan_start_us + k * line_period_us) - line_start[int(k)]
                if abs(r) > line_period_us:
                    continue
                ki = int(k)
                zz = _depth_of_line(k, ray_a[v, u], ray_b[v, u], line_centre, inv_focal,
                                    alpha, beta)
                zs = np.float32(zz) if zz > 0.0 else np.float32(np.nan)
                if floor:
                    ki, zs, shift = _floor_line(
                        np.float64(tmap[v, u]), ki, zs, phase_even[v, u], phase_odd[v, u],
                        line_start, ray_norm2[v, u], ray_dot_centre[v, u], centre_norm2,
                        law_offset, law_coeffs, reflectance_max, tolerance_us, ray_a[v, u],
                        ray_b[v, u], centre32, inv_focal32, alpha32, beta32)
                    r += shift
                if ki != line[v, u]:
                    changed += 1
                line[v, u] = ki
                resid[v, u] = r
                depth[v, u] = zs
                if mark:
                    layer_pixels[v, u] = 1
    return changed


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _line_fit_at(n, s1, s2, sk, sjk, i):
    """Value at ``i`` of the least-squares line through the window's integer moments.

    ``n`` points, ``s1 = Σ j``, ``s2 = Σ j²``, ``sk = Σ k``, ``sjk = Σ j·k`` (int64, or
    float64 holding the integers exactly: rows and lines are small integers); the slope
    ``(n·Σjk − Σj·Σk) / (n·Σj² − (Σj)²)`` (0 when the window has one row) — the textbook
    centred fit in one pass over the window instead of two, the same value up to rounding.
    """
    den = n * s2 - s1 * s1
    slope = np.float64(n * sjk - s1 * sk) / np.float64(den) if den > 0 else 0.0
    inv_n = 1.0 / np.float64(n)
    return np.float64(sk) * inv_n + slope * (np.float64(i) - np.float64(s1) * inv_n)


@_jit
def _fit_run(col, weight, n, half, s1, sk, out):
    """Windowed least-squares line fit over a run of ``n`` rows.

    A full symmetric window of unit weights needs no slope: the line's value at the centre
    is the window mean (the linear term cancels) — most pixels, from two prefix sums. Clipped
    windows (run ends) and windows with rejected pixels (weights 0/1) fit a line through
    their integer moments (:func:`_line_fit_at`).
    """
    s1[0] = 0.0
    sk[0] = 0.0
    for i in range(n):
        s1[i + 1] = s1[i] + weight[i]
        sk[i + 1] = sk[i] + weight[i] * col[i]
    full = 2 * half + 1
    inv_full = 1.0 / full
    for i in range(n):
        lo = i - half
        hi = i + half + 1
        if lo >= 0 and hi <= n and s1[hi] - s1[lo] == full:
            out[i] = (sk[hi] - sk[lo]) * inv_full
            continue
        if lo < 0:
            lo = 0
        if hi > n:
            hi = n
        c = 0
        m1 = 0
        m2 = 0
        mk = 0
        mjk = 0
        for j in range(lo, hi):
            if weight[j] != 0.0:
                k = np.int64(col[j])
                c += 1
                m1 += j
                m2 += j * j
                mk += k
                mjk += j * k
        if c < 3:
            out[i] = np.nan
            continue
        out[i] = _line_fit_at(c, m1, m2, mk, mjk, i)


@_jit
def refine_columns(line, half, jump, reject, out):
    """Sub-line estimate of every pixel from a robust local fit along its column.

    ``line`` (H, W) int32 integer lines (-1 = none). Runs = consecutive rows of a column
    whose lines differ by at most ``jump``; inside a run a windowed (``±half`` rows) linear
    fit, then a refit without the pixels more than ``reject`` lines off. ``out`` (H, W)
    float32: the fitted line (NaN where the run or the window is too short). Columns are
    processed in tiles of 16 (one cache line of int32), transposed into local buffers.
    """
    height, width = line.shape
    tile = 16
    col = np.empty(height, np.float64)
    weight = np.empty(height, np.float64)
    fit = np.empty(height, np.float64)
    s1 = np.empty(height + 1)
    sk = np.empty(height + 1)
    raws = np.empty((tile, height), np.int32)
    outs = np.empty((tile, height), np.float32)
    for u0 in range(0, width, tile):
        nu = min(tile, width - u0)
        for v in range(height):
            for j in range(nu):
                raws[j, v] = line[v, u0 + j]
        for j in range(nu):
            raw = raws[j]
            o = outs[j]
            v = 0
            while v < height:
                if raw[v] < 0:
                    o[v] = np.nan
                    v += 1
                    continue
                v0 = v
                v += 1
                while v < height and raw[v] >= 0 and abs(raw[v] - raw[v - 1]) <= jump:
                    v += 1
                n = v - v0
                if n < 3:
                    for i in range(v0, v):
                        o[i] = np.nan
                    continue
                for i in range(n):
                    col[i] = raw[v0 + i]
                    weight[i] = 1.0
                _fit_run(col, weight, n, half, s1, sk, fit)
                changed = False
                for i in range(n):
                    f = fit[i]
                    if f == f and abs(col[i] - f) > reject:
                        weight[i] = 0.0
                        changed = True
                if changed:
                    _fit_run(col, weight, n, half, s1, sk, fit)
                for i in range(n):
                    o[v0 + i] = fit[i]
        for v in range(height):
            for j in range(nu):
                out[v, u0 + j] = outs[j, v]


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _close(a, b, jump):
    d = a - b
    return np.uint8((a >= 0) & (d <= jump) & (d >= -jump))


@_jit
def support_count(line, jump, out):
    """Count the 8-neighbours whose integer line is within ``jump`` of the pixel's."""
    height, width = line.shape
    for v in range(height):
        edge_row = v == 0 or v == height - 1
        for u in range(width):
            k = line[v, u]
            if edge_row or u == 0 or u == width - 1:
                c = 0
                for dv in range(-1, 2):
                    for du in range(-1, 2):
                        vv = v + dv
                        uu = u + du
                        if (dv or du) and 0 <= vv < height and 0 <= uu < width:
                            c += _close(line[vv, uu], k, jump)
                out[v, u] = c if k >= 0 else 0
                continue
            c = (_close(line[v - 1, u - 1], k, jump) + _close(line[v - 1, u], k, jump)
                 + _close(line[v - 1, u + 1], k, jump) + _close(line[v, u - 1], k, jump)
                 + _close(line[v, u + 1], k, jump) + _close(line[v + 1, u - 1], k, jump)
                 + _close(line[v + 1, u], k, jump) + _close(line[v + 1, u + 1], k, jump))
            out[v, u] = c if k >= 0 else 0


@_jit
def surface_support_rows(src_line, src_depth, dst_line, dst_depth, row_slope, tolerance,
                         min_support, row_from, row_to, in_place):
    """Drop pixels with fewer than ``min_support`` 8-neighbours on their own surface.

    Over rows ``[row_from, row_to)``. A neighbour ``dv`` rows below counts when its line
    is within ``tolerance`` of ``ℓ + dv · row_slope`` (the line it would show at the
    pixel's depth, to first order; ``row_slope`` (H, W) float32 [lines per row], the
    column step is < 0.03 lines and left out), every pixel tested on the unfiltered
    lines. ``src_*`` (H, W) float32 [lines, m], NaN = none; ``dst_*``: where the rows go —
    the same arrays (``in_place``: only the dropped pixels are written; then
    ``row_from`` must be 0, a row is written once the row below it is read) or others
    (the rows are copied, the dropped pixels NaN). Three unfiltered rows of lines ride in
    a local ring, ``inf`` for none and in the pads (a missing neighbour is infinitely
    far: with one neighbour needed the nearest of the eight decides — min and compare,
    vectorised). Returns the pixels dropped. Numpy twin:
    :func:`..lines.surface_support_filter`.
    """
    height, width = src_line.shape
    inf32 = np.float32(np.inf)
    nan32 = np.float32(np.nan)
    tol = np.float32(tolerance)
    ring = np.full((3, width + 2), inf32)
    weak_row = np.empty(width, np.bool_)
    for dv in (-1, 0):
        j = row_from + dv
        if 0 <= j < height:
            slot = ring[j % 3]
            for u in range(width):
                k = src_line[j, u]
                slot[u + 1] = k if k == k else inf32
    rejected = 0
    for v in range(row_from, row_to):
        above = ring[(v + 2) % 3]
        here = ring[v % 3]
        below = ring[(v + 1) % 3]
        if v + 1 < height:
            next_row = src_line[v + 1]
            for u in range(width):
                k = next_row[u]
                below[u + 1] = k if k == k else inf32
        else:
            below[:] = inf32
        slope = row_slope[v]
        row_rejected = 0
        if min_support == 1:
            for u in range(width):
                k = here[u + 1]
                up = k - slope[u]
                down = k + slope[u]
                nearest = min(abs(above[u] - up), abs(above[u + 1] - up),
                              abs(above[u + 2] - up), abs(here[u] - k), abs(here[u + 2] - k),
                              abs(below[u] - down), abs(below[u + 1] - down),
                              abs(below[u + 2] - down))
                weak = (k < inf32) & ~(nearest <= tol)
                weak_row[u] = weak
                row_rejected += np.int32(weak)
        else:
            for u in range(width):
                k = here[u + 1]
                up = k - slope[u]
                down = k + slope[u]
                n = (np.int32(abs(above[u] - up) <= tol)
                     + np.int32(abs(above[u + 1] - up) <= tol)
                     + np.int32(abs(above[u + 2] - up) <= tol)
                     + np.int32(abs(here[u] - k) <= tol) + np.int32(abs(here[u + 2] - k) <= tol)
                     + np.int32(abs(below[u] - down) <= tol)
                     + np.int32(abs(below[u + 1] - down) <= tol)
                     + np.int32(abs(below[u + 2] - down) <= tol))
                weak = (k < inf32) & (n < min_support)
                weak_row[u] = weak
                row_rejected += np.int32(weak)
        if not in_place:
            for u in range(width):
                dst_line[v, u] = src_line[v, u]
                dst_depth[v, u] = src_depth[v, u]
        for u in range(width if row_rejected else 0):     # rare: scalar
            if weak_row[u]:
                dst_line[v, u] = nan32
                dst_depth[v, u] = nan32
        rejected += row_rejected
    return rejected


@_jit
def lateral_refine(line, depth, half, tolerance, analytic, line_centre, line_focal, alpha,
                   beta, ray_a, ray_b, ray_x, ray_y, plane_normal, plane_offset, steps,
                   min_depth, max_depth, row_from, row_to):
    """Mean of each pixel's line and its row neighbours' on its surface; depth again.

    Over rows ``[row_from, row_to)``. The neighbours within ``half`` columns whose line is
    within ``tolerance`` of the pixel's ``ℓ``: ``ℓ + Σ (ℓ_j − ℓ) / (n + 1)`` in float32,
    the differences summed from the leftmost column to the rightmost; the depth of the
    mean as the finish triangulates (float32 when analytic). ``line`` / ``depth`` (H, W)
    float32, NaN = none, changed in place (each row reads only its own lines, before the
    pass). The row buffers are local: LLVM vectorises the loops only over arrays it knows
    apart. Returns the pixels whose new depth leaves ``[min_depth, max_depth]``
    (dropped). Numpy twin: :func:`..lines.lateral_refine`.
    """
    width = line.shape[1]
    nan32 = np.float32(np.nan)
    zero32 = np.float32(0.0)
    one32 = np.float32(1.0)
    tol = np.float32(tolerance)
    inv_focal = 1.0 / line_focal
    lines_max = plane_offset.size - 1
    centre32 = np.float32(line_centre)
    inv_focal32 = np.float32(inv_focal)
    alpha32 = np.float32(alpha)
    beta32 = np.float32(beta)
    min_d32 = _float32_at_least(min_depth)
    max_d32 = _float32_at_most(max_depth)
    padded = np.full(width + 2 * half, nan32)
    total = np.empty(width, np.float32)
    count = np.empty(width, np.float32)
    mean = np.empty(width, np.float32)
    centre = padded[half:half + width]
    dropped = 0
    for v in range(row_from, row_to):
        row = line[v]
        for u in range(width):
            k = row[u]
            centre[u] = k
            total[u] = zero32
            count[u] = one32 if k == k else zero32
        for du in range(-half, half + 1):
            if du == 0:
                continue
            # a view per offset: indices from 0 up, so no negative-index wraparound
            # select blocks the vector loop
            side = padded[half + du:half + du + width]
            for u in range(width):
                d = side[u] - centre[u]
                near = abs(d) <= tol
                total[u] += d if near else zero32
                count[u] += one32 if near else zero32
        for u in range(width):
            mean[u] = centre[u] + total[u] / count[u]
        row_dropped = 0
        if analytic:
            depth_row = depth[v]
            ray_a_row = ray_a[v]
            ray_b_row = ray_b[v]
            for u in range(width):
                ln = mean[u]
                has = ln == ln
                z = _depth_of_line(ln, ray_a_row[u], ray_b_row[u], centre32, inv_focal32,
                                   alpha32, beta32)
                keep = has & (z >= min_d32) & (z <= max_d32)
                row_dropped += np.int32(has & ~keep)
                row[u] = ln if keep else nan32
                depth_row[u] = z if keep else nan32
        else:
            for u in range(width):
                ln = mean[u]
                if not ln == ln:
                    continue
                z = _triangulate_line(np.float64(ln), v, u, False, line_centre, inv_focal,
                                      alpha, beta, ray_a, ray_b, ray_x, ray_y,
                                      plane_normal, plane_offset, steps, lines_max)
                keep = z >= min_depth and z <= max_depth
                row_dropped += 0 if keep else 1
                line[v, u] = ln if keep else nan32
                depth[v, u] = np.float32(z) if keep else nan32
        dropped += row_dropped
    return dropped


@_jit
def finalize(line_int, fit, support, min_support, analytic, line_centre, line_focal, alpha,
             beta, ray_a, ray_b, ray_x, ray_y, plane_normal, plane_offset, steps,
             min_depth, max_depth, out_line, out_depth):
    """Choose each pixel's line (fit, else integer), drop unsupported pixels, triangulate.

    ``fit`` (H, W) float32 or empty (no refinement); ``support`` (H, W) uint8 from
    :func:`support_count` or empty; ``min_support``: neighbours a pixel needs. Returns the
    number of pixels dropped by the support filter. ``out_line`` / ``out_depth`` (H, W)
    float32, NaN = none. (Counting the support inside this loop stops LLVM from
    vectorising the triangulation: 3× slower than the two passes.)
    """
    height, width = line_int.shape
    use_fit = fit.size > 0
    use_support = support.size > 0 and min_support > 0
    lines_max = plane_offset.size - 1
    inv_focal = 1.0 / line_focal
    dropped = 0
    for v in range(height):
        for u in range(width):
            k = line_int[v, u]
            ln = np.float64(k)
            if use_fit:
                f = fit[v, u]
                if f == f:
                    ln = f
            keep = k >= 0
            if use_support and keep and support[v, u] < min_support:
                keep = False
                dropped += 1
            # as the fused kernel (float32 when analytic): bit for bit the same depths
            _write_depth(ln, keep, v, u, analytic, line_centre, inv_focal, alpha, beta,
                         ray_a, ray_b, ray_x, ray_y, plane_normal, plane_offset, steps,
                         lines_max, min_depth, max_depth, out_line, out_depth)
    return dropped


# --- fast path of the depth-speed work: first-time map, counted decode, fused finish -------

@_jit
def time_map_first(t, x, y, p, origin_us, window_us, width, height, out_time):
    """Earliest ON event time per pixel [µs since ``origin_us``]; no per-pixel counts.

    ``out_time`` (H·W) float32 is overwritten (NaN = no ON event). One branch-light pass:
    a pixel's slot is written when it is NaN or later than the event (``not cur <= rel``).
    Returns ``(used, out_of_bounds, outside_window, pixels_with_events)``.
    """
    out_time[:] = np.nan
    return time_map_first_add(t, x, y, p, origin_us, window_us, width, height, out_time)


@_jit
def time_map_first_add(t, x, y, p, origin_us, window_us, width, height, out_time):
    """:func:`time_map_first` into an existing map (NaN = none yet): the per-packet update.

    Events may come in any number of chunks, in any order: a slot keeps its earliest time.
    Returns the counts of these events ``(used, out_of_bounds, outside_window, new
    pixels)``.
    """
    used = 0
    oob = 0
    outside = 0
    pixels = 0
    window = np.uint64(math.ceil(window_us))
    w = np.uint64(width)
    h = np.uint64(height)
    for i in range(t.size):
        if p[i] == 0:
            continue
        xi = np.uint64(x[i])
        yi = np.uint64(y[i])
        if xi >= w or yi >= h:
            oob += 1
            continue
        dt = t[i] - origin_us
        if np.uint64(dt) >= window:        # negative dt wraps to a huge unsigned value
            outside += 1
            continue
        rel = np.float32(dt)
        j = yi * w + xi
        cur = out_time[j]
        if not cur <= rel:
            if cur != cur:
                pixels += 1
            out_time[j] = rel
        used += 1
    return used, oob, outside, pixels


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _pass_line32(tc, phase_even, phase_odd, scan_start_us, line_period_us, inv_period):
    """Nearest pass as :func:`_nearest_pass` in float32, branch free: (line, residual [µs]).

    Every argument is float32 and so is every constant: a float64 literal would promote
    the lanes and halve the vector width.
    """
    half = np.float32(0.5)
    one = np.float32(1.0)
    two = np.float32(2.0)
    ke = two * np.floor((tc - phase_even - scan_start_us) * inv_period * half + half)
    ko = two * np.floor(((tc - phase_odd - scan_start_us) * inv_period - one) * half
                        + half) + one
    re = tc - (scan_start_us + ke * line_period_us + phase_even)
    ro = tc - (scan_start_us + ko * line_period_us + phase_odd)
    even = abs(re) <= abs(ro)
    return (ke if even else ko), (re if even else ro)


@_jit
def decode_lines_split(tmap, latency, inverse_reflectance, law_offset, law_coeff,
                       phase_even, phase_odd, scan_start_us, line_period_us, lines,
                       line_centre, line_focal, alpha, beta, ray_a, ray_b, ray_norm2,
                       ray_dot_centre, centre_norm2, pixel_latency, out_line, out_resid,
                       out_depth, line_start, gate_offset, cos_min, out_gate, floor_law,
                       floor_flags, floor_rows, latency_rows, inverse_rows, block,
                       row_fields, row_mask):
    """:func:`decode_lines` in two vectorisable float32 loops per row.

    ``row_mask`` (H,) uint8 (size 0: every row): decode only the rows at 1; the others'
    outputs are left as they are. Each row's outputs depend only on its own time-map row,
    its field rows and the tables, so rows decoded in separate calls (the early decode
    while a scan arrives, ``PartialTimeMap``) equal one whole call.

    The arithmetic of :func:`decode_lines` in float32 (twice the AVX2 lanes of float64:
    the decode takes half the time). The inputs are float32 maps and times below 2^24 µs
    of µs resolution; the residuals carry ≲ 0.005 µs of rounding, far below the timing
    jitter (≥ 0.5 µs), and lines equal the float64 decode's except at exact ties.

    Loop 1 writes each pixel's latency (block latency corrected for the pixel's distance
    when ``inverse_reflectance`` is not empty) into the row scratch ``pixel_latency``
    (W,) float32; loop 2 decodes with it. In one loop the per-pixel correction reads 9
    arrays and writes 3, more runtime alias checks than LLVM vectorises (2.6× slower).

    ``out_gate`` (H, W) uint8 (size 0: skipped): 0 where the envelope's latency-law gate
    surely refuses to move the pixel one line down (the first test of
    :func:`envelope_lines`, with ``gate_offset`` = the law offset; from this pass's
    residual, conservative by ``GATE_MARGIN_US``), 1 where it may pass — the envelope
    then skips the zeros unread.

    ``floor_flags`` (H, W) uint8 (size 0: skipped; only with ``out_gate``): the latency
    floor's screen of :func:`enforce_latency_floor` on this pass's lines and depths — the
    same float32 arithmetic on the same values, while the row is in cache — with its
    count per row in ``floor_rows`` (H,) int32; ``floor_law`` (6,): ``(offset, c1, c2,
    c3, 1 / reflectance_max, tolerance − FLOOR_SCREEN_MARGIN_US)``. The floor then skips
    its own screen.

    ``latency_rows`` / ``inverse_rows`` (nby, W) float64 (size 0: use the full maps): the
    block grids upsampled along x (:func:`upsample_rows_x`); each row of the field is then
    interpolated here into ``row_fields`` (2, W) float32 with the arithmetic of
    :func:`upsample_blocks`, so the (H, W) maps ``latency`` / ``inverse_reflectance`` are
    neither written nor read (they may be empty).
    """
    height, width = tmap.shape
    f32 = np.float32
    from_rows = latency_rows.size > 0
    correct = inverse_reflectance.size > 0 or inverse_rows.size > 0
    nby = latency_rows.shape[0]
    screen = floor_flags.size > 0 and out_gate.size > 0
    law = np.zeros(6, np.float32)
    for i in range(min(floor_law.size, 6) if screen else 0):
        law[i] = floor_law[i]
    f_off, f_c1, f_c2, f_c3, f_rmax, f_limit = law[0], law[1], law[2], law[3], law[4], law[5]
    period = f32(line_period_us)
    inv_period = f32(1.0 / line_period_us)
    inv_focal = f32(1.0 / line_focal)
    s0 = f32(scan_start_us)
    centre = f32(line_centre)
    al = f32(alpha)
    be = f32(beta)
    c2 = f32(centre_norm2)
    off = f32(law_offset)
    coeff = f32(law_coeff)
    g_off = f32(gate_offset)
    c_min = f32(cos_min)
    margin = f32(GATE_MARGIN_US)
    zero = f32(0.0)
    one = f32(1.0)
    two = f32(2.0)
    top = f32(lines - 1.0)
    nan = f32(np.nan)
    masked = row_mask.size > 0
    for v in range(height):
        if masked and row_mask[v] == 0:
            continue
        if from_rows:
            y0, y1, wy = _upsample_tap(v, block, nby)
            lat_row = row_fields[0]
            _blend_rows(latency_rows[y0], latency_rows[y1], wy, lat_row)
            inv_row = row_fields[1]
            if correct:
                _blend_rows(inverse_rows[y0], inverse_rows[y1], wy, inv_row)
        else:
            lat_row = latency[v]
            inv_row = inverse_reflectance[v] if correct else latency[v]
        if correct:
            for u in range(width):
                k, r = _pass_line32(tmap[v, u] - lat_row[u], phase_even[v, u],
                                    phase_odd[v, u], s0, period, inv_period)
                z = _depth_of_line(k, ray_a[v, u], ray_b[v, u], centre, inv_focal, al, be)
                d2 = z * z * ray_norm2[v, u] - two * z * ray_dot_centre[v, u] + c2
                lat = off + coeff * d2 * inv_row[u]
                pixel_latency[u] = lat if z > zero else lat_row[u]
        else:
            for u in range(width):
                pixel_latency[u] = lat_row[u]
        if out_gate.size == 0:
            for u in range(width):
                tv = tmap[v, u]
                k, r = _pass_line32(tv - pixel_latency[u], phase_even[v, u],
                                    phase_odd[v, u], s0, period, inv_period)
                zk = _depth_of_line(k, ray_a[v, u], ray_b[v, u], centre, inv_focal, al, be)
                ok = (tv == tv) and k >= zero and k <= top and abs(r) <= period and zk > zero
                out_line[v, u] = np.int32(k) if ok else -1
                out_resid[v, u] = r if ok else nan
                out_depth[v, u] = zk if ok else nan
            continue
        for u in range(width):
            tv = tmap[v, u]
            lat = pixel_latency[u]
            pe = phase_even[v, u]
            po = phase_odd[v, u]
            k, r = _pass_line32(tv - lat, pe, po, s0, period, inv_period)
            zk = _depth_of_line(k, ray_a[v, u], ray_b[v, u], centre, inv_focal, al, be)
            ok = (tv == tv) and k >= zero and k <= top and abs(r) <= period and zk > zero
            out_line[v, u] = np.int32(k) if ok else -1
            out_resid[v, u] = r if ok else nan
            out_depth[v, u] = zk if ok else nan
            # the envelope's gate from this pass, conservative by GATE_MARGIN_US
            # (uniform line starts: the table differs from start + k·T by ≤ 1e-6 µs)
            en = r + lat - g_off
            odd = k - two * np.floor(k * f32(0.5)) > f32(0.5)
            ep = en + period + ((po - pe) if odd else (pe - po))
            out_gate[v, u] = 1 if (ok and k >= one and en > -margin
                                   and ep * c_min <= en + margin) else 0
        if screen:
            # the floor's screen (enforce_latency_floor) on the pixels just written
            floor_rows[v] = _floor_screen_row(
                out_line[v], out_depth[v], tmap[v], phase_even[v], phase_odd[v],
                ray_norm2[v], ray_dot_centre[v], s0, period, c2, f_rmax, f_off, f_c1, f_c2,
                f_c3, f_limit, floor_flags[v])


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _triangulate_line(ln, v, u, analytic, line_centre, inv_focal, alpha, beta, ray_a, ray_b,
                      ray_x, ray_y, plane_normal, plane_offset, steps, lines_max):
    """Depth [m] of fractional line ``ln`` at pixel (v, u) (-1 when outside the table)."""
    if analytic:
        f32 = np.float32
        return np.float64(_depth_of_line(f32(ln), ray_a[v, u], ray_b[v, u], f32(line_centre),
                                         f32(inv_focal), f32(alpha), f32(beta)))
    pos = ln * steps
    if not (pos >= 0.0 and pos <= lines_max):
        return -1.0
    i0 = int(pos)
    if i0 >= lines_max:
        i0 = lines_max - 1
    w = pos - i0
    nx = plane_normal[i0, 0] * (1 - w) + plane_normal[i0 + 1, 0] * w
    ny = plane_normal[i0, 1] * (1 - w) + plane_normal[i0 + 1, 1] * w
    nz = plane_normal[i0, 2] * (1 - w) + plane_normal[i0 + 1, 2] * w
    d = plane_offset[i0] * (1 - w) + plane_offset[i0 + 1] * w
    return d / (nx * ray_x[v, u] + ny * ray_y[v, u] + nz)


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _write_depth(ln, keep, v, u, analytic, line_centre, inv_focal, alpha, beta, ray_a,
                 ray_b, ray_x, ray_y, plane_normal, plane_offset, steps, lines_max,
                 min_depth, max_depth, out_line, out_depth):
    """Write pixel (v, u)'s line ``ln`` and its depth, or NaN unless kept and in range.

    The scalar paths' last step (the staged finish, the refits around off pixels).
    Returns whether the pixel was kept.
    """
    z = _triangulate_line(ln, v, u, analytic, line_centre, inv_focal, alpha, beta, ray_a,
                          ray_b, ray_x, ray_y, plane_normal, plane_offset, steps, lines_max)
    keep = keep and z >= min_depth and z <= max_depth
    out_line[v, u] = ln if keep else np.nan
    out_depth[v, u] = z if keep else np.nan
    return keep


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _pair_close(a, b, jump):
    """1 when both integer lines are decoded (≥ 0) and within ``jump``, else 0 (int32).

    ``jump`` float32: the difference is taken in float32 (exact for lines below 2^24),
    sixteen AVX-512 lanes where numba's int32 − int32 is an int64 (eight).
    """
    d = np.float32(a) - np.float32(b)
    return np.int32((a >= 0) & (b >= 0) & (d <= jump) & (d >= -jump))


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _row_moments(line, off_mask, j, u, s):
    """Row ``j``'s terms of a column window's fit moments (0 when it is an off pixel).

    ``(w, w·r, w·r², w·k, w·r·k)`` with ``r = j − s`` (rows from the run start), ``k`` the
    integer line, ``w`` 1 or 0 — int64, so sums in any order are exact.
    """
    w = np.int64(1 - off_mask[j, u])
    r = np.int64(j - s)
    k = np.int64(line[j, u])
    return w, w * r, w * r * r, w * k, w * r * k


CLIPPED_CHUNK = 64
"""Columns a refine row's scalar loop over clipped windows skips at once when none of
them has one (the full-window loop flags them)."""

CLIPPED_DENSE_DIVISOR = 8
"""A refine row with more than ``width / CLIPPED_DENSE_DIVISOR`` clipped windows fits them
in vector loops over the whole row (:func:`_clipped_fits_dense`); fewer, one by one."""


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _clipped_fits_dense(line, run_start, v, half, below, fit_row, acc_k, acc_jk, rows_down,
                        rows_up, alive):
    """Fit every clipped window of row ``v`` into ``fit_row`` (NaN there on entry).

    The scalar path's numbers in straight loops over the row (no branch per pixel):
    the window's rows below ``v`` while the pixel's run goes on (``≤ below``) and above it
    down to the run's start (``≥ v − half``) are summed as they are read, float64 holding
    every integer exactly (lines and rows < 2^20, sums < 2^53), and :func:`_line_fit_at`
    fits those exact integers (as float64: the same operations, the same fit). Pixels
    already fitted (full windows), undecoded ones and windows of fewer than 3 rows keep
    ``fit_row``. ``acc_*``, ``rows_*``, ``alive``: (W,) float64 scratch.
    """
    width = line.shape[1]
    fv = np.float64(v)
    starts = run_start[v]
    for u in range(width):
        k = np.float64(max(line[v, u], 0))
        acc_k[u] = k
        acc_jk[u] = fv * k
        rows_down[u] = 0.0
        rows_up[u] = 0.0
        alive[u] = 1.0
    for d in range(1, min(half, below - v) + 1):
        j = v + d
        fj = np.float64(j)
        starts_j = run_start[j]
        lines_j = line[j]
        for u in range(width):
            inside = alive[u] * (1.0 if starts_j[u] == starts[u] else 0.0)
            alive[u] = inside
            k = np.float64(max(lines_j[u], 0)) * inside
            acc_k[u] += k
            acc_jk[u] += fj * k
            rows_down[u] += inside
    for d in range(1, min(half, v) + 1):
        j = v - d
        fj = np.float64(j)
        lines_j = line[j]
        for u in range(width):
            inside = 1.0 if j >= starts[u] else 0.0     # runs are contiguous
            k = np.float64(max(lines_j[u], 0)) * inside
            acc_k[u] += k
            acc_jk[u] += fj * k
            rows_up[u] += inside
    for u in range(width):
        f = fit_row[u]
        s = np.float64(starts[u])
        n = 1.0 + rows_up[u] + rows_down[u]
        a = fv - rows_up[u] - s           # the window's rows, run-relative
        b = fv + rows_down[u] - s
        s1 = (a + b) * n * 0.5
        s2 = (b * (b + 1.0) * (2.0 * b + 1.0) - (a - 1.0) * a * (2.0 * a - 1.0)) / 6.0
        sk = acc_k[u]
        fit = _line_fit_at(n, s1, s2, sk, acc_jk[u] - s * sk, fv - s)
        need = (line[v, u] >= 0) & (f != f) & (n >= 3.0)
        fit_row[u] = fit if need else f


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _refit_off_pixel(i, flagged, line, off_mask, run_start, support, half, min_support,
                     analytic, line_centre, inv_focal, alpha, beta, ray_a, ray_b, ray_x,
                     ray_y, plane_normal, plane_offset, steps, lines_max, min_depth,
                     max_depth, columns, out_line, out_depth):
    """Refit, without the off pixels, the pixels whose window holds off pixel ``i``.

    The column code's second fit (windows without an off pixel keep their first fit):
    the rows of the pixel's column whose window reaches it, with the window's integer
    moments slid down the column (one row in, one out: exact, any order). A pixel's refit
    depends only on its run and the off flags, so each is done once: per column, where
    the last refit stopped (``columns`` (W, 8) int64: the next row, its run, the window
    moments ``c, m1, m2, mk, mjk`` and the window's last row slid there; row −1 = none).
    Flags come in row order, so a column's refit ranges in one run only grow downwards:
    the next flag resumes the slide (the same integers) and never revisits a row.
    Reads the lines, runs, support counts and off flags of rows ``≤ v0 + 2·half + 1``.
    Returns the change in valid pixels.
    """
    height = line.shape[0]
    v0 = flagged[i, 0]
    u = flagged[i, 1]
    s = run_start[v0, u]
    e = v0
    while e + 1 < min(v0 + half + 1, height) and run_start[e + 1, u] == s:
        e += 1
    first = max(v0 - half, s)
    if columns[u, 1] == s and first <= columns[u, 0] <= e + 1:
        first = columns[u, 0]
        c, m1, m2, mk, mjk, hi = (columns[u, 2], columns[u, 3], columns[u, 4],
                                  columns[u, 5], columns[u, 6], columns[u, 7])
    else:
        lo = max(first - half, s)
        hi = first
        while hi + 1 < min(first + half + 1, height) and run_start[hi + 1, u] == s:
            hi += 1
        c = m1 = m2 = mk = mjk = 0
        for j in range(lo, hi + 1):
            dc, d1, d2, dk, djk = _row_moments(line, off_mask, j, u, s)
            c, m1, m2, mk, mjk = c + dc, m1 + d1, m2 + d2, mk + dk, mjk + djk
    valid = 0
    for v in range(first, e + 1):
        k = line[v, u]
        f = _line_fit_at(c, m1, m2, mk, mjk, v - s) if c >= 3 else np.nan
        ln = np.float64(np.float32(f)) if f == f else np.float64(k)
        was = out_depth[v, u] == out_depth[v, u]
        keep = _write_depth(ln, not (min_support > 0 and support[v, u] < min_support),
                            v, u, analytic, line_centre, inv_focal, alpha, beta, ray_a,
                            ray_b, ray_x, ray_y, plane_normal, plane_offset, steps,
                            lines_max, min_depth, max_depth, out_line, out_depth)  # k >= 0
        valid += (1 if keep else 0) - (1 if was else 0)
        # slide to v + 1: row v − half leaves (once inside the run), row v + 1 + half
        # enters while the run reaches it
        if v - half >= s:
            dc, d1, d2, dk, djk = _row_moments(line, off_mask, v - half, u, s)
            c, m1, m2, mk, mjk = c - dc, m1 - d1, m2 - d2, mk - dk, mjk - djk
        j = v + 1 + half
        if hi == j - 1 and j < height and run_start[j, u] == s:
            hi = j
            dc, d1, d2, dk, djk = _row_moments(line, off_mask, j, u, s)
            c, m1, m2, mk, mjk = c + dc, m1 + d1, m2 + d2, mk + dk, mjk + djk
    columns[u, 0] = e + 1
    columns[u, 1] = s
    columns[u, 2], columns[u, 3], columns[u, 4] = c, m1, m2
    columns[u, 5], columns[u, 6], columns[u, 7] = mk, mjk, hi
    return valid


REFIT_COLUMNS = 8
""":func:`_refit_off_pixel`'s per-column state (the ``columns`` scratch's second axis)."""


@_jit
def refine_finish(line, refine, half, jump, reject, min_support, analytic, line_centre,
                  line_focal, alpha, beta, ray_a, ray_b, ray_x, ray_y, plane_normal,
                  plane_offset, steps, min_depth, max_depth, run_start, window_sum,
                  off_mask, flagged, fit_row, support_row, out_line, out_depth, support):
    """Sub-line fit, support filter and triangulation in one row-major pass.

    The same results as :func:`refine_columns` → :func:`support_count` → :func:`finalize`.
    Rows are read top to bottom; row ``v`` is finished once row ``v + half`` is read. Per
    column a running sum of the integer lines over the last ``2·half + 1`` rows gives the
    fit of every full window (all rows in the pixel's run: the window mean, no slope);
    clipped windows (run ends) fit a line through the window's integer moments (Σ k and
    Σ j·k summed over its rows, the row sums in closed form: exact, so the same fit as the
    column code) — one by one, or in a row with more than ``width / CLIPPED_DENSE_DIVISOR``
    of them all at once (:func:`_clipped_fits_dense`). Pixels more than ``reject`` off their
    fit are listed in ``flagged``; once the rows around one are read, every pixel whose
    window holds it is fitted again without them (the column code's second fit; windows
    without one keep their first fit, as there) — rare: isolated off-by-one decodes. Each
    row is done in short straight loops that LLVM vectorises.

    Scratch (reused across scans): ``run_start`` (H, W) int32, ``window_sum`` (W,) int32,
    ``off_mask`` (H, W) uint8 (zero on entry and on return), ``flagged`` (H·W, 2) int32,
    ``fit_row`` (W,) float64, ``support_row`` (W,) int32, ``support`` (H, W) uint8 (the
    rows' support counts, read back by the refit instead of counting again). Outputs
    ``out_line`` / ``out_depth`` (H, W)
    float32, NaN = none. Returns ``(rejected by support, valid pixels, off pixels,
    decoded pixels)`` (decoded: ``line ≥ 0``, counted in the last loop over each row).
    """
    width = line.shape[1]
    lag = half if refine else 0
    return refine_finish_rows(
        line, refine, half, jump, reject, min_support, analytic, line_centre, line_focal,
        alpha, beta, ray_a, ray_b, ray_x, ray_y, plane_normal, plane_offset, steps,
        min_depth, max_depth, run_start, window_sum, off_mask, flagged, fit_row,
        support_row, out_line, out_depth, support, 0, line.shape[0] + lag,
        np.zeros(REFINE_STATE_SIZE, np.int64), np.zeros((3, 2, width + 2), np.int32),
        np.empty(width, np.int32), np.empty((width, REFIT_COLUMNS), np.int64))


REFINE_STATE_SIZE = 5
""":func:`refine_finish_rows`'s counters carried between calls: rejected, valid, decoded
pixels, listed off pixels and those refitted so far."""


@_jit
def refine_finish_rows(line, refine, half, jump, reject, min_support, analytic,
                       line_centre, line_focal, alpha, beta, ray_a, ray_b, ray_x, ray_y,
                       plane_normal, plane_offset, steps, min_depth, max_depth, run_start,
                       window_sum, off_mask, flagged, fit_row, support_row, out_line,
                       out_depth, support, row_from, row_to, state, pairs, run_row,
                       refit_columns):
    """:func:`refine_finish`'s row loop from step ``row_from`` to ``row_to``, resumable.

    The loop's steps ``r`` run over ``[0, H + lag)`` (``lag = half`` with ``refine``,
    else 0); step ``r`` reads the lines of rows ``≤ r`` (``≤ r + 1`` when ``lag`` is 0) and
    finishes row ``r − lag``. Calls over consecutive step ranges give exactly one whole
    call's results, provided the rows read do not change in between: everything the loop
    carries from step to step is in the scratch (``window_sum``, ``run_start``,
    ``off_mask`` / ``flagged``, ``support``), in ``state`` (``REFINE_STATE_SIZE`` int64:
    the counters) and in ``pairs`` (3, 2, W + 2) int32 / ``run_row`` (W,) int32 /
    ``refit_columns`` (W, ``REFIT_COLUMNS``) int64. The first call (``row_from`` 0)
    resets them. Each off pixel's refit (:func:`_refit_off_pixel`) runs as soon as every
    row it reads is read and flagged — at step ``v0 + 3·half + 1`` —, so after step ``r``
    rows ``≤ r − 4·half − 1`` are final (rows ``≤ r − lag`` without the fit, which flags
    nothing); the call that reaches ``H + lag`` refits around the rest and clears
    ``off_mask``. Returns the counters so far, as :func:`refine_finish`.
    """
    height, width = line.shape
    full = 2 * half + 1
    inv_full = 1.0 / full
    inv_focal = 1.0 / line_focal
    lines_max = plane_offset.size - 1
    use_support = min_support > 0
    jump32 = np.float32(jump)
    pair_right = np.zeros(width + 2, np.int32)
    # a row's pixels whose window is clipped (run ends), listed chunk by chunk: most
    # chunks of a smooth surface have none and are skipped after one vector OR (the
    # flags are derivable — a decoded pixel whose fit is NaN — but OR-ing that test
    # instead of the stored flags measured 3–8 % slower)
    clipped = np.zeros(width, np.uint8)
    pair_down = pairs[0]
    pair_down_right = pairs[1]
    pair_down_left = pairs[2]
    if row_from == 0:
        pairs[:] = 0
        window_sum[:] = 0
        state[:] = 0
        refit_columns[:, 0] = -1
        refit_columns[:, 1] = -1
    rejected = state[0]
    valid = state[1]
    decoded = state[2]
    nflag = state[3]
    nref = state[4]
    lag = half if refine else 0
    # a dense row's clipped windows, all at once: Σ k, Σ j·k over the window's rows, the
    # rows below / above the pixel in it, and whether the run still goes on downwards
    span = width if refine else 0
    acc_k = np.empty(span)
    acc_jk = np.empty(span)
    rows_down = np.empty(span)
    rows_up = np.empty(span)
    alive = np.empty(span)
    line_row = np.empty(width, np.float32)
    centre32 = np.float32(line_centre)
    inv_focal32 = np.float32(inv_focal)
    alpha32 = np.float32(alpha)
    beta32 = np.float32(beta)
    min_d32 = _float32_at_least(min_depth)     # z32 >= min_d32 ⇔ z32 >= min_depth
    max_d32 = _float32_at_most(max_depth)
    for r in range(row_from, min(row_to, height + lag)):
        if r < height:
            # the runs' starts in a local row, then stored: read and written in one (H, W)
            # array, LLVM cannot rule out the rows overlapping and keeps the loop scalar
            if r == 0:
                for u in range(width):
                    run_row[u] = 0
            else:
                for u in range(width):
                    k = line[r, u]
                    kp = line[r - 1, u]
                    d = np.float32(k) - np.float32(kp)     # (as _pair_close)
                    same = (k >= 0) & (kp >= 0) & (d <= jump32) & (d >= -jump32)
                    run_row[u] = run_row[u] if same else r
            for u in range(width):
                run_start[r, u] = run_row[u]
            if refine:
                if r >= full:
                    for u in range(width):
                        window_sum[u] += max(line[r, u], 0) - max(line[r - full, u], 0)
                else:
                    for u in range(width):
                        window_sum[u] += max(line[r, u], 0)
        v = r - lag
        if v < 0:
            continue
        # 1. the fit of full windows (vectorised), NaN elsewhere; the others are listed
        if refine:
            below = min(v + half, height - 1)
            bottom_ok = v + half < height
            todo = 0
            for u in range(width):
                s = run_start[v, u]
                has = line[v, u] >= 0
                is_full = has & (s <= v - half) & bottom_ok & (run_start[below, u] == s)
                fit_row[u] = window_sum[u] * inv_full if is_full else np.nan
                need = has & ~is_full
                clipped[u] = np.uint8(need)
                todo += np.int32(need)
            # 2. clipped windows (run ends): a row with many (the canopy's short runs) fits
            # them all in straight vector loops, the others one by one
            if todo * CLIPPED_DENSE_DIVISOR > width:
                _clipped_fits_dense(line, run_start, v, half, below, fit_row, acc_k, acc_jk,
                                    rows_down, rows_up, alive)
                todo = 0
            for c0 in range(0, width if todo else 0, CLIPPED_CHUNK):
                c1 = min(c0 + CLIPPED_CHUNK, width)
                any_clipped = np.uint8(0)
                for u in range(c0, c1):
                    any_clipped |= clipped[u]
                for u in range(c0, c1 if any_clipped else c0):
                    if clipped[u] == 0:
                        continue
                    s = run_start[v, u]
                    lo = max(v - half, s)
                    if run_start[below, u] == s:
                        hi = below              # runs are contiguous: every row between too
                    else:
                        hi = v
                        while hi + 1 <= below and run_start[hi + 1, u] == s:
                            hi += 1
                    n = hi - lo + 1
                    if n < 3:
                        continue
                    # run-relative rows, as the column code (bit for bit the same fit): the
                    # window's Σ k and Σ j·k summed (≤ 2·half + 1 rows), the row sums in
                    # closed form
                    sk = np.int64(0)
                    sjk = np.int64(0)
                    for j in range(lo, hi + 1):
                        k = np.int64(line[j, u])
                        sk += k
                        sjk += np.int64(j) * k
                    a = np.int64(lo - s)
                    b = np.int64(hi - s)
                    nn = np.int64(n)
                    m1 = (a + b) * nn // 2
                    m2 = (b * (b + 1) * (2 * b + 1) - (a - 1) * a * (2 * a - 1)) // 6
                    mjk = sjk - np.int64(s) * sk
                    fit_row[u] = _line_fit_at(nn, m1, m2, sk, mjk, v - s)
            # 3. pixels far off their fit: their neighbours are refitted without them below
            todo = 0
            for u in range(width):
                k = line[v, u]
                todo += np.int32((k >= 0) & (abs(k - fit_row[u]) > reject))
            for u in range(width if todo else 0):
                k = line[v, u]
                if k < 0 or not abs(k - fit_row[u]) > reject:
                    continue
                off_mask[v, u] = 1
                flagged[nflag, 0] = v
                flagged[nflag, 1] = u
                nflag += 1
        # 4. support: 8-neighbours within jump. The relation is symmetric between two
        # decoded pixels, so each pair is tested once: per row the right, down,
        # down-right and down-left pairs (index u + 1 = pixel u, the pads stay 0); the
        # row above's down pairs are this row's up pairs. Only decoded pixels use it.
        if use_support:
            down, down_above = pair_down[v & 1], pair_down[1 - (v & 1)]
            right_down, right_down_above = pair_down_right[v & 1], pair_down_right[1 - (v & 1)]
            left_down, left_down_above = pair_down_left[v & 1], pair_down_left[1 - (v & 1)]
            row = line[v]
            for u in range(width - 1):
                pair_right[u + 1] = _pair_close(row[u], row[u + 1], jump32)
            pair_right[width] = 0
            if v + 1 < height:
                row_below = line[v + 1]
                for u in range(width):
                    down[u + 1] = _pair_close(row[u], row_below[u], jump32)
                for u in range(width - 1):
                    right_down[u + 1] = _pair_close(row[u], row_below[u + 1], jump32)
                for u in range(1, width):
                    left_down[u + 1] = _pair_close(row[u], row_below[u - 1], jump32)
                right_down[width] = 0
                left_down[1] = 0
            else:
                down[:] = 0
                right_down[:] = 0
                left_down[:] = 0
            for u in range(width):
                support_row[u] = (pair_right[u] + pair_right[u + 1] + down_above[u + 1]
                                  + down[u + 1] + right_down_above[u] + right_down[u + 1]
                                  + left_down_above[u + 2] + left_down[u + 1])
        # 5. line choice (float32), support filter, triangulation (vectorised when
        # analytic, in float32 as :func:`_triangulate_line`)
        if refine:
            for u in range(width):
                f = fit_row[u]
                line_row[u] = np.float32(f) if f == f else np.float32(line[v, u])
        else:
            for u in range(width):
                line_row[u] = np.float32(line[v, u])
        if not use_support:
            for u in range(width):
                support_row[u] = 8
        for u in range(width):
            support[v, u] = support_row[u]
        row_rejected = 0
        row_valid = 0
        row_decoded = 0
        if analytic:
            for u in range(width):
                k = line[v, u]
                ln = line_row[u]
                weak = support_row[u] < min_support
                has = k >= 0
                z = _depth_of_line(ln, ray_a[v, u], ray_b[v, u], centre32, inv_focal32,
                                   alpha32, beta32)
                keep = has & (~weak) & (z >= min_d32) & (z <= max_d32)
                row_rejected += np.int32(has & weak)
                row_valid += np.int32(keep)
                row_decoded += np.int32(has)
                out_line[v, u] = ln if keep else np.nan
                out_depth[v, u] = z if keep else np.nan
        else:
            for u in range(width):
                k = line[v, u]
                ln = np.float64(line_row[u])
                weak = support_row[u] < min_support
                has = k >= 0
                z = _triangulate_line(ln, v, u, False, line_centre, inv_focal, alpha,
                                      beta, ray_a, ray_b, ray_x, ray_y, plane_normal,
                                      plane_offset, steps, lines_max) if has else -1.0
                keep = has & (~weak) & (z >= min_depth) & (z <= max_depth)
                row_rejected += np.int32(has & weak)
                row_valid += np.int32(keep)
                row_decoded += np.int32(has)
                out_line[v, u] = ln if keep else np.nan
                out_depth[v, u] = z if keep else np.nan
        rejected += row_rejected
        valid += row_valid
        decoded += row_decoded
        # 6. refits whose rows are all read and flagged: off pixel rows ≤ r − 3·half − 1
        # (a refit reads rows ≤ v0 + 2·half + 1, flagged by step v0 + 3·half + 1), so
        # rows ≤ r − 4·half − 1 are final
        while nref < nflag and flagged[nref, 0] + 3 * half + 1 <= r:
            valid += _refit_off_pixel(nref, flagged, line, off_mask, run_start, support,
                                      half, min_support, analytic, line_centre, inv_focal,
                                      alpha, beta, ray_a, ray_b, ray_x, ray_y, plane_normal,
                                      plane_offset, steps, lines_max, min_depth, max_depth,
                                      refit_columns, out_line, out_depth)
            nref += 1
    state[0] = rejected
    state[1] = valid
    state[2] = decoded
    state[3] = nflag
    state[4] = nref
    if row_to < height + lag:
        return rejected, valid, nflag, decoded
    # the refits not done yet
    while nref < nflag:
        valid += _refit_off_pixel(nref, flagged, line, off_mask, run_start, support, half,
                                  min_support, analytic, line_centre, inv_focal, alpha,
                                  beta, ray_a, ray_b, ray_x, ray_y, plane_normal,
                                  plane_offset, steps, lines_max, min_depth, max_depth,
                                  refit_columns, out_line, out_depth)
        nref += 1
    for i in range(nflag):
        off_mask[flagged[i, 0], flagged[i, 1]] = 0
    state[1] = valid
    state[4] = nref
    return rejected, valid, nflag, decoded


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _line_at_depth(z, ray_a, ray_b, line_centre, line_focal, alpha, beta):
    return line_centre + line_focal * (alpha - z * ray_a) / (z * ray_b - beta)


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _kth_smallest(values, n, k):
    """Return the ``k``-th smallest (0-based) of ``values[:n]`` (finite), reordered in place.

    Quickselect without data-dependent branches in the partition (Lomuto with an
    unconditional swap and a conditional increment; median-of-3 pivot; the pivot's equal
    run split off when the rank falls there): the value ``np.sort(values[:n])[k]`` without
    sorting or allocating. About twice as fast as a Hoare partition on the envelope's
    windows, whose compares are unpredictable.
    """
    lo = 0
    hi = n - 1
    while hi > lo:
        x = values[lo]
        y = values[(lo + hi) >> 1]
        z = values[hi]
        pivot = max(min(x, y), min(max(x, y), z))
        i = lo
        for j in range(lo, hi + 1):         # values[lo:i] < pivot <= values[i:j + 1]
            t = values[j]
            values[j] = values[i]
            values[i] = t
            i += t < pivot
        if k < i:
            hi = i - 1
            continue
        e = i
        for j in range(i, hi + 1):          # values[i:e] == pivot < values[e:j + 1]
            t = values[j]
            values[j] = values[e]
            values[e] = t
            e += t == pivot
        if k < e:
            return pivot
        lo = e
    return values[k]


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _same_surface(zi, zj, rel_tol):
    """Return the envelope's same-surface test of depths ``zi``, ``zj`` [m] (finite)."""
    return zj > 0 and not abs(zi / zj - 1.0) >= rel_tol


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _same_surface_end(zi, rel_tol, guess, end):
    """Return the float32 farthest from ``zi`` toward ``end`` that passes the test.

    The test: :func:`_same_surface` (``zi`` passes; it is monotone on each side of it).
    ``end``: the smallest positive or the largest finite float32; ``guess``: the closed
    form. Usually two tests next to the guess settle it; else a bisection of the
    bracket (geometric midpoints, at least one ulp of progress per step).
    """
    passing = np.float32(zi)
    if _same_surface(zi, np.float64(end), rel_tol):
        return end
    failing = end
    up = end > passing
    if (guess > passing) == up and (guess < end) == up and guess > 0:
        if _same_surface(zi, np.float64(guess), rel_tol):
            passing = guess
        else:
            failing = guess
            near = np.nextafter(guess, passing)
            if near == passing or _same_surface(zi, np.float64(near), rel_tol):
                return near
            failing = near
        near = np.nextafter(passing, failing)
        if near == failing or not _same_surface(zi, np.float64(near), rel_tol):
            return passing
        passing = near
    while True:
        near = np.nextafter(passing, failing)
        if near == failing:
            return passing
        mid = np.float32(math.sqrt(np.float64(passing) * np.float64(failing)))
        if not ((mid > passing) == up and (mid < failing) == up):
            mid = near
        if _same_surface(zi, np.float64(mid), rel_tol):
            passing = mid
        else:
            failing = mid


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _same_surface_bounds(zi, rel_tol):
    """Return float32 ``(lo, hi)``: the depths that pass the same-surface test with ``zi``.

    A finite float32 depth ``zj > 0`` passes ``|zi / zj − 1| < rel_tol`` (float64) iff
    ``lo <= zj <= hi`` (``zi``: a finite float32 value > 0). The rounded quotient,
    difference and compare are monotone in ``zj``, so the passing depths are an interval
    around ``zi`` (``zi`` passes; empty when ``rel_tol <= 0``); its ends are found with the
    exact test next to the closed forms ``zi / (1 ± rel_tol)`` — a few divisions per pixel
    instead of one per window pixel.
    """
    big = np.float32(3.4028234663852886e38)
    tiny = np.nextafter(np.float32(0.0), np.float32(1.0))
    if not _same_surface(zi, zi, rel_tol):
        return big, tiny        # rel_tol <= 0: nothing passes (an empty interval)
    lo = _same_surface_end(zi, rel_tol, np.float32(zi / (1.0 + rel_tol)), tiny)
    guess = big
    if rel_tol < 1.0:
        guess = np.float32(min(zi / (1.0 - rel_tol), 3.4028234663852886e38))
    hi = _same_surface_end(zi, rel_tol, guess, big)
    return lo, hi


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _float32_at_least(z):
    """Return the smallest float32 ``f`` with ``f >= z`` (``z`` finite float64)."""
    f = np.float32(z)
    if np.float64(f) < z:
        f = np.nextafter(f, np.float32(np.inf))
    return f


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _float32_at_most(z):
    """Return the largest float32 ``f`` with ``f <= z`` (``z`` finite float64)."""
    f = np.float32(z)
    if np.float64(f) > z:
        f = np.nextafter(f, np.float32(-np.inf))
    return f


NO_LINE = -(1 << 40)
""":func:`_envelope_counted_line`'s answer when the reference is not below the threshold."""
COUNTED_SPAN = 64
"""Widest range of rounded candidate lines counted in a histogram (wider: a selection)."""


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _envelope_counted_line(depths, m, rank, li, threshold, a, b, line_centre, line_focal,
                           alpha, beta, rounded, counts):
    """Return the rounded reference line of an envelope window, or :data:`NO_LINE`.

    The reference ``ref`` is the ``rank``-th smallest (0-based) of the lines
    ``c_j = _line_at_depth(depths[j])`` of the ``m`` stored depths; the pixel moves when
    ``li − ref > threshold``, to ``floor(ref + 0.5)``. The computed line is strictly
    monotone in the depth (distinct float32 depths are ≥ 6e-8 apart, their lines ≥ 1e-6
    lines, the rounding ≈ 1e-13) and both ``li − c > threshold`` and ``floor(c + 0.5)``
    are monotone in ``c``, so order statistics pass through them: the move test is "at
    least ``rank + 1`` lines pass it" and the new line is the ``rank``-th smallest
    rounded line — the same numbers as selecting the depth first, from one vectorised
    loop and a histogram of the few rounded lines (``rounded`` (≥ m,) float64 and
    ``counts`` (``COUNTED_SPAN``,) int32 zeros, left zero, are scratch).
    """
    passing = 0
    low = np.inf
    high = -np.inf
    for j in range(m):
        c = _line_at_depth(np.float64(depths[j]), a, b, line_centre, line_focal, alpha,
                           beta)
        passing += np.int64(li - c > threshold)
        r = np.floor(c + 0.5)
        rounded[j] = r
        low = min(low, r)
        high = max(high, r)
    if passing <= rank:
        return NO_LINE
    if not high - low < COUNTED_SPAN:
        return np.int64(_kth_smallest(rounded, m, rank))
    base = np.int64(low)
    for j in range(m):
        counts[np.int64(rounded[j]) - base] += 1
    seen = 0
    answer = base
    for i in range(COUNTED_SPAN):
        seen += counts[i]
        if seen > rank:
            answer = base + i
            break
    for j in range(m):
        counts[np.int64(rounded[j]) - base] = 0
    return answer


DENSE_ROW_DIVISOR = 16
"""An envelope row whose gate opens more than ``width / DENSE_ROW_DIVISOR`` pixels is
screened first by :func:`_envelope_row_candidates` (vectorised); sparser rows go straight
to the scalar loop, whose early exits skip the closed pixels without loading them. 16
(40 of 640 pixels): the plane's envelope 1.47 -> 1.08 ms against 4, the dark scenes and
the canopy unchanged (alternated A/B, one process)."""
SCREEN_MARGIN = 1e-4
"""Relative margin of the dense-row screen's float32 threshold depth."""


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _envelope_row_candidates(line, depth, v, threshold, ray_a, ray_b, line_centre,
                             line_focal, alpha, beta, monotone, column_extreme, out,
                             edge_screen, rel_tol, column_low, column_high, column_bad,
                             edge_out):
    """Flag (1) the pixels of interior row ``v`` that :func:`envelope_lines` must test.

    A superset of those that pass its neighbour screen: a pixel there needs a decoded line
    ≥ 1, a depth > 0 and, where the threshold depth ``z_thr`` is usable, an 8-neighbour
    beyond it — or, with ``edge_screen`` (the edge screen), a 3 × 3 neighbourhood that
    may hold a pixel off its surface: no line, no finite positive depth, or a depth
    outside ``zi·(1 ± rel_tol/2)`` (a superset of the exact test's; ``column_low`` /
    ``column_high`` float32, ``column_bad`` uint8 (W,) scratch), also flagged in
    ``edge_out`` (W,) uint8 (the scalar loop tests the edge there only). Here the 3 × 3 maximum
    (monotone < 0; minimum when > 0) of the depth, centre included, is compared with
    ``z_thr`` computed in float32 (sixteen AVX-512 lanes) with a relative margin of
    ``SCREEN_MARGIN`` (the float32 formula is off by a few 1e-7; the scalar test's own
    margin is 1e-6); the edge columns are always flagged. Straight loops that LLVM
    vectorises; the edge screen's loop is its own (its 3 × 3 extreme is the edge screen's
    ``column_high`` / ``column_low`` range, not a third pass: 0.92 of the kernel's time on
    the plane). ``column_extreme`` (W,) float32 scratch, without the edge screen only.
    """
    width = line.shape[1]
    up, row, down = depth[v - 1], depth[v], depth[v + 1]
    if edge_screen:
        l_up, l_row, l_down = line[v - 1], line[v], line[v + 1]
        for u in range(width):
            a, b, c = up[u], row[u], down[u]
            low = min(a, min(b, c))
            high = max(a, max(b, c))
            column_low[u] = low
            column_high[u] = high
            finite = ((a > 0.0) & (a < np.inf) & (b > 0.0) & (b < np.inf)
                      & (c > 0.0) & (c < np.inf))
            column_bad[u] = np.uint8(((l_up[u] | l_row[u] | l_down[u]) < 0) | ~finite)
    elif monotone < 0:
        for u in range(width):
            m = np.float32(-np.inf)
            m = up[u] if up[u] > m else m
            m = row[u] if row[u] > m else m
            m = down[u] if down[u] > m else m
            column_extreme[u] = m
    else:
        for u in range(width):
            m = np.float32(np.inf)
            m = up[u] if up[u] < m else m
            m = row[u] if row[u] < m else m
            m = down[u] if down[u] < m else m
            column_extreme[u] = m
    lines = line[v]
    a_row, b_row = ray_a[v], ray_b[v]
    f32 = np.float32
    thr32 = f32(threshold + line_centre)
    inv_focal32, alpha32, beta32 = f32(1.0 / line_focal), f32(alpha), f32(beta)
    low32, high32 = f32(1.0 - SCREEN_MARGIN), f32(1.0 + SCREEN_MARGIN)
    near_lo = f32(1.0 - 0.5 * rel_tol)
    near_hi = f32(1.0 + 0.5 * rel_tol)
    if edge_screen:
        for u in range(1, width - 1):
            lo = min(column_low[u - 1], min(column_low[u], column_low[u + 1]))
            hi = max(column_high[u - 1], max(column_high[u], column_high[u + 1]))
            # the 3 × 3 extreme: builtin min / max keep or drop a NaN depth by its
            # position, so it may miss a neighbour beyond z_thr next to a NaN — but such
            # a column is `column_bad`, which flags the pixel anyway
            e = hi if monotone < 0 else lo
            k = lines[u]
            zi = row[u]
            bt = (np.float32(k) - thr32) * inv_focal32
            z_thr = (alpha32 + beta32 * bt) / (a_row[u] + b_row[u] * bt)
            usable = (z_thr > 0.0) & (z_thr < np.inf)
            beyond = (e >= z_thr * low32) if monotone < 0 else (e <= z_thr * high32)
            bad = column_bad[u - 1] | column_bad[u] | column_bad[u + 1]
            off = (bad != 0) | (lo < zi * near_lo) | (hi > zi * near_hi)
            edge_out[u] = np.uint8(off)
            out[u] = np.uint8((k >= 1) & (zi > 0) & (beyond | ~usable | off))
        edge_out[0] = 1
        edge_out[width - 1] = 1
        out[0] = 1
        out[width - 1] = 1
        return
    for u in range(1, width - 1):
        left, mid, right = column_extreme[u - 1], column_extreme[u], column_extreme[u + 1]
        if monotone < 0:
            e = left if left > mid else mid
            e = right if right > e else e
        else:
            e = left if left < mid else mid
            e = right if right < e else e
        k = lines[u]
        zi = row[u]
        bt = (np.float32(k) - thr32) * inv_focal32
        z_thr = (alpha32 + beta32 * bt) / (a_row[u] + b_row[u] * bt)
        usable = (z_thr > 0.0) & (z_thr < np.inf)
        if monotone < 0:
            beyond = e >= z_thr * low32
        else:
            beyond = e <= z_thr * high32
        out[u] = np.uint8((k >= 1) & (zi > 0) & (beyond | ~usable))
    out[0] = 1
    out[width - 1] = 1


QUICK_BOUNDS_BAND = 1e-6
"""Relative half-width around a closed-form same-surface bound (float32: ≈ 16 ulps) that
holds the exact bound: float64 rounding moves the test's boundary by ≈ 1e-15 of the depth,
the float32 rounding of the closed form by one ulp (6e-8)."""
QUICK_BOUNDS_MIN_M = 1e-30
QUICK_BOUNDS_MAX_M = 1e30
"""Depths [m] whose closed-form bounds :func:`envelope_lines` uses (far from float32's
subnormals and overflow), for a same-surface tolerance in (0, 0.5) (the envelope's is 0.1;
the test covers 0.05–0.45); elsewhere the exact search :func:`_same_surface_bounds`."""


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _window_depths(depth, line, v, u, radius, lo, hi, zb, zt, quick, out):
    """Count and store an envelope window's depths; return ``(n, m, near_bound)``.

    ``n``: the decoded pixels within ``radius`` of ``(v, u)`` (clipped at the image) whose
    float32 depth lies in ``[lo, hi]`` (the same surface); ``m``: those in ``[zb, zt]``,
    stored in window order in ``out[:m]``. With ``quick`` (``lo``, ``hi`` from the closed
    forms) ``near_bound`` says whether a decoded depth lies within ``QUICK_BOUNDS_BAND`` of
    ``lo`` or ``hi``, where the exact bound may decide differently (else False). Branch
    free: the window's compares are unpredictable (wall and twig pixels mix).
    """
    height, width = depth.shape
    lo_low = np.float32(lo * (1.0 - QUICK_BOUNDS_BAND))
    lo_high = np.float32(lo * (1.0 + QUICK_BOUNDS_BAND))
    hi_low = np.float32(hi * (1.0 - QUICK_BOUNDS_BAND))
    hi_high = np.float32(hi * (1.0 + QUICK_BOUNDS_BAND))
    n = 0
    m = 0
    near = 0
    for y in range(max(v - radius, 0), min(v + radius + 1, height)):
        for x in range(max(u - radius, 0), min(u + radius + 1, width)):
            zj32 = depth[y, x]
            decoded = line[y, x] >= 0
            out[m] = zj32
            n += np.int64(decoded & (zj32 >= lo) & (zj32 <= hi))
            m += np.int64(decoded & (zj32 >= zb) & (zj32 <= zt))
            near += np.int64(decoded & (((zj32 >= lo_low) & (zj32 <= lo_high))
                                        | ((zj32 >= hi_low) & (zj32 <= hi_high))))
    return n, m, quick and near > 0


@_jit
def envelope_lines(line, depth, tmap, radius, quantile, threshold, rel_tol, min_count, lines,
                   ray_a, ray_b, line_centre, line_focal, alpha, beta, phase_even,
                   phase_odd, line_start, law_offset, cos_min, near_threshold, near_cos_min,
                   near_mask, surface_quantile, surface_join_min, edge_screen, monotone,
                   gate, moves, suspects, clear_suspects):
    """One lower-envelope pass (``core.surface_envelope``) → the moves, not applied.

    ``moves`` (≥ moved pixels, 3) int32 gets ``(v, u, new line)`` per moved pixel in
    row-major order (Jacobi: every test reads the lines before this pass).

    A pixel more than ``threshold`` lines above its reference moves where the latency law
    allows the new line at ``cos_min``. A pixel of ``near_mask`` (H, W) uint8 (size 0:
    none; the layer's re-decoded pixels) whose law allows a one-line move at
    ``near_cos_min`` (larger: a dark pixel) is tested with ``near_threshold`` (smaller)
    instead, and moves where it is more than that above its reference and the law
    allows its new line at ``near_cos_min`` — or more than ``threshold`` above it at
    ``cos_min``. Every other pixel is tested as without the near rule; the dense-row
    screen tests the smaller threshold in rows with a near-mask pixel.

    ``surface_quantile`` ≥ 0: the surface gate (``core.surface_envelope``) — a move the
    pixel's own latency refuses passes where the law allows it from the
    ``surface_quantile``-th of its same-surface window neighbours' latencies (on an edge,
    of the ``surface_join_min`` or more it joins; :func:`_surface_excess`); negative: off.
    ``edge_screen`` ≥ 0: the edge screen — a pixel on its surface's edge (an 8-neighbour
    off it, or outside the image) is also a suspect where a same-surface 8-neighbour says
    more than ``min(threshold, edge_screen)`` lines below (:func:`_edge_suspect`); a
    staircase of flank pixels one line apart hides a window two lines below from the
    8-neighbour test; negative: off.

    ``monotone``: −1 when the line a pixel sees falls as depth grows at every pixel (no
    pole at z > 0), +1 when it rises, 0 unknown. With ±1 the suspect test first compares
    each neighbour's depth with the depth at which the line would be ``threshold`` lower
    (one compare instead of a division) and evaluates the exact test only near it — the
    same result; a row whose gate opens more than ``width / DENSE_ROW_DIVISOR`` pixels
    is first screened by :func:`_envelope_row_candidates` (a vectorised superset of that
    neighbour test), and only its flagged pixels are visited. ``gate`` (H, W) uint8
    (size 0 = none): pixels at 0 cannot pass the latency-law gate (flags of
    :func:`decode_lines_split`) and are skipped unread.
    ``suspects`` (H, W) uint8 (size 0 = none): set to 1 at the pixels this pass finds
    suspect and, with ``clear_suspects`` (else it must be zero on entry), to 0 at the
    others it visits (not written where skipped: :func:`envelope_region` of the next
    pass reads it). Returns how many pixels moved.
    """
    return envelope_lines_rows(line, depth, tmap, radius, quantile, threshold, rel_tol,
                               min_count, lines, ray_a, ray_b, line_centre, line_focal,
                               alpha, beta, phase_even, phase_odd, line_start, law_offset,
                               cos_min, near_threshold, near_cos_min, near_mask,
                               surface_quantile, surface_join_min, edge_screen, monotone,
                               gate, moves, suspects, clear_suspects, 0, line.shape[0], 0)


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _is_edge(line, depth, v, u, zi, rel_tol):
    """Tell whether pixel ``(v, u)`` of depth ``zi`` lies on its surface's edge.

    An 8-neighbour outside the image, without a line or off the surface of ``zi``
    (:func:`_same_surface`) makes it one; decided by multiplications where a neighbour
    lies within ``zi·(1 ± rel_tol/2)`` (surely the same surface), by the exact test
    elsewhere. The edge of the edge screen and of the surface gate's joined neighbours.
    """
    height, width = line.shape
    low = zi * (1.0 - 0.5 * rel_tol)
    high = zi * (1.0 + 0.5 * rel_tol)
    for y in range(v - 1, v + 2):
        for x in range(u - 1, u + 2):
            if y == v and x == u:
                continue
            if y < 0 or y >= height or x < 0 or x >= width or line[y, x] < 0:
                return True
            zj = np.float64(depth[y, x])
            if not (low <= zj <= high) and not _same_surface(zi, zj, rel_tol):
                return True
    return False


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _edge_suspect(line, depth, v, u, li, zi, threshold, rel_tol, a, b, line_centre,
                  line_focal, alpha, beta):
    """Tell whether pixel ``(v, u)`` is an edge suspect (the edge screen).

    On its surface's edge (:func:`_is_edge`) and shown by a same-surface 8-neighbour's
    depth more than ``threshold`` lines below ``li``.
    """
    if not _is_edge(line, depth, v, u, zi, rel_tol):
        return False
    height, width = line.shape
    for y in range(max(v - 1, 0), min(v + 2, height)):
        for x in range(max(u - 1, 0), min(u + 2, width)):
            if (y == v and x == u) or line[y, x] < 0:
                continue
            zj = np.float64(depth[y, x])
            if not _same_surface(zi, zj, rel_tol):
                continue
            if li - _line_at_depth(zj, a, b, line_centre, line_focal, alpha, beta) > threshold:
                return True
    return False


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _surface_excess(line, depth, tmap, phase_even, phase_odd, line_start, law_offset, v, u,
                    new, edge, radius, zi, rel_tol, quantile, join_min, a, b, line_centre,
                    line_focal, alpha, beta, every, joined):
    """Return the surface gate's facing latency excess [µs] of pixel ``(v, u)`` (−inf: none).

    The ``quantile``-th (rank ``floor(q · (n − 1))``) of ``t_j − pass(ℓ_j) − a`` over the
    ``radius`` window's other pixels with a line and a depth on the same surface as
    ``zi`` (:func:`_same_surface`); for an ``edge`` pixel (:func:`_is_edge`) with at least
    ``join_min`` of them at or below its new line ``new`` (the rounded line it would see
    at their depth), over those only. ``every``, ``joined`` (≥ window,) float64 scratch.
    As ``surface_envelope._surface_excess_numpy``.
    """
    height, width = line.shape
    n = 0
    m = 0
    for y in range(max(v - radius, 0), min(v + radius + 1, height)):
        for x in range(max(u - radius, 0), min(u + radius + 1, width)):
            kj = line[y, x]
            if (y == v and x == u) or kj < 0:
                continue
            zj = np.float64(depth[y, x])
            if not _same_surface(zi, zj, rel_tol):
                continue
            pj = phase_odd[y, x] if kj % 2 else phase_even[y, x]
            e = np.float64(tmap[y, x]) - (line_start[kj] + pj) - law_offset
            every[n] = e
            n += 1
            if edge and np.floor(_line_at_depth(zj, a, b, line_centre, line_focal, alpha,
                                                beta) + 0.5) <= new:
                joined[m] = e
                m += 1
    if m >= join_min:       # (m is 0 off an edge)
        return _kth_smallest(joined, m, int(math.floor(quantile * (m - 1))))
    if n == 0:
        return -np.inf
    return _kth_smallest(every, n, int(math.floor(quantile * (n - 1))))


@_jit
def envelope_lines_rows(line, depth, tmap, radius, quantile, threshold, rel_tol,
                        min_count, lines, ray_a, ray_b, line_centre, line_focal, alpha,
                        beta, phase_even, phase_odd, line_start, law_offset, cos_min,
                        near_threshold, near_cos_min, near_mask, surface_quantile,
                        surface_join_min, edge_screen, monotone, gate, moves, suspects,
                        clear_suspects, row_from, row_to, first_move):
    """:func:`envelope_lines` over rows ``[row_from, row_to)``, its moves from ``first_move``.

    A row's tests read only rows within ``radius`` of it (and its own gate and times), so
    row ranges called in order, each appending to the same ``moves`` (``first_move``: the
    moves so far) and ``suspects``, give one whole pass's moves and flags as long as the
    rows they read do not change in between. Returns the moves so far.
    """
    height, width = line.shape
    # per pixel the near threshold only for a near-mask pixel dark enough to move one
    # line; the dense-row screen uses it for every near-mask pixel
    far = threshold
    use_near = near_mask.size > 0 and near_threshold < threshold
    screen = min(threshold, near_threshold) if use_near else threshold
    size = 2 * radius + 1
    buf = np.empty(size * size)
    buf32 = np.empty(size * size, np.float32)
    surface = surface_quantile >= 0.0
    surface_buf = np.empty(size * size)
    surface_joined = np.empty(size * size)
    edges = edge_screen >= 0.0
    column_low = np.empty(width, np.float32)
    column_high = np.empty(width, np.float32)
    column_bad = np.empty(width, np.uint8)
    edge_candidate = np.ones(width, np.uint8)      # a dense row's possible edges
    changed = first_move
    gated = gate.size > 0
    track = suspects.size > 0
    clear = track and clear_suspects
    candidate = np.ones(width, np.uint8)
    visit = np.empty(width, np.int64)
    column_extreme = np.empty(width, np.float32)
    rounded_counts = np.zeros(COUNTED_SPAN, np.int32)
    for v in range(max(row_from, 0), min(row_to, height)):
        opened = width
        todo = width        # pixels visited: the row, or a dense row's listed candidates
        if gated:
            opened = 0
            for u in range(width):
                opened += np.int32(gate[v, u])
            if opened == 0:
                continue
        dense = (monotone != 0 and 0 < v < height - 1
                 and opened * DENSE_ROW_DIVISOR > width)
        if dense:
            # a row with near-rule pixels is screened with the smaller threshold
            row_near = 0
            if use_near:
                for u in range(width):
                    row_near += np.int32(near_mask[v, u])
            row_threshold = screen if row_near else far
            _envelope_row_candidates(line, depth, v, row_threshold, ray_a, ray_b,
                                     line_centre, line_focal, alpha, beta, monotone,
                                     column_extreme, candidate, edges, rel_tol,
                                     column_low, column_high, column_bad, edge_candidate)
            if clear:
                for u in range(width):
                    if not gated or gate[v, u]:
                        suspects[v, u] = 0
            # the candidates the gate leaves open, listed (branch free): most dense rows
            # have none, the others visit only those
            todo = 0
            for u in range(width):
                visit[todo] = u
                todo += np.int32(candidate[u] & (gate[v, u] if gated else np.uint8(1)))
            if todo == 0:
                continue
        for i in range(todo):
            u = visit[i] if dense else i
            if gated and gate[v, u] == 0:
                continue
            if clear:
                suspects[v, u] = 0
            k = line[v, u]
            zi = np.float64(depth[v, u])
            if k < 0 or not (zi > 0):
                continue
            if k < 1:
                continue
            # exact early exit: if even a one-line move fails the latency-law gate, any
            # larger one does (passes are monotone in the line); with the surface gate
            # only a non-positive excess settles it here
            t = np.float64(tmap[v, u])
            pk = phase_odd[v, u] if k % 2 else phase_even[v, u]
            p1 = phase_even[v, u] if k % 2 else phase_odd[v, u]
            excess_now = t - (line_start[k] + pk) - law_offset
            excess_down = t - (line_start[k - 1] + p1) - law_offset
            if not (excess_now > 0) or (not surface and excess_down * cos_min > excess_now):
                continue
            # the near rule (a larger move needs a larger excess: passes are monotone)
            near = use_near and near_mask[v, u] != 0 and \
                excess_down * near_cos_min <= excess_now
            threshold = screen if near else far
            a = np.float64(ray_a[v, u])
            b = np.float64(ray_b[v, u])
            li = np.float64(k)
            # depth at which this pixel would see line li − threshold: a neighbour is a
            # suspect only beyond it (monotone law); a 1e-6 margin keeps the exact test
            z_thr = -1.0
            if monotone != 0:
                bt = (li - threshold - line_centre) / line_focal
                z_thr = (alpha + beta * bt) / (a + b * bt)
            use_thr = z_thr > 0.0 and math.isfinite(z_thr)
            z_lo = z_thr * (1.0 - 1e-6)
            z_hi = z_thr * (1.0 + 1e-6)
            beyond = True
            if use_thr and 0 < v < height - 1 and 0 < u < width - 1:
                # branch free: a suspect needs a neighbour beyond z_thr (the test below
                # skips the others); most pixels have none
                if monotone < 0:
                    beyond = ((depth[v - 1, u - 1] >= z_lo) | (depth[v - 1, u] >= z_lo)
                              | (depth[v - 1, u + 1] >= z_lo) | (depth[v, u - 1] >= z_lo)
                              | (depth[v, u + 1] >= z_lo) | (depth[v + 1, u - 1] >= z_lo)
                              | (depth[v + 1, u] >= z_lo) | (depth[v + 1, u + 1] >= z_lo))
                else:
                    beyond = ((depth[v - 1, u - 1] <= z_hi) | (depth[v - 1, u] <= z_hi)
                              | (depth[v - 1, u + 1] <= z_hi) | (depth[v, u - 1] <= z_hi)
                              | (depth[v, u + 1] <= z_hi) | (depth[v + 1, u - 1] <= z_hi)
                              | (depth[v + 1, u] <= z_hi) | (depth[v + 1, u + 1] <= z_hi))
                if not beyond and not edges:
                    continue
            suspect = False
            # (not beyond: only the edge screen below can make it a suspect)
            if beyond:
                for dv in range(-1, 2):
                    y = v + dv
                    if y < 0 or y >= height:
                        continue
                    for du in range(-1, 2):
                        x = u + du
                        if (dv == 0 and du == 0) or x < 0 or x >= width:
                            continue
                        zj = np.float64(depth[y, x])
                        if use_thr and ((monotone < 0 and zj < z_lo)
                                        or (monotone > 0 and zj > z_hi)):
                            continue
                        if line[y, x] < 0 or not (zj > 0) or abs(zi / zj - 1.0) >= rel_tol:
                            continue
                        c = _line_at_depth(zj, a, b, line_centre, line_focal, alpha, beta)
                        if li - c > threshold:
                            suspect = True
            if not suspect and edges and (not dense or edge_candidate[u]):
                suspect = _edge_suspect(line, depth, v, u, li, zi, min(threshold, edge_screen),
                                        rel_tol, a, b, line_centre, line_focal, alpha, beta)
            if not suspect:
                continue
            if track:
                suspects[v, u] = 1
            # the window's candidates: with a monotone law the line at z_j orders like
            # z_j (distinct float32 depths are ≥ 6e-8 apart, their lines ≥ 1e-6 lines,
            # the rounding ≈ 1e-13), so only the depths that may lie below the threshold
            # are stored and their lines counted (_envelope_counted_line); else every
            # candidate line, selected
            n = 0
            maybe_below = 0     # candidates that may lie more than threshold below li
            if monotone != 0:
                # branch free (wall and twig pixels mix here), float32 compares only: the
                # same-surface test as exact float32 depth bounds [lo, hi]; no pole at
                # z > 0, so a finite depth has a finite line. With z_thr only the
                # candidates that may lie below it ([zb, zt]) are stored: when more than
                # `rank` do, the quantile is one of them, with the same rank from its end
                # (every candidate beyond it is stored too)
                if not (zi < np.inf):
                    continue    # no finite depth passes the test against an infinite one
                # the bounds from their closed forms (within an ulp of the exact ones):
                # the counts are exact unless a window depth lies within
                # QUICK_BOUNDS_BAND of a bound, and only then are the exact bounds found
                # and the window counted again
                quick = QUICK_BOUNDS_MIN_M < zi < QUICK_BOUNDS_MAX_M and 0.0 < rel_tol < 0.5
                if quick:
                    lo = np.float32(zi / (1.0 + rel_tol))
                    hi = np.float32(zi / (1.0 - rel_tol))
                else:
                    lo, hi = _same_surface_bounds(zi, rel_tol)
                while True:
                    zb = lo
                    zt = hi
                    if use_thr and monotone < 0:
                        zb = max(lo, _float32_at_least(z_lo))
                    elif use_thr:
                        zt = min(hi, _float32_at_most(z_hi))
                    n, maybe_below, near_bound = _window_depths(depth, line, v, u, radius,
                                                                lo, hi, zb, zt, quick, buf32)
                    if not near_bound:
                        break
                    lo, hi = _same_surface_bounds(zi, rel_tol)
                    quick = False
            else:
                for y in range(max(v - radius, 0), min(v + radius + 1, height)):
                    for x in range(max(u - radius, 0), min(u + radius + 1, width)):
                        zj = np.float64(depth[y, x])
                        if line[y, x] < 0 or not (zj > 0) or abs(zi / zj - 1.0) >= rel_tol:
                            continue
                        c = _line_at_depth(zj, a, b, line_centre, line_focal, alpha, beta)
                        if math.isfinite(c):
                            buf[n] = c
                            n += 1
            if n < min_count:
                continue
            rank = int(math.floor(quantile * (n - 1)))
            ref = 0.0
            if monotone != 0 and use_thr and maybe_below <= rank:
                continue    # the reference (rank-th lowest line) is surely not that low
            if monotone != 0:
                # the reference is the rank-th smallest line of the m stored depths (all
                # the lowest lines); the computed line is strictly monotone in the depth
                # and both tests below are monotone in the line, so they are decided by
                # counting over the stored lines, without selecting the depth
                lowest = _envelope_counted_line(buf32, maybe_below, rank, li, threshold, a,
                                                b, line_centre, line_focal, alpha, beta,
                                                buf, rounded_counts)
                if lowest == NO_LINE:
                    continue
                new = int(min(max(lowest, 0), lines - 1))
            else:
                ref = _kth_smallest(buf, n, rank)
                if not li - ref > threshold:
                    continue
                new = int(min(max(math.floor(ref + 0.5), 0), lines - 1))
            pn = phase_odd[v, u] if new % 2 else phase_even[v, u]
            excess_new = t - (line_start[new] + pn) - law_offset
            if not excess_new * cos_min <= excess_now:
                if not surface or not excess_new * cos_min <= _surface_excess(
                        line, depth, tmap, phase_even, phase_odd, line_start, law_offset,
                        v, u, new, _is_edge(line, depth, v, u, zi, rel_tol), radius, zi,
                        rel_tol, surface_quantile, surface_join_min, a, b, line_centre,
                        line_focal, alpha, beta, surface_buf, surface_joined):
                    continue
            if near and excess_new * near_cos_min > excess_now:
                # the law allows the move for the far rule only: is the pixel that far
                # above its reference? (the stored depths hold every candidate line
                # below li − far too, so the count decides it as a lone call would)
                if monotone != 0:
                    if _envelope_counted_line(buf32, maybe_below, rank, li, far, a, b,
                                              line_centre, line_focal, alpha, beta, buf,
                                              rounded_counts) == NO_LINE:
                        continue
                elif not li - ref > far:
                    continue
            moves[changed, 0] = v
            moves[changed, 1] = u
            moves[changed, 2] = new
            changed += 1
    return changed


@_jit
def envelope_apply(moves, count, line, depth, gate, ray_a, ray_b, line_centre, line_focal,
                   alpha, beta):
    """Apply the first ``count`` moves of :func:`envelope_lines` in place.

    ``line`` (H, W) int32 takes the new line, ``depth`` (H, W) float32 its depth (the
    arithmetic of ``lines._line_depth_numpy``: NaN unless finite and > 0), ``gate`` (H, W)
    uint8 (size 0: none) 1 — the next pass examines the pixel exactly.
    """
    gated = gate.size > 0
    for i in range(count):
        v = moves[i, 0]
        u = moves[i, 1]
        k = moves[i, 2]
        line[v, u] = k
        b = (np.float64(k) - line_centre) / line_focal
        z = (alpha + beta * b) / (np.float64(ray_a[v, u]) + np.float64(ray_b[v, u]) * b)
        depth[v, u] = z if (math.isfinite(z) and z > 0) else np.nan
        if gated:
            gate[v, u] = 1


@_jit
def envelope_region(moves, count, radius, gate, suspects, out):
    """Mark (1) the pixels the next envelope pass must visit after ``count`` moves.

    Those within ``radius`` (Chebyshev) of a move; with ``suspects`` (H, W) uint8 (size
    0: none; the suspect flags :func:`envelope_lines` left) only the suspects among them
    and the pixels within 1 of a move: a pixel's suspect test reads only its 8-neighbours
    and itself, so elsewhere a non-suspect stays one (and stays put). ``moves`` (≥ count,
    3) int32 ``(v, u, line)`` of :func:`envelope_lines`; ``gate`` (H, W) uint8 (size 0:
    none): only pixels with a nonzero flag are marked; ``out`` (H, W) uint8, zero on
    entry: the next envelope pass's gate.
    """
    height, width = out.shape
    gated = gate.size > 0
    track = suspects.size > 0
    one = np.uint8(1)
    if count * (2 * radius + 1) ** 2 <= height * width:
        # few moves: their windows directly (branch free: suspects and others mix)
        for i in range(count):
            v = moves[i, 0]
            u = moves[i, 1]
            for y in range(max(v - radius, 0), min(v + radius + 1, height)):
                near_row = abs(y - v) <= 1
                for x in range(max(u - radius, 0), min(u + radius + 1, width)):
                    visit = one
                    if track:
                        visit = suspects[y, x] | np.uint8(near_row & (abs(x - u) <= 1))
                    out[y, x] |= np.uint8(gate[y, x] != 0 if gated else 1) & visit
        return
    # many: the moves' mask dilated by `radius` (separable running counts, O(H·W)), then
    # the pixels next to a move
    moved = np.zeros((height, width), np.uint8)
    for i in range(count):
        moved[moves[i, 0], moves[i, 1]] = 1
    near_row = np.zeros((height, width), np.uint8)
    for y in range(height):
        run = 0
        for x in range(min(radius, width)):
            run += moved[y, x]
        for x in range(width):
            if x + radius < width:
                run += moved[y, x + radius]
            if x - radius - 1 >= 0:
                run -= moved[y, x - radius - 1]
            near_row[y, x] = run > 0
    column = np.zeros(width, np.int32)
    for y in range(min(radius, height)):
        for x in range(width):
            column[x] += near_row[y, x]
    for y in range(height):
        if y + radius < height:
            for x in range(width):
                column[x] += near_row[y + radius, x]
        if y - radius - 1 >= 0:
            for x in range(width):
                column[x] -= near_row[y - radius - 1, x]
        for x in range(width):
            visit = np.uint8(column[x] > 0)
            if track:
                visit &= suspects[y, x]
            out[y, x] = visit & np.uint8(gate[y, x] != 0 if gated else 1)
    if track:
        for i in range(count):
            v = moves[i, 0]
            u = moves[i, 1]
            for y in range(max(v - 1, 0), min(v + 2, height)):
                for x in range(max(u - 1, 0), min(u + 2, width)):
                    out[y, x] = gate[y, x] != 0 if gated else 1


@_jit
def envelope_region_rows(moves, count, radius, gate, suspects, out, row_from, row_to):
    """:func:`envelope_region`'s marks of rows ``[row_from, row_to)`` only.

    The same pixels: within ``radius`` (Chebyshev) of a move and a suspect (``suspects``
    size 0: every pixel), or within 1 of a move, and a nonzero ``gate`` (size 0: none).
    ``moves[:count]`` must be in row order (as a pass lists them); ``out`` rows there
    zero on entry. Row ranges called in turn give the whole region of those moves.
    """
    height, width = out.shape
    gated = gate.size > 0
    track = suspects.size > 0
    first = np.searchsorted(moves[:count, 0], row_from - radius)
    for i in range(first, count):
        v = moves[i, 0]
        if v >= row_to + radius:
            break
        u = moves[i, 1]
        for y in range(max(v - radius, row_from), min(v + radius + 1, row_to, height)):
            near_row = abs(y - v) <= 1
            for x in range(max(u - radius, 0), min(u + radius + 1, width)):
                visit = np.uint8(1)
                if track:
                    visit = suspects[y, x] | np.uint8(near_row & (abs(x - u) <= 1))
                out[y, x] |= np.uint8(gate[y, x] != 0 if gated else 1) & visit


@_jit
def envelope_stale(line, lines_read, depth_bits, depths_read_bits, time_bits,
                   times_read_bits, gate, gates_read, near_mask, read, rows, radius, moves,
                   count, suspects, spread, row_scratch, row_changed, prefix, out):
    """Mark the pixels whose early first envelope pass no longer holds; drop their moves.

    The early pass (:func:`envelope_lines_rows` over rows ``< rows``, while the scan
    arrived) answered each pixel from its own gate and near flag and the lines, depths and
    times within ``radius`` (a square) of it, as they were then: ``lines_read`` /
    ``depths_read_bits`` / ``times_read_bits`` (the rows ``< read`` it read; depths and
    times as their float32 bits) and ``gates_read``. A pixel's answer is stale when its
    gate differs from the one the pass saw, when it is a near-rule pixel (``near_mask``
    (H, W) uint8, size 0: none; the early pass ran without the rule), or when a pixel
    within ``radius`` has another line, depth or time now (a late event, a row decoded
    again with another field).

    ``out`` (H, W) uint8, rows ``< rows``: 1 where the pixel is stale and its gate open
    now — the gate of the pass that answers them again (every other pixel of those rows
    0). The early moves of stale pixels are dropped from ``moves[:count]`` (compacted in
    place, in order) and their suspect flags cleared (``suspects`` size 0: none kept).
    ``spread`` (H, W), ``row_scratch`` (W,), ``row_changed`` (H,) uint8 and ``prefix``
    (W + 1,) int32 scratch. Returns ``(moves kept, stale pixels)``.
    """
    height, width = line.shape
    one = np.uint8(1)
    for v in range(read):
        changed = 0
        line_row, read_row = line[v], lines_read[v]
        bits_row, bits_read = depth_bits[v], depths_read_bits[v]
        time_row, time_read = time_bits[v], times_read_bits[v]
        for u in range(width):
            d = np.uint8((line_row[u] != read_row[u]) | (bits_row[u] != bits_read[u])
                         | (time_row[u] != time_read[u]))
            row_scratch[u] = d
            changed |= d
        row_changed[v] = one if changed else np.uint8(0)
        if changed:
            # spread along the row: any change within radius, from the row's running
            # count of changes (prefix (W + 1,) int32; straight loops past the ends)
            out_row = spread[v]
            run = np.int32(0)
            prefix[0] = 0
            for u in range(width):
                run += np.int32(row_scratch[u])
                prefix[u + 1] = run
            inner = min(radius, width)
            for u in range(inner):
                out_row[u] = np.uint8(prefix[min(u + radius + 1, width)] > 0)
            for u in range(inner, width - radius - 1):
                out_row[u] = np.uint8(prefix[u + radius + 1] > prefix[u - radius])
            for u in range(max(width - radius - 1, inner), width):
                out_row[u] = np.uint8(prefix[width] > prefix[u - radius])
    near = near_mask.size > 0
    stale = 0
    for v in range(min(rows, height)):
        out_row, gate_row, gate_read = out[v], gate[v], gates_read[v]
        for u in range(width):
            out_row[u] = np.uint8(gate_row[u] != gate_read[u])
        if near:
            near_row = near_mask[v]
            for u in range(width):
                out_row[u] |= np.uint8(near_row[u] != 0)
        for j in range(max(v - radius, 0), min(v + radius + 1, read)):
            if row_changed[j]:
                spread_row = spread[j]
                for u in range(width):
                    out_row[u] |= spread_row[u]
        for u in range(width):
            stale += np.int32(out_row[u])
    kept = 0
    for i in range(count):
        v = moves[i, 0]
        u = moves[i, 1]
        if out[v, u] == 0:
            moves[kept, 0] = v
            moves[kept, 1] = u
            moves[kept, 2] = moves[i, 2]
            kept += 1
    track = suspects.size > 0
    for v in range(min(rows, height)):
        out_row, gate_row = out[v], gate[v]
        if track:
            suspect_row = suspects[v]
            for u in range(width):
                suspect_row[u] &= one - out_row[u]
        for u in range(width):
            out_row[u] &= np.uint8(gate_row[u] != 0)
    return kept, stale


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _second_layer_bin(h, min_votes, nearer, smooth):
    """Return the second-layer bin of one block's inverse-depth histogram ``h`` (-1 = none)."""
    n = h.size
    total = 0
    for i in range(n):
        total += h[i]
    if total < min_votes:
        return -1          # no bin sum of three can reach min_votes
    dom = 0
    for i in range(n):
        s = np.float64(h[i])
        if i > 0:
            s += h[i - 1]
        if i < n - 1:
            s += h[i + 1]
        smooth[i] = s
        if s > smooth[dom]:
            dom = i
    if total - smooth[dom] < min_votes:
        return -1          # every bin sum clear of dom ± 1 is at most what is left
    second = 0
    best = -np.inf
    for i in range(n):
        s = -1.0 if abs(i - dom) <= 2 else smooth[i]
        if s > best:
            best = s
            second = i
    if best >= min_votes:
        return max(second, dom) if nearer else second
    return -1


@_jit
def second_layer(hist, min_votes, nearer, out):
    """Per block the bin of its second depth layer (``latency_field.second_layer``).

    ``hist`` (blocks, bins) int32; ``out`` (blocks,) int32 (-1 = none) is overwritten.
    The same arithmetic as the numpy path: ±1-bin sums, the dominant bin ±2 masked, the
    first maximum wins ties.
    """
    nblocks, n = hist.shape
    smooth = np.empty(n, np.float64)
    for b in range(nblocks):
        out[b] = _second_layer_bin(hist[b], min_votes, nearer, smooth)


@_jit
def extend_layer_blocks(depth, block, nbx, nby, step, inv_bin, nbins, layer_bin, has_layer,
                        min_count, separation, tolerance, out_bin, out_source):
    """Blocks that take an adjacent layer block's latency (``latency_field``'s extension).

    A block without a layer of its own (``has_layer`` (blocks,) uint8 0) next to one
    with it (8-neighbours) takes, for the nearest bin of its depth histogram (every
    ``step``-th pixel, as :func:`layer_bins`) with at least ``min_count`` pixels that
    lies at least ``separation`` bins nearer than its dominant bin (the first maximum)
    and within ``tolerance`` bins of a neighbour's ``layer_bin``, that bin and the
    neighbour whose bin is nearest (the first in row-major order on ties). Writes
    ``out_bin`` / ``out_source`` (blocks,) int32 (-1 = none; the source is a block
    index); returns how many blocks it extended to. Neighbours are read as given (no
    chain through blocks extended in this call).
    """
    height, width = depth.shape
    hist = np.zeros(nbins, np.int32)
    count = 0
    for b in range(nby * nbx):
        out_bin[b] = -1
        out_source[b] = -1
    for by in range(nby):
        for bx in range(nbx):
            b = by * nbx + bx
            if has_layer[b]:
                continue
            near_layer = False
            for y in range(max(by - 1, 0), min(by + 2, nby)):
                for x in range(max(bx - 1, 0), min(bx + 2, nbx)):
                    near_layer |= has_layer[y * nbx + x] != 0
            if not near_layer:
                continue
            v0 = by * block
            u0 = bx * block
            vs = v0 + (-v0) % step
            us = u0 + (-u0) % step
            for v in range(vs, min(v0 + block, height), step):
                for u in range(us, min(u0 + block, width), step):
                    z = np.float64(depth[v, u])
                    if z > 0.0 and z < np.inf:
                        hist[min(int((1.0 / z) / inv_bin), nbins - 1)] += 1
            dominant = 0
            for i in range(nbins):
                if hist[i] > hist[dominant]:
                    dominant = i
            if hist[dominant] > 0:
                for i in range(nbins - 1, dominant + separation - 1, -1):
                    if hist[i] < min_count:
                        continue
                    best = -1
                    gap = tolerance + 1
                    for y in range(max(by - 1, 0), min(by + 2, nby)):
                        for x in range(max(bx - 1, 0), min(bx + 2, nbx)):
                            n = y * nbx + x
                            if has_layer[n] and abs(layer_bin[n] - i) < gap:
                                gap = abs(layer_bin[n] - i)
                                best = n
                    if best >= 0:
                        out_bin[b] = i
                        out_source[b] = best
                        count += 1
                        break
            hist[:] = 0
    return count


@_jit
def layer_bins(depth, block, nbx, nby, step, inv_bin, nbins, min_votes, nearer, out):
    """:func:`depth_histogram` then :func:`second_layer`, one block at a time.

    The block's histogram lives in one small buffer (L1) instead of a (blocks, bins)
    array written and read back; the same bins, the same ``out`` (blocks,) int32. A
    block whose nearest and farthest depths lie within three bins has no second layer
    (the dominant bin ± 2 masks every bin with votes) and skips its histogram: on a
    smooth surface most blocks (the plane's layer stage 0.34 → 0.13 ms).
    """
    height, width = depth.shape
    hist = np.zeros(nbins, np.int32)
    smooth = np.empty(nbins, np.float64)
    for by in range(nby):
        for bx in range(nbx):
            v0 = by * block
            u0 = bx * block
            # the rows / columns of the full-image grid (multiples of step) in the block
            vs = v0 + (-v0) % step
            us = u0 + (-u0) % step
            # the bins its depths span, from the nearest and farthest depth alone (the
            # bin falls as the depth grows): within three bins the dominant bin ± 2
            # masks every bin that holds a vote, so there is no second layer
            z_near = np.inf
            z_far = 0.0
            for v in range(vs, min(v0 + block, height), step):
                for u in range(us, min(u0 + block, width), step):
                    z = np.float64(depth[v, u])
                    if z > 0.0 and z < np.inf:
                        z_near = min(z_near, z)
                        z_far = max(z_far, z)
            if z_far == 0.0:
                out[by * nbx + bx] = _second_layer_bin(hist, min_votes, nearer, smooth)
                continue
            if min_votes > 0 and (min(int((1.0 / z_near) / inv_bin), nbins - 1)
                                  - min(int((1.0 / z_far) / inv_bin), nbins - 1) <= 2):
                out[by * nbx + bx] = -1
                continue
            for v in range(vs, min(v0 + block, height), step):
                for u in range(us, min(u0 + block, width), step):
                    z = depth[v, u]
                    if z > 0.0 and z < np.inf:
                        b = int((1.0 / z) / inv_bin)
                        if b >= nbins:
                            b = nbins - 1
                        hist[b] += 1
            out[by * nbx + bx] = _second_layer_bin(hist, min_votes, nearer, smooth)
            hist[:] = 0


@_jit
def fill_xyz(depth, ray_x, ray_y, out):
    """Interleave ``x = Z·ray_x, y = Z·ray_y, z = Z`` float32 into ``out`` (H·W·3,).

    One pass for a PointCloud2 buffer (NaN depth gives NaN points); numpy needs three
    strided passes.
    """
    height, width = depth.shape
    for v in range(height):
        for u in range(width):
            z = depth[v, u]
            i = 3 * (v * width + u)
            out[i] = z * ray_x[v, u]
            out[i + 1] = z * ray_y[v, u]
            out[i + 2] = z


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _vote(tv, pe, po, scan_start_us, line_period_us, inv_period, nbins, hist, b, weight):
    """Add ``weight`` (±1) to the two latency bins of one pixel (as :func:`block_hough`)."""
    a0 = tv - scan_start_us - pe
    a1 = tv - scan_start_us - po - line_period_us
    f0 = a0 * inv_period
    f1 = a1 * inv_period
    i0 = int((f0 - np.floor(f0)) * nbins)
    i1 = int((f1 - np.floor(f1)) * nbins)
    if i0 >= nbins:
        i0 = nbins - 1
    if i1 >= nbins:
        i1 = nbins - 1
    hist[b, i0] += weight
    hist[b, i1] += weight


@_jit
def time_map_first_add_votes(t, x, y, p, origin_us, window_us, width, height, out_time,
                             phase_even, phase_odd, scan_start_us, line_period_us, block,
                             nbx, row_step, hist, tsum, tcount, voted_rows, changed_rows,
                             row_last_us, row_pixels):
    """:func:`time_map_first_add` that keeps the votes of rows ``< voted_rows`` current.

    ``changed_rows`` (H,) uint8 (size 0: not kept): set to 1 for every row ``< voted_rows``
    whose map this call changes (the rows an early decode must redo). ``row_last_us``
    (H,) float32 / ``row_pixels`` (H,) int32 (size 0: not kept): per row the latest time
    written into its map [µs since the origin] and its pixels with a time.

    Those rows were voted already (:func:`block_hough_rows`); when a voting pixel there
    (every ``row_step``-th column) gets its time or an earlier one, its old votes are
    taken back and the new ones added, so ``hist`` / ``tsum`` / ``tcount`` equal
    :func:`block_hough` of those rows at every moment — bit for bit: the counts are small
    integers in float32 and ``tsum`` adds float32 times in float64, exact in any order.
    Rows from ``voted_rows`` on are voted later, once. Returns the counts of
    :func:`time_map_first_add`.
    """
    used = 0
    oob = 0
    outside = 0
    pixels = 0
    window = np.uint64(math.ceil(window_us))
    w = np.uint64(width)
    h = np.uint64(height)
    nbins = hist.shape[1]
    inv_period = 1.0 / (2.0 * line_period_us)
    step = np.uint64(row_step)
    blk = np.uint64(block)
    voted = np.uint64(max(voted_rows, 0))
    mark = changed_rows.size > 0
    rows_kept = row_last_us.size > 0
    for i in range(t.size):
        if p[i] == 0:
            continue
        xi = np.uint64(x[i])
        yi = np.uint64(y[i])
        if xi >= w or yi >= h:
            oob += 1
            continue
        dt = t[i] - origin_us
        if np.uint64(dt) >= window:        # negative dt wraps to a huge unsigned value
            outside += 1
            continue
        rel = np.float32(dt)
        j = yi * w + xi
        cur = out_time[j]
        if not cur <= rel:
            fresh = cur != cur
            if fresh:
                pixels += 1
            out_time[j] = rel
            if rows_kept:
                row_last_us[yi] = max(row_last_us[yi], rel)
                row_pixels[yi] += np.int32(fresh)
            if mark and yi < voted:
                changed_rows[yi] = 1
            if yi < voted and xi % step == 0:
                b = (yi // blk) * np.uint64(nbx) + xi // blk
                pe = phase_even[yi, xi]
                po = phase_odd[yi, xi]
                if not fresh:
                    _vote(cur, pe, po, scan_start_us, line_period_us, inv_period, nbins,
                          hist, b, -1.0)
                    tsum[b] -= cur
                else:
                    tcount[b] += 1
                _vote(rel, pe, po, scan_start_us, line_period_us, inv_period, nbins, hist,
                      b, 1.0)
                tsum[b] += rel
        used += 1
    return used, oob, outside, pixels


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _mod_like_numpy(a, b):
    """``np.mod(a, b)`` for b > 0, bit for bit (fmod, then shifted into ``[0, b)``)."""
    m = np.fmod(a, b)
    if m != 0.0:
        if m < 0.0:
            m += b
    else:
        m = 0.0
    return m


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _block_distance2(tmean, latency, pe, po, ray_a, ray_b, rx, ry, cx, cy, cz,
                     scan_start_us, line_period_us, lines, line_centre, line_focal, alpha,
                     beta):
    """``BlockModel.distance2`` of one block, the numpy path's arithmetic in its order."""
    tc = tmean - latency
    inv = 1.0 / line_period_us
    ke = 2.0 * np.floor((tc - pe - scan_start_us) * inv * 0.5 + 0.5)
    ko = 2.0 * np.floor(((tc - po - scan_start_us) * inv - 1.0) * 0.5 + 0.5) + 1.0
    re = abs(tc - (scan_start_us + ke * line_period_us + pe))
    ro = abs(tc - (scan_start_us + ko * line_period_us + po))
    k = ke if re <= ro else ko
    k = min(max(k, 0.0), lines - 1.0)
    b = (k - line_centre) / line_focal
    z = (alpha + beta * b) / (ray_a + ray_b * b)
    if not (math.isfinite(z) and z > 0.0):
        z = 1.0
    z = min(max(z, 0.05), 50.0)
    return _block_distance2_at_depth(z, rx, ry, cx, cy, cz)


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _block_distance2_at_depth(z, rx, ry, cx, cy, cz):
    """``BlockModel.distance2_at_depth`` of one block (numpy's summation order)."""
    px = rx * z - cx
    py = ry * z - cy
    pz = 1.0 * z - cz
    return px * px + py * py + pz * pz


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _law_us(x, law_offset, law_coeffs):
    """``LatencyPrior.law_us`` at one ``1 / I``."""
    out = law_offset
    power = 1.0
    for c in law_coeffs:
        power = power * x
        out = out + c * power
    return out


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _unwrap_block(value_mod, fixed_d2, tmean, pe, po, ray_a, ray_b, rx, ry, cx, cy, cz,
                  scan_start_us, line_period_us, lines, line_centre, line_focal, alpha,
                  beta, law_offset, law_coeffs, reflectance_max, tolerance_us, period):
    """``unwrap_to_floor`` of one block (``fixed_d2`` ≥ 0: the distance is given)."""
    latency = value_mod
    for _ in range(2):
        if fixed_d2 >= 0.0:
            d2 = fixed_d2
        else:
            d2 = _block_distance2(tmean, latency, pe, po, ray_a, ray_b, rx, ry, cx, cy, cz,
                                  scan_start_us, line_period_us, lines, line_centre,
                                  line_focal, alpha, beta)
        floor = _law_us(d2 / reflectance_max, law_offset, law_coeffs)
        m = max(math.ceil((floor - tolerance_us - value_mod) / period), 0.0)
        trial = value_mod + m * period
        if trial == latency or fixed_d2 >= 0.0:
            return trial        # a second round would see the same distance: same answer
        latency = trial
    return latency


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _sort_in_place(values, n):
    """Sort ``values[:n]`` (finite) ascending in place: insertion sort, no allocation."""
    for i in range(1, n):
        x = values[i]
        j = i - 1
        while j >= 0 and values[j] > x:
            values[j + 1] = values[j]
            j -= 1
        values[j + 1] = x


@_jit
def resolve_blocks(hist, votes, tmean, fixed_d2, phase_even, phase_odd, ray_a, ray_b, ray_x,
                   ray_y, centre, scan_start_us, line_period_us, lines, line_centre,
                   line_focal, alpha, beta, law_offset, law_coeffs, reflectance_max,
                   tolerance_us, min_votes, alias_ratio, neighbour_radius, time_offset_us,
                   nby, nbx, out_latency, out_ambiguous):
    """``latency_field.resolve_blocks`` in one pass over the blocks, bit for bit.

    Per block (arrays (blocks,), float64 unless said): ``votes`` int, ``tmean`` the mean
    time [µs] of its votes, ``fixed_d2`` the squared projector distance [m²] when known
    (size 0: from ``tmean`` and the trial latency, ``BlockModel.distance2``), the block
    centre's phases and rays; ``law_coeffs`` the time-map law. Blocks with fewer than
    ``min_votes`` votes are skipped (NaN, not ambiguous). ``out_latency`` (blocks,) float64
    [µs] and ``out_ambiguous`` (blocks,) bool are overwritten.
    """
    nblocks = hist.shape[0]
    period = 2.0 * line_period_us
    cx, cy, cz = centre[0], centre[1], centre[2]
    has_d2 = fixed_d2.size > 0
    c1 = np.empty(nblocks)
    c2 = np.empty(nblocks)
    tie = np.zeros(nblocks, np.bool_)
    l2 = np.empty(nblocks)
    hs = np.empty(hist.shape[1])
    pad = np.empty(hist.shape[1] + 4)
    any_ambiguous = False
    for b in range(nblocks):
        out_ambiguous[b] = False
        if votes[b] < min_votes:
            out_latency[b] = np.nan
            continue
        c1[b], c2[b], tie[b] = _block_peak(hist, b, period, alias_ratio, hs, pad)
        d2 = fixed_d2[b] if has_d2 else -1.0
        v1 = _mod_like_numpy(c1[b] + time_offset_us, period)
        out_latency[b] = _unwrap_block(
            v1, d2, tmean[b], phase_even[b], phase_odd[b], ray_a[b], ray_b[b], ray_x[b],
            ray_y[b], cx, cy, cz, scan_start_us, line_period_us, lines, line_centre,
            line_focal, alpha, beta, law_offset, law_coeffs, reflectance_max, tolerance_us,
            period)
        if tie[b]:
            out_ambiguous[b] = True
            any_ambiguous = True
            v2 = _mod_like_numpy(c2[b] + time_offset_us, period)
            l2[b] = _unwrap_block(
                v2, d2, tmean[b], phase_even[b], phase_odd[b], ray_a[b], ray_b[b],
                ray_x[b], ray_y[b], cx, cy, cz, scan_start_us, line_period_us, lines,
                line_centre, line_focal, alpha, beta, law_offset, law_coeffs,
                reflectance_max, tolerance_us, period)
    if not any_ambiguous:
        return
    window = np.empty((2 * neighbour_radius + 1) ** 2)
    choice = np.empty(nblocks)
    for b in range(nblocks):
        if not out_ambiguous[b]:
            continue
        a = out_latency[b]
        c = l2[b]
        floor_choice = np.nan if (a != a or c != c) else min(a, c)
        choice[b] = floor_choice
        if neighbour_radius <= 0:
            continue
        by = b // nbx
        bx = b - by * nbx
        n = 0
        for y in range(max(by - neighbour_radius, 0), min(by + neighbour_radius + 1, nby)):
            for x in range(max(bx - neighbour_radius, 0),
                           min(bx + neighbour_radius + 1, nbx)):
                j = y * nbx + x
                value = out_latency[j]
                if not out_ambiguous[j] and math.isfinite(value):
                    window[n] = value
                    n += 1
        if n == 0:
            continue
        _sort_in_place(window, n)          # np.sort's copy: ≈ 0.5 µs per block
        ref = 0.5 * (window[(n - 1) // 2] + window[n // 2])
        best = np.inf
        pick = np.nan
        for cand in (a, c, a + period, c + period):
            dist = abs(cand - ref)
            if dist != dist:          # np.argmin / np.min: a NaN wins, not decisive
                best = np.nan
                break
            if dist < best:
                best = dist
                pick = cand
        if best < 0.125 * period:
            choice[b] = pick
    for b in range(nblocks):
        if out_ambiguous[b]:
            out_latency[b] = choice[b]


@_jit
def fill_missing(values, out):
    """``latency_field._fill_missing`` into ``out`` (nby, nbx) float64, bit for bit.

    Round by round, each missing (non-finite) cell with valid 3 × 3 neighbours takes
    their sum / count as of the round's start, the neighbours summed row by row, left to
    right, as the numpy path's shifted sums (its zeros add nothing); at most
    ``max(nby, nbx)`` rounds; all zeros when no cell is valid.
    """
    nby, nbx = values.shape
    missing = np.empty((nby, nbx), np.bool_)
    left = 0
    for i in range(nby):
        for j in range(nbx):
            value = values[i, j]
            out[i, j] = value
            missing[i, j] = not math.isfinite(value)
            left += 1 if missing[i, j] else 0
    if left == nby * nbx:
        out[:, :] = 0.0
        return
    grown = np.empty((nby, nbx))
    grow = np.zeros((nby, nbx), np.bool_)
    for _ in range(max(nby, nbx)):
        if left == 0:
            break
        for i in range(nby):
            for j in range(nbx):
                grow[i, j] = False
                if not missing[i, j]:
                    continue
                acc = 0.0
                count = 0.0
                for y in range(i - 1, i + 2):
                    for x in range(j - 1, j + 2):
                        if 0 <= y < nby and 0 <= x < nbx and not missing[y, x]:
                            acc += out[y, x]
                            count += 1.0
                if count > 0:
                    grow[i, j] = True
                    grown[i, j] = acc / count
        for i in range(nby):
            for j in range(nbx):
                if grow[i, j]:
                    out[i, j] = grown[i, j]
                    missing[i, j] = False
                    left -= 1


@_jit
def block_inverse_reflectance(tmean, filled, latency, phase_even, phase_odd, ray_a, ray_b,
                              ray_x, ray_y, centre, scan_start_us, line_period_us, lines,
                              line_centre, line_focal, alpha, beta, law_offset, law_coeff,
                              out):
    """``1/q = (1/I) / d²`` per block for a one-coefficient law (numpy path's arithmetic).

    ``filled`` (blocks,) the block latencies with gaps filled [µs], ``latency`` the
    unfilled ones (NaN = no votes: ``out`` NaN there); ``out`` (blocks,) float64 [1/m²].
    """
    cx, cy, cz = centre[0], centre[1], centre[2]
    for b in range(tmean.size):
        if not math.isfinite(latency[b]):
            out[b] = np.nan
            continue
        lat = filled[b]
        d2 = _block_distance2(tmean[b], lat, phase_even[b], phase_odd[b], ray_a[b],
                              ray_b[b], ray_x[b], ray_y[b], cx, cy, cz, scan_start_us,
                              line_period_us, lines, line_centre, line_focal, alpha, beta)
        inverse_current = max((lat - law_offset) / law_coeff, 0.0) \
            if lat > law_offset else 0.0
        out[b] = inverse_current / max(d2, 1e-6)


@_jit
def upsample_rows_x(values, block, width, out):
    """Upsample each block row along x: the first half of :func:`upsample_blocks`.

    ``values`` (nby, nbx) float64 → ``out`` (nby, width) float64, the same arithmetic.
    """
    nby, nbx = values.shape
    for x in range(width):
        x0, x1, wx = _upsample_tap(x, block, nbx)
        for by in range(nby):
            out[by, x] = values[by, x0] * (1.0 - wx) + values[by, x1] * wx


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _blend_rows(top, bottom, wy, out):
    """``out = top · (1 − wy) + bottom · wy`` (float64 → float32), as :func:`upsample_blocks`."""
    for x in range(out.size):
        out[x] = top[x] * (1.0 - wy) + bottom[x] * wy


@_jit
def upsample_blocks(values, block, out):
    """Bilinear upsampling of a block grid into ``out`` (H, W) float32 (numpy path's rule).

    Block centres at ``b·block + (block − 1)/2`` px, edges held (OpenCV's ``INTER_LINEAR``
    for an integer scale); weights and sums in float64, one rounding to float32.
    """
    nby = values.shape[0]
    height, width = out.shape
    rows = np.empty((nby, width), np.float64)     # each block row upsampled along x
    upsample_rows_x(values, block, width, rows)
    for y in range(height):
        y0, y1, wy = _upsample_tap(y, block, nby)
        _blend_rows(rows[y0], rows[y1], wy, out[y])


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _upsample_tap(i, block, cells):
    """Return ``(lower cell, upper cell, weight of the upper)`` of pixel ``i``."""
    f = (i + 0.5) / block - 0.5
    lo = int(np.floor(f))
    w = f - lo
    if lo < 0:
        return 0, 0, 0.0
    if lo >= cells - 1:
        return cells - 1, cells - 1, 0.0
    return lo, lo + 1, w
