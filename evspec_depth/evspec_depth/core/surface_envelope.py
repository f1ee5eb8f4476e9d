"""Lower-envelope re-decode: pull late-decoded pixels back onto their surface.

Why: a pixel's latency is ``a + c / I`` with ``I ∝ R cosθ / d²``. Inside one surface of
one reflectance the facing pixels (cosθ ≈ 1) fire earliest; that is the latency the block
and layer votes find (their histogram peak). Pixels of the same surface seen at grazing
incidence (the flanks of a dark twig: cosθ 0.2–0.5) are later by tens of µs — one or more
line periods — so decoded with the surface's latency they land on a line ``m ≥ 1`` too
*high* (the decode takes ``t − L`` later than the true pass). The error is one-sided: a
latency can be underestimated by the facing value, never overestimated.

So the true line of pixel ``i`` is near the *lower envelope* of what its neighbours on the
same surface say: for every neighbour ``j`` within ``radius`` px whose depth is within
``rel_tol`` of the pixel's own (the same layer, not the wall 0.6 m behind), the line that
pixel ``i`` would see at ``z_j`` (``line_at_depth``, closed form of the light planes) is a
candidate; the ``quantile``-th smallest candidate is the reference. A pixel more than
``threshold`` lines above its reference takes the rounded reference. Applied ``iterations``
times (Jacobi: every pass reads the previous pass), so the correction spreads across the
flank of a surface.

Physics gate: a move must be possible for a surface whose facing latency is the pixel's
latency at its current line, ``L_now`` (the decode put it there): the latency at the new
line, ``L_new = t − pass(new)``, must satisfy ``(L_new − a) · cos_min ≤ L_now − a``
(``a``: the law's offset; ``cos_min``: the most grazing incidence that still fires). A bright
wire (``L_now − a`` ≈ 4 µs) can then move at most one line, a dark twig (≈ 25 µs) five or
six — a wire crossing another wire at a similar depth is not pulled onto it.

Surface gate: ``L_now`` carries the decode's rounding (the nearest pass leaves up to half a
line period, 9 µs, either way) and every earlier move, so on a dark surface whose facing
excess ``L − a`` is ≈ 14 µs a flank pixel left at an excess of 1–5 µs could never move,
though its true line lies four or five lines below (grazing bark at cos θ 0.2–0.4).
With ``surface_quantile`` the gate's facing latency is the larger of ``L_now`` and the
``surface_quantile``-th of its same-surface window neighbours' latencies at their own
lines — what the surface says its facing pixels fire at; a bright wire's neighbours on
the wire say ≈ 4 µs, so it is not pulled onto a crossing wire. On a surface's edge (an
8-neighbour off it) the quantile is taken over the neighbours the move joins (at or
below the new line) when there are at least :data:`SURFACE_JOIN_MIN`: both edges of a
twig 3 px wide fire late, and they would be two thirds of its window (section "Surface
gate" of doc/measurements.md). It can only let more moves pass than ``L_now`` alone.

Edge screen: the window is read only for suspects — an 8-neighbour on the surface says
more than the threshold below. On a round twig's flank the lines climb one per pixel
towards the edge, so an edge pixel two lines above its window's reference may have no
8-neighbour more than 1.0–1.1 lines below; with ``edge_screen`` an edge pixel (an
8-neighbour off its surface) is a suspect from :data:`EDGE_SCREEN_LINES`. The move
itself is decided by the window as for every pixel.

Near rule: a thin object's pixel (one the layer split decoded again, ``near_mask``) only
``near_threshold`` (1.0) to ``threshold`` (1.2) lines above its reference moves too, under
a stricter gate, ``near_cos_min`` (0.3) for ``cos_min``: the flanks of dark bark one line
late lie there, but so do pixels of a wall decoded right whose rounding and relief, or an
outlier block's field, put them a line over their neighbours' — on walls the rule cost
more than it gave, and on bright surfaces the gate refuses it (:data:`NEAR_COS_MIN`).

Cost: the window is visited only for *suspect* pixels — some 8-neighbour on the same
surface says more than its threshold below; smooth surfaces decoded right have none.
After the first pass (numba path) only pixels within ``radius`` of a pixel that moved are
visited: every other pixel reads exactly what it read before, so its answer (stay) is
the same. Of those, only the previous pass's suspects and the pixels next to a move: the
suspect test reads the 8-neighbours only, so any other pixel is still no suspect.
"""

