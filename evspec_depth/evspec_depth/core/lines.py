"""Projector line of every pixel from its latency-corrected scan time, and its refinement.

- :func:`decode_lines`: the integer line — for each parity the pass ``k`` with
  ``start(k) + phase_parity(u, v) = t − L(u, v)``; the nearer of the two wins. Only the
  integer is precise: the fraction of ``line_index_from_time`` encodes the position along
  the line, not across it (DESIGN §4).
- :func:`refine_lines`: the sub-line position. A camera pixel spans ≈ 1.1 projector lines
  along a column, so along a column the integer lines are the rounding of a smooth ramp at
  a slope that is not a whole number: the rounding errors dither and a local least-squares
  line through ±``half_window`` rows of the same surface (a *run*: neighbours within
  ``jump`` lines) recovers the fractional line to a few hundredths of a line. A second fit
  without the pixels more than ``reject`` lines off corrects isolated off-by-one decodes
  (close passes at the ends of a bidirectional line).
- :func:`lateral_refine`: the sub-line fit across the row, after the column fit. Along
  a row the light planes' lines barely move (< 0.03 lines per column on a frontal
  surface), so the column fits of the same surface within ±``half_px`` columns in the
  pixel's row measure the same line with independent rounding and timing errors: their
  mean (those within ``tolerance_lines`` of the pixel's own) is the pixel's line.
- :func:`enforce_latency_floor`: a pixel whose implied latency at its line lies below
  the latency floor takes the line before (the decode's latency was too short by more
  than half a line period).
- :func:`support_count`: 8-neighbours on the same surface, the outlier filter's input (a
  background-activity event decodes to a random line and has none).
- :func:`surface_support_filter`: the outlier filter's second test, after the fit:
  8-neighbours within a line of the line they would show at the pixel's depth (a 1 px
  wire pixel decoded lines late beside the wire's right ones has none).
"""

import numpy as np

from . import geometry as geo
from .backend import numba_kernels, resolve_backend


def _nearest_pass_numpy(tc, phase_even, phase_odd, g):
    """(line float, residual) of the nearest pass, uniform line starts (as the kernel)."""
    inv = 1.0 / g.line_period_us
    ke = 2.0 * np.floor((tc - phase_even - g.scan_start_us) * inv * 0.5 + 0.5)
    ko = 2.0 * np.floor(((tc - phase_odd - g.scan_start_us) * inv - 1.0) * 0.5 + 0.5) + 1.0
    re = tc - (g.scan_start_us + ke * g.line_period_us + phase_even)
    ro = tc - (g.scan_start_us + ko * g.line_period_us + phase_odd)
    even = np.abs(re) <= np.abs(ro)
    return np.where(even, ke, ko), np.where(even, re, ro)


def _line_depth_numpy(line, g, sel=(slice(None),)):
    b = (np.asarray(line, np.float64) - g.line_centre) / g.line_focal
    with np.errstate(divide='ignore', invalid='ignore'):
        z = (g.coef_alpha + g.coef_beta * b) / (g.ray_a[sel] + g.ray_b[sel] * b)
    return np.where(np.isfinite(z) & (z > 0), z, np.nan)


def _finish_decode(tv, k, r, g, sel=(slice(None),)):
    """Apply the line-start table, validity; → (line int64 (-1), residual, depth)."""
    inside = (k >= 0) & (k < g.lines)
    if not g.uniform_starts:
        ki = np.clip(k, 0, g.lines - 1).astype(np.int64)
        r = r + (g.scan_start_us + k * g.line_period_us) - g.line_start_us[ki]
    ok = np.isfinite(tv) & inside & (np.abs(r) <= g.line_period_us)
    line = np.where(ok, k, -1).astype(np.int64)
    return line, np.where(ok, r, np.nan), np.where(ok, _line_depth_numpy(k, g, sel), np.nan)


def _law_latency(prior, d2, inverse_q, fallback):
    x = d2 * inverse_q
    lat = np.full(np.shape(x), prior.offset_us)
    power = np.ones_like(lat)
    for c in prior.coeffs:
        power = power * x
        lat = lat + c * power
    return np.where(np.isfinite(lat), lat, fallback)


def decode_lines(tmap, latency_us, geometry, inverse_reflectance=None, prior=None,
                 backend=None):
    """Return ``(line int32, residual float32 [µs], depth float32 [m])``, all (H, W).

    -1 / NaN = none; ``depth`` is that of the integer line (input of the layer split).
    ``latency_us`` (H, W): the block latency field. With ``inverse_reflectance`` (H, W)
    [1/m²] and the :class:`~.latency_field.LatencyPrior` ``prior`` each pixel's latency is
    the time-map law at its own distance: a first decode with the block latency gives the
    pixel's squared distance ``d²`` to the projector, then ``I = 1 / (d² · inverse_q)``.
    """
    height, width = tmap.shape
    out_line = np.empty((height, width), np.int32)
    out_resid = np.empty((height, width), np.float32)
    out_depth = np.empty((height, width), np.float32)
    g = geometry
    correct = inverse_reflectance is not None and prior is not None
    simple_law = not correct or len(prior.coeffs) <= 1
    if resolve_backend(backend) == 'numba' and simple_law and g.uniform_starts:
        empty = np.zeros((0, 0), np.float32)
        numba_kernels().decode_lines(
            tmap, latency_us, inverse_reflectance if correct else empty,
            float(prior.offset_us) if correct else 0.0,
            float(prior.coeffs[0]) if correct and prior.coeffs else 0.0,
            g.phase_even_us, g.phase_odd_us, g.scan_start_us, g.line_period_us,
            int(g.lines), g.line_centre, g.line_focal, g.coef_alpha, g.coef_beta, g.ray_a,
            g.ray_b, g.ray_norm2, g.ray_dot_centre, g.centre_norm2, out_line, out_resid,
            out_depth)
        return out_line, out_resid, out_depth
    tv = tmap.astype(np.float64)
    pe = g.phase_even_us.astype(np.float64)
    po = g.phase_odd_us.astype(np.float64)
    with np.errstate(invalid='ignore'):
        k, r = _nearest_pass_numpy(tv - latency_us, pe, po, g)
        if correct:
            z = _line_depth_numpy(k, g)
            d2 = z * z * g.ray_norm2 - 2.0 * z * g.ray_dot_centre + g.centre_norm2
            lat = _law_latency(prior, d2, inverse_reflectance, latency_us)
            k2, r2 = _nearest_pass_numpy(tv - lat, pe, po, g)
            use = np.isfinite(z)
            k, r = np.where(use, k2, k), np.where(use, r2, r)
        line, resid, depth = _finish_decode(tv, k, r, g)
    out_line[:] = line
    out_resid[:] = resid
    out_depth[:] = depth
    return out_line, out_resid, out_depth