import numpy as np

from .backend import numba_kernels, resolve_backend

RADIUS_PX = 3
QUANTILE = 0.15
THRESHOLD_LINES = 1.2
NEAR_THRESHOLD_LINES = 1.0
NEAR_COS_MIN = 0.3
"""The near rule (module doc): a layer pixel only 1.0–1.2 lines above its reference moves
where the law allows the new line at cos θ ≥ 0.3 (a dark pixel: a latency excess ≥ 7.7 µs
at its current line), not at ``COS_MIN``. Five seeds (session 19, ``depth_eval``): branch
1 m 0.647 → 0.562 cm (bright 0.577 → 0.465), its twigs' completeness 0.74 → 0.82, the
other cells as before. The same rule for every pixel gave the branch 0.538 / 0.450 but
moved wall pixels decoded right (branch 1 m, all lit pixels 0.522 → 0.564 cm) and the
plane's outlier blocks; at 0.2 / 0.4 for 0.3 the wires at 1 m lost / the branch lost
(doc/measurements.md, "Near rule")."""
REL_TOL = 0.1
"""Same surface: depths within 10 % (a flank 5 lines late at 1 m is ≈ 8 % off). 0.2
let the globe's back wires and the canopy's farther leaves pull pixels onto their lines
(session 10 sweep: doc/measurements.md, "Per-pixel latency floor")."""
MIN_COUNT = 5
ITERATIONS = 2
"""Jacobi passes (``DepthConfig.envelope_passes``). Session 23, with the surface gate and
the edge screen, branch 1 m over seeds 0–4 / held-out seeds 5–9 [cm]: 2 passes 0.306 /
0.286 (bright 0.308 / 0.315), 3 passes 0.299 / 0.277 (0.295 / 0.302), 4 passes 0.305 /
0.272 (–/ 0.298) — but the canopy sample with 3 passes: per-pixel RMSE 1.95 → 2.03 cm,
at ``reflectance_max`` 0.15 1.65 → 1.88 cm, +13 ms a scan; so 2 (doc/measurements.md,
"Surface gate")."""
COS_MIN = 0.15
SURFACE_QUANTILE = 0.25
"""The surface gate (module doc): the gate's facing latency is at least this quantile
(rank ``floor(q · (n − 1))``) of the same-surface window neighbours' latencies at their
lines (negative: the pixel's own only). Session 23, branch at 1 m, seeds 0–2, 300 lx:
0.443 → 0.339 cm with the 25th percentile; the 10th gave 0.391 (a neighbour a line late
reads as a bright one), the 50th and 75th as good on the branch but the wire lamp
0.298 → 0.303 / 0.324 (doc/measurements.md, "Surface gate")."""
EDGE_SCREEN_LINES = 0.5
"""The edge screen (module doc): a pixel on its surface's edge is visited where a
same-surface 8-neighbour says more than this many lines below (the far threshold, 1.2,
elsewhere). Session 23, five seeds, 1 m: branch 0.334 → 0.306 cm (bright 0.328 → 0.308),
the same for any value in 0.4–0.8; for every pixel at 0.9 the statue at 1 m read 0.140
→ 0.151 (doc/measurements.md, "Surface gate")."""
SURFACE_JOIN_MIN = 3
"""Neighbours at or below an edge pixel's new line that the surface gate takes alone.
Session 23, five seeds, 1 m: branch 0.380 → 0.334 cm (bright 0.332 → 0.328), the wires
within ±0.001; the same for every pixel, not only edges, moved the wire lamp's wooden
stand (decoded a line high) a line too low: bright 0.294 → 0.302."""
_NO_GATE = np.zeros((0, 0), np.uint8)


def line_at_depth(geometry, depth, sel=(slice(None),)):
    """Fractional line that lights pixel(s) ``sel`` at ``depth`` [m] (closed form).

    Inverse of ``Z = (α + β b)/(A + B b)``: ``b = (α − Z A)/(Z B − β)``,
    ``ℓ = c + f b``; NaN where undefined.
    """
    g = geometry
    z = np.asarray(depth, np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        b = (g.coef_alpha - z * g.ray_a[sel]) / (z * g.ray_b[sel] - g.coef_beta)
    return g.line_centre + g.line_focal * b


def _same_surface(zi, zj, rel_tol):
    with np.errstate(divide='ignore', invalid='ignore'):
        return np.isfinite(zj) & (zj > 0) & (np.abs(zi / zj - 1.0) < rel_tol)


def _pass_time_numpy(g, line, sel):
    k = np.asarray(line, np.int64)
    phase = np.where(k % 2 == 1, g.phase_odd_us[sel], g.phase_even_us[sel])
    return g.line_start_us[k] + phase.astype(np.float64)


def _surface_excess_numpy(line, depth, tmap, g, vi, ui, zi, new, edge, radius, rel_tol,
                          law_offset, quantile):
    """Return the surface gate's facing latency excess of pixels ``(vi, ui)`` (−inf: none).

    The ``quantile``-th (rank ``floor(q · (n − 1))``) of ``t_j − pass(ℓ_j) − a`` over the
    window's other pixels with a line and a depth on the same surface as ``zi``; for an
    ``edge`` pixel (an 8-neighbour outside the image, without a line or off its surface)
    with at least :data:`SURFACE_JOIN_MIN` of them at or below its new line ``new`` (the
    line it would see at their depth, rounded), over those only (module doc).
    """
    height, width = line.shape
    cells = (2 * radius + 1) ** 2 - 1
    every = np.full((vi.size, cells), np.nan)
    joined = np.full((vi.size, cells), np.nan)
    n = 0
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            if dv == 0 and du == 0:
                continue
            y, x = vi + dv, ui + du
            inside = (y >= 0) & (y < height) & (x >= 0) & (x < width)
            rows = np.nonzero(inside)[0]
            y, x = y[inside], x[inside]
            k = line[y, x].astype(np.int64)
            zj = depth[y, x].astype(np.float64)
            ok = (k >= 0) & _same_surface(zi[inside], zj, rel_tol)
            excess = tmap[y, x].astype(np.float64) - _pass_time_numpy(
                g, np.where(ok, k, 0), (y, x)) - law_offset
            every[rows, n] = np.where(ok, excess, np.nan)
            with np.errstate(invalid='ignore'):
                below = np.floor(line_at_depth(g, zj, (vi[inside], ui[inside])) + 0.5) \
                    <= new[inside]
            joined[rows, n] = np.where(ok & below & edge[inside], excess, np.nan)
            n += 1
    use_joined = np.count_nonzero(~np.isnan(joined), axis=1) >= SURFACE_JOIN_MIN
    values = np.where(use_joined[:, None], joined, every)
    values.sort(axis=1)                     # NaN last
    count = np.count_nonzero(~np.isnan(values), axis=1)
    rank = np.floor(quantile * np.maximum(count - 1, 0)).astype(np.int64)
    picked = values[np.arange(vi.size), np.minimum(rank, cells - 1)]
    return np.where(count > 0, picked, -np.inf)


def _envelope_pass_numpy(line, depth, tmap, g, radius, quantile, threshold, rel_tol,
                         min_count, law_offset, cos_min, near_threshold, near_cos_min,
                         near_mask, surface_quantile=-1.0, edge_screen=-1.0):
    height, width = line.shape
    valid = (line >= 0) & np.isfinite(depth) & (depth > 0)
    z = np.where(valid, depth, np.nan).astype(np.float64)
    pad = np.pad(z, radius, constant_values=np.nan)
    vi, ui = np.nonzero(valid)
    zi = z[vi, ui]
    li = line[vi, ui].astype(np.float64)
    # per pixel the near threshold for a near-mask pixel whose near gate lets it move one
    # line down, else the far one
    near = np.zeros(vi.size, bool)
    if near_mask is not None and near_threshold < threshold:
        t = tmap[vi, ui].astype(np.float64)
        excess_now = t - _pass_time_numpy(g, li, (vi, ui)) - law_offset
        excess_down = t - _pass_time_numpy(g, np.maximum(li - 1, 0), (vi, ui)) - law_offset
        near = (near_mask[vi, ui] != 0) & (li >= 1) & (excess_now > 0) & (
            excess_down * near_cos_min <= excess_now)
    far = threshold
    threshold = np.where(near, near_threshold, far)
    # suspects: an 8-neighbour on the same surface says more than `threshold` lines below
    # (with the edge screen, on an edge, more than min(threshold, edge_screen) lines)
    suspect = np.zeros(vi.size, bool)
    edge = np.zeros(vi.size, bool)
    edge_below = np.zeros(vi.size, bool)
    edge_threshold = np.minimum(threshold, edge_screen)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == 0 and du == 0:
                continue
            zj = pad[vi + radius + dv, ui + radius + du]
            c = line_at_depth(g, zj, (vi, ui))
            same = _same_surface(zi, zj, rel_tol)
            suspect |= same & (li - c > threshold)
            edge |= ~same
            edge_below |= same & (li - c > edge_threshold)
    if edge_screen >= 0:
        suspect |= edge & edge_below
    vi, ui, zi, li, near = vi[suspect], ui[suspect], zi[suspect], li[suspect], near[suspect]
    threshold, edge = threshold[suspect], edge[suspect]
    out = line.copy()
    if not vi.size:
        return out, 0
    size = 2 * radius + 1
    cands = np.full((vi.size, size * size), np.inf)
    n = 0
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            zj = pad[vi + radius + dv, ui + radius + du]
            c = line_at_depth(g, zj, (vi, ui))
            ok = _same_surface(zi, zj, rel_tol) & np.isfinite(c)
            cands[:, n] = np.where(ok, c, np.inf)
            n += 1
    cands.sort(axis=1)
    count = np.count_nonzero(np.isfinite(cands), axis=1)
    k = np.floor(quantile * np.maximum(count - 1, 0)).astype(np.int64)
    ref = cands[np.arange(vi.size), k]
    fix = (count >= min_count) & (li - ref > threshold)
    vi, ui, zi, li, ref, near = vi[fix], ui[fix], zi[fix], li[fix], ref[fix], near[fix]
    edge = edge[fix]
    new = np.clip(np.floor(ref + 0.5), 0, g.lines - 1).astype(np.int64)
    t = tmap[vi, ui].astype(np.float64)
    excess_now = t - _pass_time_numpy(g, li, (vi, ui)) - law_offset
    excess_new = t - _pass_time_numpy(g, new, (vi, ui)) - law_offset
    facing = excess_now
    if surface_quantile >= 0:
        facing = np.maximum(excess_now, _surface_excess_numpy(
            line, depth, tmap, g, vi, ui, zi, new, edge, radius, rel_tol, law_offset,
            surface_quantile))
    allowed = (excess_now > 0) & (excess_new * cos_min <= facing) & (
        ~near | (li - ref > far) | (excess_new * near_cos_min <= excess_now))
    out[vi[allowed], ui[allowed]] = new[allowed].astype(line.dtype)
    return out, int(np.count_nonzero(allowed))


def line_depth_monotonicity(geometry):
    """Return −1 / +1 when the line of every pixel falls / rises with depth z > 0, else 0.

    ``ℓ(z) = c + f (α − z A)/(z B − β)``: ``dℓ/dz = f (Aβ − αB)/(zB − β)²``, one sign per
    pixel; no pole at z > 0 when ``β/B ≤ 0`` everywhere (a few ms: compute it once per
    geometry, as ``DepthEstimator`` does).
    """
    g = geometry
    a = np.asarray(g.ray_a, np.float64)
    b = np.asarray(g.ray_b, np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        pole = g.coef_beta / b
    sign = np.sign(g.line_focal * (a * g.coef_beta - g.coef_alpha * b))
    out = 0
    if np.all(~np.isfinite(pole) | (pole <= 0)) and np.all(np.isfinite(a) & np.isfinite(b)):
        if np.all(sign < 0):
            out = -1
        elif np.all(sign > 0):
            out = 1
    return out


def _kernel_value(value):
    """Return an optional rule's value as the kernels take it: a float, -1 for off (None)."""
    return -1.0 if value is None else float(value)


def gate_cos_min(surface_quantile, cos_min=COS_MIN):
    """``cos_min`` for the decode's gate flags (``decode_lines_split``'s ``out_gate``).

    The flags mark the pixels whose own latency surely refuses a one-line move; with the
    surface gate a neighbour's latency may still allow it, so only a non-positive excess
    (which no gate passes) is flagged: ``cos_min`` 0.
    """
    return 0.0 if _kernel_value(surface_quantile) >= 0 else float(cos_min)


def warm_up_kernels(geometry):
    """Compile (or load) the numba kernels that run only once a pixel moves.

    :func:`envelope_redecode` calls ``envelope_apply`` and ``envelope_region`` only after
    a move, which a synthetic warm-up scan need not produce; compiling them on a real
    scan's first move holds the GIL for seconds (cold cache) while packets arrive. Called
    with no moves on 1 × 1 arrays of the real calls' types (no-ops).
    """
    kernels = numba_kernels()
    if kernels is None:
        return
    g = geometry
    moves = np.zeros((1, 3), np.int32)
    line = np.zeros((1, 1), np.int32)
    depth = np.zeros((1, 1), np.float32)
    flags = np.zeros((1, 1), np.uint8)
    kernels.envelope_apply(moves, 0, line, depth, flags, g.ray_a, g.ray_b, g.line_centre,
                           g.line_focal, g.coef_alpha, g.coef_beta)
    kernels.envelope_region(moves, 0, 1, flags, flags, flags.copy())


def envelope_pass_rows(line, depth, tmap, geometry, law_offset_us, monotone, gate, moves,
                       suspects, later_pass=False, row_from=0, row_to=None, first_move=0,
                       radius=RADIUS_PX, quantile=QUANTILE, threshold=THRESHOLD_LINES,
                       rel_tol=REL_TOL, min_count=MIN_COUNT, cos_min=COS_MIN,
                       near_threshold=NEAR_THRESHOLD_LINES, near_cos_min=NEAR_COS_MIN,
                       near_mask=None, surface_quantile=SURFACE_QUANTILE,
                       edge_screen=EDGE_SCREEN_LINES):
    """One envelope pass over rows ``[row_from, row_to)`` with the numba kernel, moves not applied.

    The arguments of :func:`envelope_redecode` (``gate``, ``suspects``: (H, W) uint8 or
    ``_NO_GATE``); ``moves`` (≥ moved pixels, 3) int32 gets ``(v, u, new line)`` from row
    ``first_move`` on; ``later_pass``: a pass after the first (its suspect flags are
    cleared where it visits). Returns the moves so far. Row ranges called in order give
    one whole pass while the rows they read do not change (``envelope_lines_rows``).
    """
    g = geometry
    return int(numba_kernels().envelope_lines_rows(
        line, depth, tmap, int(radius), float(quantile), float(threshold), float(rel_tol),
        int(min_count), int(g.lines), g.ray_a, g.ray_b, g.line_centre, g.line_focal,
        g.coef_alpha, g.coef_beta, g.phase_even_us, g.phase_odd_us, g.line_start_us,
        float(law_offset_us), float(cos_min), float(near_threshold), float(near_cos_min),
        near_mask if near_mask is not None else _NO_GATE, _kernel_value(surface_quantile),
        int(SURFACE_JOIN_MIN), _kernel_value(edge_screen), int(monotone), gate, moves, suspects,
        bool(later_pass), int(row_from),
        line.shape[0] if row_to is None else int(row_to), int(first_move)))


def envelope_redecode(line, depth, tmap, geometry, law_offset_us, radius=RADIUS_PX,
                      quantile=QUANTILE, threshold=THRESHOLD_LINES, rel_tol=REL_TOL,
                      min_count=MIN_COUNT, cos_min=COS_MIN, iterations=ITERATIONS,
                      backend=None, monotone=None, gate=None, first_pass=None,
                      near_threshold=NEAR_THRESHOLD_LINES, near_cos_min=NEAR_COS_MIN,
                      near_mask=None, surface_quantile=SURFACE_QUANTILE,
                      edge_screen=EDGE_SCREEN_LINES, second_pass=None):
    """Move pixels decoded too late onto the lower envelope of their surface (module doc).

    ``line`` (H, W) int32 integer lines (-1 = none), ``depth`` (H, W) float32 [m] of those
    lines; both updated in place (the depth of a moved pixel is that of its new integer
    line). ``tmap`` (H, W) float32 [µs since the origin]; ``law_offset_us``: the latency
    law's offset ``a`` [µs]. Returns how many pixel updates were made over all passes.
    ``near_mask`` ((H, W) uint8 or None = no pixel): the pixels the near rule may take
    (:data:`NEAR_COS_MIN`; the layer's re-decoded pixels), with ``near_threshold`` and
    ``near_cos_min`` (a ``near_threshold`` ≥ ``threshold`` leaves the far rule alone).
    ``surface_quantile``: the surface gate (:data:`SURFACE_QUANTILE`; None or negative:
    the pixel's own latency only — then the decode's gate flags may use ``cos_min``).
    ``edge_screen``: the edge screen (:data:`EDGE_SCREEN_LINES`; None or negative: off).
    ``monotone`` (numba path): the :func:`line_depth_monotonicity` shortcut (None = from
    the geometry, 0 = always the exact test); ``gate`` (numba path, (H, W) uint8 or
    None): the decode's latency-law gate flags (0 = cannot move; moved pixels are set to
    1 here for the next pass). ``first_pass`` (numba path): ``(rows, moves, count,
    suspects)`` of a first pass already run over rows ``< rows`` on these very inputs
    (an early decode's, while the scan arrived): the first pass runs on from there.
    ``second_pass`` (numba path, two passes): called with the second pass's region (its
    gate) once the first pass's moves are applied; ``(rows, moves, count)`` of that pass
    already run over rows ``< rows`` on the inputs it now has (or None): it runs on from
    there, appending to those moves.
    """
    from .lines import _line_depth_numpy
    g = geometry
    total = 0
    use_numba = resolve_backend(backend) == 'numba'
    if use_numba and monotone is None:
        monotone = line_depth_monotonicity(g)
    if use_numba and depth.dtype != np.float32:
        monotone = 0    # the shortcut's same-surface bounds are exact for float32 depths
    decode_gate = gate if gate is not None else _NO_GATE
    pass_gate = decode_gate
    last = int(iterations) - 1
    first_rows = 0
    if use_numba and first_pass is not None:
        first_rows, moves, first_moves, suspects = first_pass
    elif use_numba:
        moves = np.empty((line.size, 3), np.int32)      # pages on demand
        first_moves = 0
        # each pass's suspect flags, so that the next visits only what can change
        suspects = np.zeros(line.shape, np.uint8) if int(iterations) > 1 else _NO_GATE
    for iteration in range(int(iterations)):
        if use_numba:
            row_from, first_move = (first_rows, first_moves) if iteration == 0 else (0, 0)
            if iteration == 1 and last == 1 and second_pass is not None:
                started = second_pass(pass_gate)
                if started is not None:
                    row_from, moves, first_move = started
            changed = envelope_pass_rows(
                line, depth, tmap, g, law_offset_us, monotone, pass_gate, moves,
                suspects if iteration < last else _NO_GATE, later_pass=iteration > 0,
                row_from=row_from, first_move=first_move, radius=radius,
                quantile=quantile, threshold=threshold, rel_tol=rel_tol,
                min_count=min_count, cos_min=cos_min, near_threshold=near_threshold,
                near_cos_min=near_cos_min, near_mask=near_mask,
                surface_quantile=surface_quantile, edge_screen=edge_screen)
            if not changed:
                break
            numba_kernels().envelope_apply(moves, changed, line, depth, decode_gate,
                                           g.ray_a, g.ray_b, g.line_centre, g.line_focal,
                                           g.coef_alpha, g.coef_beta)
        else:
            new, changed = _envelope_pass_numpy(line, depth, tmap, g, int(radius),
                                                float(quantile), float(threshold),
                                                float(rel_tol), int(min_count),
                                                float(law_offset_us), float(cos_min),
                                                float(near_threshold), float(near_cos_min),
                                                near_mask, _kernel_value(surface_quantile),
                                                _kernel_value(edge_screen))
            if not changed:
                break
            v, u = np.nonzero(new != line)
            new_line = new[v, u]
            line[v, u] = new_line
            depth[v, u] = _line_depth_numpy(new_line, g, (v, u))
            if gate is not None:
                gate[v, u] = 1      # re-examined exactly in a next pass
        total += changed
        if use_numba and iteration + 1 < int(iterations):
            # the next pass visits only what a move can change: the pixels within radius
            # of one that were suspects or are next to it (and, with the decode's flags,
            # not surely refused)
            pass_gate = np.zeros(line.shape, np.uint8)
            numba_kernels().envelope_region(moves, changed, max(int(radius), 1),
                                            decode_gate, suspects, pass_gate)
    return total