def redecode_layer(tmap, depth, line, resid, layer, geometry, block, prior, backend=None,
                   floor_tolerance_us=None, layer_pixels=None):
    """Decode again the pixels of each block's second depth layer with that layer's latency.

    ``layer``: :class:`~.latency_field.LayerField`. Updates ``line``, ``resid`` and
    ``depth`` in place; returns how many pixels changed line. ``floor_tolerance_us`` (not
    None): the redecoded pixels then take the latency floor (:func:`enforce_latency_floor`).
    ``layer_pixels`` ((H, W) uint8 or None): set to 1 at every pixel decoded again.
    """
    from .latency_field import INVERSE_DEPTH_BIN
    g = geometry
    nbx = -(-g.width // block)
    coeffs = np.asarray(prior.coeffs, np.float64)
    if resolve_backend(backend) == 'numba':
        return int(numba_kernels().redecode_layer(
            tmap, depth, line, resid, int(block), int(nbx), layer.bin, layer.latency_us,
            layer.inverse_reflectance, INVERSE_DEPTH_BIN, float(prior.offset_us), coeffs,
            g.phase_even_us, g.phase_odd_us, g.line_start_us, g.uniform_starts,
            g.scan_start_us, g.line_period_us, g.line_centre, g.line_focal, g.coef_alpha,
            g.coef_beta, g.ray_a, g.ray_b, g.ray_norm2, g.ray_dot_centre, g.centre_norm2,
            floor_tolerance_us is not None, float(prior.reflectance_max),
            float(floor_tolerance_us or 0.0),
            layer_pixels if layer_pixels is not None else np.zeros((0, 0), np.uint8)))
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    b = (v // block) * nbx + u // block
    target = layer.bin[b]
    lat = layer.latency_us[b]
    zb = (1.0 / depth[v, u] / INVERSE_DEPTH_BIN).astype(np.int64)
    keep = (target >= 0) & np.isfinite(lat) & (np.abs(zb - target) <= 1)
    v, u, b, lat = v[keep], u[keep], b[keep], lat[keep]
    sel = (v, u)
    z = depth[sel].astype(np.float64)
    iq = layer.inverse_reflectance[b]
    if coeffs.size:
        d2 = z * z * g.ray_norm2[sel] - 2.0 * z * g.ray_dot_centre[sel] + g.centre_norm2
        lat = np.where(np.isfinite(iq), _law_latency(prior, d2, np.nan_to_num(iq), lat), lat)
    tv = tmap[sel].astype(np.float64)
    k, r = _nearest_pass_numpy(tv - lat, g.phase_even_us[sel].astype(np.float64),
                               g.phase_odd_us[sel].astype(np.float64), g)
    new_line, new_resid, new_depth = _finish_decode(tv, k, r, g, sel)
    ok = new_line >= 0
    v, u = v[ok], u[ok]
    if layer_pixels is not None:
        layer_pixels[v, u] = 1
    before = line[v, u].copy()
    line[v, u] = new_line[ok]
    resid[v, u] = new_resid[ok]
    depth[v, u] = new_depth[ok]
    if floor_tolerance_us is not None:
        _floor_numpy(tmap, line, resid, depth, g, prior, floor_tolerance_us, None, v, u)
    return int(np.count_nonzero(line[v, u] != before))


def enforce_latency_floor(tmap, line, resid, depth, geometry, prior, tolerance_us,
                          gate=None, backend=None, screened=None):
    """Move pixels decoded a pass too late back to the latest line their time allows.

    A pixel's implied latency at its line ``k`` is ``t − pass(k)``; no surface fires
    earlier than the latency floor ``prior.floor_us(d²)`` at its squared projector
    distance (the brightest surface the prior allows, facing the projector). Where the
    implied latency lies more than ``tolerance_us`` below it, pass ``k`` cannot have fired
    the pixel: it takes ``k − 1`` (one pass earlier, a longer latency), and so on while
    the test fails (where the two parities' passes nearly coincide one step gains little).
    That is where the decode's latency was short by more than half a line period: grazing
    wire edges, the second surface of a layer block. ``tolerance_us`` covers the timing
    jitter of the brightest pixels (the rig's ``0.5 + 0.1 × excess`` µs: 0.7 µs at 1 m,
    so 2 µs is 3 σ). ``line`` (int32), ``resid`` [µs] and ``depth`` [m] (float32, NaN
    none) are updated in place; a line without a positive depth is not taken. ``gate``
    (uint8, optional): set to 1 where a pixel moved (the envelope then examines it).
    ``screened`` (numba path, optional): ``(flags (H, W) uint8, counts (H,) int32)``, the
    kernel's float32 screen already made by the decode (``decode_lines_split``).
    Returns how many pixels moved.
    """
    g = geometry
    coeffs = np.asarray(prior.coeffs, np.float64)
    if resolve_backend(backend) == 'numba' and g.uniform_starts and coeffs.size <= 3:
        return int(numba_kernels().enforce_latency_floor(
            tmap, line, resid, depth, g.phase_even_us, g.phase_odd_us, g.line_start_us,
            g.scan_start_us, g.line_period_us, g.ray_a, g.ray_b, g.line_centre,
            g.line_focal, g.coef_alpha, g.coef_beta, g.ray_norm2, g.ray_dot_centre,
            g.centre_norm2, float(prior.offset_us), coeffs, float(prior.reflectance_max),
            float(tolerance_us), gate if gate is not None else np.zeros((0, 0), np.uint8),
            np.empty(g.width, np.uint8),
            *(screened if screened is not None else (np.zeros((0, 0), np.uint8),
                                                     np.zeros(0, np.int32)))))
    v, u = np.nonzero((line >= 1) & (depth > 0))
    return _floor_numpy(tmap, line, resid, depth, g, prior, tolerance_us, gate, v, u)


def _floor_numpy(tmap, line, resid, depth, g, prior, tolerance_us, gate, v, u):
    """:func:`enforce_latency_floor` on the pixels ``(v, u)`` (numpy)."""
    start = line[v, u].astype(np.int64)
    k = start.copy()
    z = depth[v, u].astype(np.float64)
    t = tmap[v, u].astype(np.float64)
    pe = g.phase_even_us[v, u].astype(np.float64)
    po = g.phase_odd_us[v, u].astype(np.float64)
    n2 = g.ray_norm2[v, u].astype(np.float64)
    dc = g.ray_dot_centre[v, u].astype(np.float64)
    active = (k >= 1) & (z > 0)
    while active.any():
        i = np.flatnonzero(active)
        implied = t[i] - (g.line_start_us[k[i]] + np.where(k[i] % 2 == 1, po[i], pe[i]))
        d2 = z[i] * z[i] * n2[i] - 2.0 * z[i] * dc[i] + g.centre_norm2
        below = (k[i] >= 1) & (implied < prior.floor_us(d2) - tolerance_us)
        i = i[below]
        zn = _line_depth_numpy(k[i] - 1, g, (v[i], u[i]))
        step = np.isfinite(zn)
        active[:] = False
        i, zn = i[step], zn[step]
        k[i] -= 1
        z[i] = zn.astype(np.float32)     # the stored depth, as the kernel tests it
        active[i] = True
    moved = k != start
    v, u, k, start, z = v[moved], u[moved], k[moved], start[moved], z[moved]
    pe, po = pe[moved], po[moved]
    resid[v, u] = (resid[v, u] + (g.line_start_us[start] + np.where(start % 2 == 1, po, pe))
                   - (g.line_start_us[k] + np.where(k % 2 == 1, po, pe)))
    line[v, u] = k
    depth[v, u] = z
    if gate is not None:
        gate[v, u] = 1
    return int(v.size)


def _column_fit_numpy(line, weight, run_start, run_end, half):
    height, width = line.shape
    v = np.arange(height, dtype=np.float64)[:, None] * np.ones((1, width))
    k = np.where(line >= 0, line, 0).astype(np.float64)
    sums = {}
    for name, values in (('1', weight), ('v', weight * v), ('vv', weight * v * v),
                         ('k', weight * k), ('vk', weight * v * k)):
        c = np.zeros((height + 1, width))
        np.cumsum(values, axis=0, out=c[1:])
        sums[name] = c
    rows = np.arange(height)[:, None]
    lo = np.maximum(rows - half, run_start)
    hi = np.minimum(rows + half, run_end) + 1
    cols = np.broadcast_to(np.arange(width)[None, :], (height, width))
    g = {n: s[hi, cols] - s[lo, cols] for n, s in sums.items()}
    c = g['1']
    with np.errstate(divide='ignore', invalid='ignore'):
        mv = g['v'] / c
        mk = g['k'] / c
        cvv = g['vv'] - c * mv * mv
        cvk = g['vk'] - c * mv * mk
        slope = np.where(cvv > 1e-6, cvk / cvv, 0.0)
        fit = mk + slope * (v - mv)
    return np.where(c >= 2.5, fit, np.nan)


def refine_lines(line, half_window=5, jump=3, reject=0.75, backend=None):
    """Return the fractional line (H, W) float32 of the robust column fits.

    ``line``: (H, W) int32 integer lines (-1 = none). NaN where a pixel's run along its
    column is shorter than 3 rows (the caller keeps the integer line there).
    """
    height, width = line.shape
    out = np.empty((height, width), np.float32)
    if resolve_backend(backend) == 'numba':
        numba_kernels().refine_columns(np.ascontiguousarray(line), int(half_window), int(jump),
                                       float(reject), out)
        return out
    valid = line >= 0
    brk = np.ones(line.shape, bool)
    brk[1:] = ~(valid[1:] & valid[:-1] & (np.abs(np.diff(line, axis=0)) <= jump))
    rows = np.arange(height)[:, None] * np.ones((1, width), np.int64)
    run_start = np.maximum.accumulate(np.where(brk, rows, 0), axis=0)
    ends = np.zeros(line.shape, bool)
    ends[:-1] = brk[1:]
    ends[-1] = True
    run_end = np.minimum.accumulate(np.where(ends, rows, height)[::-1], axis=0)[::-1]
    run_len = run_end - run_start + 1
    weight = valid.astype(np.float64)
    fit = _column_fit_numpy(line, weight, run_start, run_end, int(half_window))
    off = valid & np.isfinite(fit) & (np.abs(line - fit) > reject)
    # a run refits only if one of its pixels was rejected (the kernel's rule)
    if off.any():
        run_id = np.cumsum(brk.T.ravel()).reshape(width, height).T
        flagged = np.zeros(run_id.max() + 1, bool)
        flagged[run_id[off]] = True
        weight2 = np.where(off, 0.0, weight)
        fit2 = _column_fit_numpy(line, weight2, run_start, run_end, int(half_window))
        fit = np.where(flagged[run_id], fit2, fit)
    fit = np.where(valid & (run_len >= 3), fit, np.nan)
    out[:] = fit
    return out


def support_count(line, jump=3, backend=None):
    """Return (H, W) uint8: 8-neighbours whose integer line is within ``jump`` lines."""
    out = np.empty(line.shape, np.uint8)
    if resolve_backend(backend) == 'numba':
        numba_kernels().support_count(np.ascontiguousarray(line), int(jump), out)
        return out
    valid = line >= 0
    padded = np.pad(line, 1, constant_values=-1)
    count = np.zeros(line.shape, np.int32)
    height, width = line.shape
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == 0 and du == 0:
                continue
            nb = padded[1 + dv:1 + dv + height, 1 + du:1 + du + width]
            count += (nb >= 0) & (np.abs(nb - line) <= jump)
    out[:] = np.where(valid, count, 0)
    return out


def line_row_slope(geometry, depth_m=1.0):
    """Lines per camera row at ``depth_m`` (H, W) float32: the climb of a frontal surface.

    Central differences of :func:`.surface_envelope.line_at_depth` (one-sided at the
    first and last rows); 0.93–1.38 on the portable rig, within ±0.05 of it over 0.3–2 m.
    """
    from .surface_envelope import line_at_depth
    line = line_at_depth(geometry, np.full(geometry.shape, float(depth_m)))
    slope = np.gradient(line, axis=0)
    return np.ascontiguousarray(np.nan_to_num(slope, nan=0.0), np.float32)


def lateral_refine(line, depth, geometry, half_px, tolerance_lines, min_depth_m,
                   max_depth_m, backend=None):
    """Average each pixel's fractional line over its row's neighbours on its surface.

    The neighbours ``u − half_px … u + half_px`` in the pixel's row whose line is within
    ``tolerance_lines`` of the pixel's own ``ℓ``: ``ℓ + Σ (ℓ_j − ℓ) / (n + 1)`` in
    float32, the differences summed from the leftmost column to the rightmost (bit for
    bit the numba kernel's mean); the depth is triangulated again from the mean.
    ``line`` / ``depth`` (H, W) float32 [lines, m], NaN = none, changed in place; every
    pixel reads the lines before the pass. A pixel whose new depth leaves
    ``[min_depth_m, max_depth_m]`` is dropped (NaN). Returns the pixels dropped.
    """
    if resolve_backend(backend) == 'numba':
        return _lateral_rows(line, depth, geometry, half_px, tolerance_lines, min_depth_m,
                             max_depth_m, 0, line.shape[0])
    width = line.shape[1]
    tol = np.float32(tolerance_lines)
    padded = np.pad(line, ((0, 0), (half_px, half_px)), constant_values=np.nan)
    have = np.isfinite(line)
    total = np.zeros(line.shape, np.float32)
    count = have.astype(np.float32)
    with np.errstate(invalid='ignore'):
        for du in range(-half_px, half_px + 1):
            if du:
                diff = padded[:, half_px + du:half_px + du + width] - line
                near = np.abs(diff) <= tol
                total += np.where(near, diff, np.float32(0.0))
                count += near
        mean = np.where(have, line + total / count, np.nan).astype(np.float32)
    z = geo.depth_from_line(geometry, mean)
    with np.errstate(invalid='ignore'):
        keep = have & (z >= min_depth_m) & (z <= max_depth_m)
    line[:] = np.where(keep, mean, np.nan)
    depth[:] = np.where(keep, z, np.nan)
    return int(np.count_nonzero(have & ~keep))


def surface_support_filter(line, depth, row_slope, tolerance_lines, min_support,
                           backend=None):
    """Drop pixels with fewer than ``min_support`` 8-neighbours on their own surface.

    A neighbour ``dv`` rows away counts when its line is within ``tolerance_lines`` of
    ``ℓ + dv · row_slope`` — to first order the line it would show at the pixel's depth
    (``row_slope`` from :func:`line_row_slope`; the column step, < 0.03 lines, is left
    out). :func:`support_count` compares integer lines within ``jump`` (3) lines, blind to
    the ≈ 1.1 lines per row a surface climbs along a column; this test follows it, so a
    1 px wire pixel decoded 2–4 lines late (a dim, mixed pixel beside its correctly
    decoded wire neighbours) finds no support. ``line`` / ``depth`` (H, W) float32
    [lines, m], NaN = none, filtered in place; every pixel is tested on the unfiltered
    lines. Returns the number of pixels dropped.
    """
    if resolve_backend(backend) == 'numba':
        return int(numba_kernels().surface_support_rows(
            line, depth, line, depth, row_slope, float(tolerance_lines), int(min_support), 0,
            line.shape[0], True))
    tol = np.float32(tolerance_lines)
    height, width = line.shape
    padded = np.pad(line, 1, constant_values=np.nan)
    count = np.zeros(line.shape, np.int32)
    with np.errstate(invalid='ignore'):
        for dv in (-1, 0, 1):
            expected = line + row_slope * np.float32(dv) if dv else line
            for du in (-1, 0, 1):
                if dv or du:
                    nb = padded[1 + dv:1 + dv + height, 1 + du:1 + du + width]
                    count += np.abs(nb - expected) <= tol
    weak = np.isfinite(line) & (count < min_support)
    line[weak] = np.nan
    depth[weak] = np.nan
    return int(np.count_nonzero(weak))


def _lateral_rows(line, depth, geometry, half_px, tolerance_lines, min_depth_m, max_depth_m,
                  first, stop):
    g = geometry
    return int(numba_kernels().lateral_refine(
        line, depth, int(half_px), float(tolerance_lines), bool(g.analytic), g.line_centre,
        g.line_focal, g.coef_alpha, g.coef_beta, g.ray_a, g.ray_b, g.ray_x, g.ray_y,
        g.plane_normal, g.plane_offset, g.plane_table_steps, float(min_depth_m),
        float(max_depth_m), int(first), int(stop)))


def surface_lateral_rows(line, depth, geometry, row_slope, surface_tolerance_lines,
                         min_support, half_px, tolerance_lines, min_depth_m, max_depth_m,
                         out=None, rows=None, backend=None):
    """:func:`surface_support_filter` then :func:`lateral_refine`, over rows with numba.

    The same pixels and counts as the two functions one after the other (``min_support``
    0: no filter, ``row_slope`` may be None; ``half_px`` 0: no mean, ``geometry`` may be
    None). ``out``: ``(line, depth)`` (H, W) float32 the rows go to (default in place);
    ``rows``: ``(first, stop)`` (default all; a first row > 0 only into ``out``: the
    filter reads the unfiltered row above) — both numba only. Two row loops, the
    filter's then the mean's (one loop doing both ran 1.07–1.29× slower: more arrays
    streamed at once). Returns ``(filtered, dropped by the mean)`` in those rows.
    """
    if resolve_backend(backend) != 'numba':
        if out is not None or rows is not None:
            raise ValueError('the numpy path filters the whole image in place')
        filtered = surface_support_filter(line, depth, row_slope, surface_tolerance_lines,
                                          min_support, 'numpy') if min_support > 0 else 0
        dropped = lateral_refine(line, depth, geometry, half_px, tolerance_lines,
                                 min_depth_m, max_depth_m, 'numpy') if half_px > 0 else 0
        return filtered, dropped
    dst_line, dst_depth = (line, depth) if out is None else out
    first, stop = (0, line.shape[0]) if rows is None else rows
    in_place = dst_line is line
    if first > 0 and in_place:
        raise ValueError('in place, the rows must start at row 0')
    filtered = 0
    if min_support > 0:
        filtered = int(numba_kernels().surface_support_rows(
            line, depth, dst_line, dst_depth, row_slope, float(surface_tolerance_lines),
            int(min_support), int(first), int(stop), in_place))
    elif not in_place:
        dst_line[first:stop] = line[first:stop]
        dst_depth[first:stop] = depth[first:stop]
    dropped = 0
    if half_px > 0:
        dropped = _lateral_rows(dst_line, dst_depth, geometry, half_px, tolerance_lines,
                                min_depth_m, max_depth_m, first, stop)
    return filtered, dropped
