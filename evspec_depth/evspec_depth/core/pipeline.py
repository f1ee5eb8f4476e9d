"""Depth of one projector scan from its decoded events (pure numpy / numba, no ROS).

:class:`DepthEstimator` chains the stages, each in its own module:

1. :mod:`.time_map` — one time per pixel from its ON events (``time_statistic``);
2. :mod:`.latency_field` — the per-scan latency field (time-map law floor + votes);
3. :mod:`.lines` — integer projector line per pixel, then (``refine``) its sub-line
   position from a robust local fit along the column, and (``outlier_filter``) rejection of
   pixels no 8-neighbour agrees with;
4. :mod:`.geometry` — camera ray ∩ light plane of the fractional line → depth Z [m] in the
   camera optical frame (not rectified); NaN outside ``[min_depth_m, max_depth_m]``.

Every stage has a numba kernel and a numpy path with the same algorithm
(``backend``). :meth:`DepthEstimator.depth_from_events` returns a :class:`DepthResult`
with the depth image, the intermediate maps and per-stage timings.
"""

import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from evspec_driver.core import calibration as cal

from . import geometry as geo
from . import latency_field as lf
from . import lines as ln
from . import surface_envelope as se
from .backend import numba_kernels, resolve_backend
from .time_map import TIME_STATISTICS, TimeMap, TimeMapError, build_time_map, kernel_events


_NO_GATE = np.zeros((0, 0), np.uint8)
_NO_ROWS = np.zeros(0, np.int32)
_NO_FIELD = np.zeros((0, 0), np.float32)
_NO_ROWS_F64 = np.zeros((0, 0))
_NO_LAW = np.zeros(0)
_NO_MASK = np.zeros(0, np.uint8)


class DepthConfigError(ValueError):
    """A depth configuration value outside its documented range (names the field)."""


@dataclass(frozen=True)
class DepthConfig:
    """Parameters of the per-scan depth pipeline (units in the names).

    ``time_statistic``: ``first``/``last``/``mean``/``robust_mean`` (:mod:`.time_map`);
    ``cluster_us``: window of the robust mean; ``scan_window_us``: events at
    ``origin ≤ t < origin + window`` belong to a scan (None = the frame period);
    ``latency_block_px``: block size of the latency field (every ``latency_step``-th row
    and column votes); ``per_pixel_latency``: correct each pixel's latency for its own distance
    through the time-map law; ``layer_split``: a second latency per block for a second
    depth layer (a thin object in front of a wall), decided per connected layer surface with
    ``layer_surfaces`` (:func:`.latency_field.resolve_layer_surfaces`) and, with
    ``layer_extend``, lent to adjacent blocks with too few nearer pixels for a layer of
    their own (:func:`.latency_field.extend_layers`); ``envelope``: pull
    pixels decoded
    lines too late (grazing flanks of a dark surface) onto the lower envelope of their
    surface (:mod:`.surface_envelope`) from the neighbours within ``envelope_radius_px``,
    with ``envelope_near`` also the layer's dark pixels only 1.0–1.2 lines too late (its
    near rule), with ``envelope_surface_gate`` a latency-law gate that also takes the
    facing latency its same-surface neighbours show (:data:`.surface_envelope.
    SURFACE_QUANTILE`) and with ``envelope_edge_screen`` every edge pixel a neighbour
    shows half a line above its surface visited (:data:`.surface_envelope.
    EDGE_SCREEN_LINES`), in ``envelope_passes`` Jacobi passes; ``reflectance_max`` and
    ``latency_tolerance_us``: the latency floor rule; ``pixel_floor`` (+
    ``pixel_floor_tolerance_us``): the same floor per pixel after the decode and the layer
    split (:func:`.lines.enforce_latency_floor`); ``refine`` (+ ``refine_half_window``
    rows, ``refine_jump_lines``, ``refine_reject_lines``): sub-line fit, then (with
    ``refine_lateral_px`` > 0) averaged over ±``refine_lateral_px`` columns of its row
    within ``refine_lateral_lines`` (:func:`.lines.lateral_refine`);
    ``outlier_filter`` + ``min_support``: neighbours a pixel needs, within
    ``refine_jump_lines`` integer lines and then (``surface_support_lines`` > 0) within that
    many lines' worth of depth (:func:`.lines.surface_support_filter`); ``min_depth_m`` /
    ``max_depth_m``: valid depth range; ``backend``: ``numba``/``numpy``/None (auto).
    """

    time_statistic: str = 'first'
    cluster_us: float = 4.0
    scan_window_us: float = None
    latency_block_px: int = 16
    latency_step: int = 4
    per_pixel_latency: bool = True
    layer_split: bool = True
    layer_surfaces: bool = True
    layer_extend: bool = True
    envelope: bool = True
    envelope_radius_px: int = 3
    envelope_near: bool = True
    envelope_surface_gate: bool = True
    envelope_edge_screen: bool = True
    envelope_passes: int = 2
    reflectance_max: float = 1.0
    latency_tolerance_us: float = 4.0
    pixel_floor: bool = True
    pixel_floor_tolerance_us: float = 2.0
    refine: bool = True
    refine_half_window: int = 5
    refine_jump_lines: int = 3
    refine_reject_lines: float = 0.75
    refine_lateral_px: int = 3
    refine_lateral_lines: float = 1.5
    outlier_filter: bool = True
    min_support: int = 1
    surface_support_lines: float = 1.0
    min_depth_m: float = 0.2
    max_depth_m: float = 3.0
    backend: str = None

    def validated(self):
        """Return ``self`` or raise :class:`DepthConfigError` naming the bad field."""
        if self.time_statistic not in TIME_STATISTICS:
            _fail('time_statistic', self.time_statistic, f'one of {TIME_STATISTICS}')
        checks = {
            'cluster_us': (0.1, 1000.0), 'latency_block_px': (4, 128),
            'latency_step': (1, 8), 'envelope_radius_px': (1, 10), 'envelope_passes': (1, 6),
            'reflectance_max': (1e-3, 10.0), 'latency_tolerance_us': (0.0, 100.0),
            'pixel_floor_tolerance_us': (0.0, 100.0),
            'refine_half_window': (1, 50), 'refine_jump_lines': (1, 50),
            'refine_reject_lines': (0.1, 10.0), 'refine_lateral_px': (0, 10),
            'refine_lateral_lines': (0.1, 10.0), 'min_support': (0, 8),
            'surface_support_lines': (0.0, 10.0),
            'min_depth_m': (0.01, 100.0), 'max_depth_m': (0.02, 1000.0),
        }
        counts = {f.name for f in fields(self) if f.type is int}    # pixels, rows, lines
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if name in counts and not (isinstance(value, (int, np.integer))
                                       and not isinstance(value, bool)):
                _fail(name, value, f'an integer in [{lo}, {hi}]')
            if not (isinstance(value, (int, float, np.integer, np.floating))
                    and lo <= value <= hi):
                _fail(name, value, f'a number in [{lo}, {hi}]')
        if self.min_depth_m >= self.max_depth_m:
            _fail('min_depth_m', self.min_depth_m, f'< max_depth_m ({self.max_depth_m})')
        if self.scan_window_us is not None and not 100.0 <= self.scan_window_us <= 1e6:
            _fail('scan_window_us', self.scan_window_us, 'None or in [100, 1e6] us')
        resolve_backend(self.backend)
        return self

    def with_changes(self, **changes):
        """Return a validated copy with some fields changed."""
        return replace(self, **changes).validated()

    @classmethod
    def field_names(cls):
        return tuple(f.name for f in fields(cls))


def _fail(name, value, expected):
    raise DepthConfigError(f'depth config {name}={value!r}: expected {expected}')


@dataclass
class DepthResult:
    """Depth of one scan and its intermediate maps (all (H, W)).

    ``depth`` float32 [m] (NaN = none); ``line`` float32 fractional projector line used
    (NaN = none); ``line_integer`` int32 decoded line (-1 = none); ``time_us`` float32 time
    map [µs since the origin]; ``latency_us`` float32 latency field [µs] (of
    ``latency_field``, upsampled on first use); ``stats``: pixel
    counts (``pixels_with_events``, ``decoded``, ``refined``, ``rejected_support``,
    ``rejected_surface``, ``rejected_lateral`` (moved out of the depth range by the row
    mean), ``valid``) and ``ms``: per-stage timings [ms] (``decode_early``: the time the rows
    decoded while the scan arrived took then, not part of ``depth``); ``early_rows``: how
    many of those rows the close kept; ``early_refined_rows``: how many rows the sub-line
    fit, support filter and triangulation had finished while the scan arrived, which the
    close kept (its loop resumed after them); ``early_envelope_rows``: the same for the
    envelope's first pass, of whose pixels the close answered ``early_envelope_stale``
    again (their inputs had changed since); ``early_second_pass_rows`` /
    ``early_second_pass_stale``: the same for its second pass; ``early_filtered_rows``:
    for the surface-support filter and the row mean.
    """

    depth: np.ndarray
    line: np.ndarray
    line_integer: np.ndarray
    time_us: np.ndarray
    latency_field: lf.LatencyField
    stats: dict = field(default_factory=dict)
    ms: dict = field(default_factory=dict)
    early_rows: int = 0
    early_refined_rows: int = 0
    early_envelope_rows: int = 0
    early_envelope_stale: int = 0
    early_second_pass_rows: int = 0
    early_second_pass_stale: int = 0
    early_filtered_rows: int = 0

    @property
    def latency_us(self):
        """Return the latency field per pixel (H, W) float32 [µs] (upsampled on first use)."""
        return self.latency_field.pixel_us

    @property
    def fill_count(self):
        return int(np.count_nonzero(np.isfinite(self.depth)))


class PartialTimeMap:
    """The ``first`` time map of one scan, updated as its packets arrive (numba path).

    ``time_us`` (H, W) float32 [µs since ``origin_us``] (NaN = none yet); counts as in
    :class:`~.time_map.TimeMap`; :attr:`votes`: the latency field's block votes of the
    map (``block_hough``'s ``(hist, tsum, tcount)``, bit for bit); ``ms``: time spent in
    :meth:`add` so far.

    The votes are counted row by row as rows complete: once the scan is past the last
    line any depth in ``[min_depth_m, max_depth_m]`` could show a row (+ a latency
    margin, ``DepthEstimator.row_complete_us``) — or, sooner, once a row with events on
    nearly all its pixels has been quiet a while (``DepthEstimator.ROW_QUIET_US``;
    ``row_last_us`` / ``row_pixels`` per row) —, the row is voted in one cache-friendly
    pass, and a later event there (a very late pixel) updates its votes on the spot. At
    the close only the rows still open are voted.

    With ``DepthEstimator.decode_while_arriving`` the rows whose latency field is (very
    likely) settled are also decoded in bands as they complete (:attr:`early`,
    :class:`EarlyDecode`); ``changed_rows`` (H,) uint8 marks the voted rows a later event
    changed, which the close decodes again.
    """

    def __init__(self, estimator, origin_us):
        g = estimator.geometry
        self._estimator = estimator
        self._width, self._height = int(g.width), int(g.height)
        self.window_us = float(estimator.scan_window_us)
        self.origin_us = int(origin_us)
        self._flat = np.full(g.height * g.width, np.nan, np.float32)
        self.time_us = self._flat.reshape(g.height, g.width)
        self.used = self.out_of_bounds = self.outside_window = self.pixels = 0
        self.ms = 0.0
        # the latency field's block votes (block_hough's layout) of rows < voted_rows
        c = estimator.config
        self.block = int(c.latency_block_px)
        self.row_step = int(c.latency_step)
        nby, nbx = estimator.block_model.shape
        self._nbx = nbx
        self._geometry = g
        self._row_complete_us = estimator.row_complete_us
        self.voted_rows = 0
        self._votes = (np.zeros((nby * nbx, lf.HOUGH_BINS), np.float32),
                       np.zeros(nby * nbx, np.float64), np.zeros(nby * nbx, np.int32))
        self.changed_rows = np.zeros(g.height, np.uint8)
        self.row_last_us = np.full(g.height, -np.inf, np.float32)
        self.row_pixels = np.zeros(g.height, np.int32)
        self._row_open_us = estimator.row_open_us
        self.early = None

    def add(self, events):
        """Fold a chunk of the scan's events (``EVENT_DTYPE``, time ordered) into the map."""
        if not events.size:
            return
        t0 = time.perf_counter()
        g = self._geometry
        hist, tsum, tcount = self._votes
        now_us = float(events['t'][-1] - self.origin_us)
        events = kernel_events(events)
        used, oob, outside, pixels = numba_kernels().time_map_first_add_votes(
            events['t'], events['x'], events['y'], events['p'], np.int64(self.origin_us),
            self.window_us, self._width, self._height, self._flat, g.phase_even_us,
            g.phase_odd_us, g.scan_start_us, g.line_period_us, self.block, self._nbx,
            self.row_step, hist, tsum, tcount, self.voted_rows, self.changed_rows,
            self.row_last_us, self.row_pixels)
        self.used += int(used)
        self.out_of_bounds += int(oob)
        self.outside_window += int(outside)
        self.pixels += int(pixels)
        done = max(int(np.searchsorted(self._row_complete_us, now_us, side='right')),
                   self._quiet_rows(now_us))
        self._vote_rows(done)
        if self._estimator.decode_while_arriving:
            self._estimator.decode_early(self)
        self.ms += 1e3 * (time.perf_counter() - t0)

    def _quiet_rows(self, now_us):
        """Count the leading rows that look complete though they could still fire.

        A row is taken as complete once it has events on ``ROW_QUIET_PIXELS`` of its
        pixels, none changed its map for ``ROW_QUIET_US`` and the earliest line any depth
        could show it passed as long ago: the surfaces it shows have been swept. A later
        event there still counts (its votes are updated, the row is decoded again at the
        close): a guess that only decides when the work is done.
        """
        if not self._estimator.ROW_QUIET_US:
            return 0
        wait = self._estimator.ROW_QUIET_US
        start = self.voted_rows
        quiet = ((self.row_last_us[start:] <= now_us - wait)
                 & (self._row_open_us[start:] <= now_us - wait)
                 & (self.row_pixels[start:] >= self._estimator.ROW_QUIET_PIXELS * self._width))
        loud = np.flatnonzero(~quiet)
        return start + (int(loud[0]) if loud.size else quiet.size)

    def _vote_rows(self, rows):
        if rows <= self.voted_rows:
            return
        g = self._geometry
        hist, tsum, tcount = self._votes
        numba_kernels().block_hough_rows(
            self.time_us, g.phase_even_us, g.phase_odd_us, g.scan_start_us,
            g.line_period_us, self.block, self._nbx, self.row_step, hist, tsum, tcount,
            self.voted_rows, int(rows))
        self.voted_rows = int(rows)

    @property
    def votes(self):
        """Return the block votes of the whole map (voting the rows still open first)."""
        self._vote_rows(self._height)
        return self._votes

    @property
    def votes_so_far(self):
        """Return the block votes of the rows voted so far (``voted_rows``; none voted)."""
        return self._votes


class EarlyDecode:
    """The rows of one scan decoded while it arrives (:meth:`DepthEstimator.decode_early`).

    ``line_int`` (H, W) int32: the scan's integer lines, the close decodes the other rows
    into it (the residuals, depths and flags of these rows wait in the estimator's
    scratch, which :attr:`DepthEstimator._scratch_owner` says is still theirs);
    ``band_of_row`` (H,) int16: the band that decoded each row (-1 = none); ``bands``: per
    band its first block row and the filled block grids of the field it used, ``(start,
    filled_us, filled_inverse or None)`` (rows, nbx) float64 from block row ``start``,
    which the close compares bit for bit with the same rows of its own field (a row is
    kept when no later event changed its time-map row and each of its pixels with a time
    has the same four field blocks: then its decode is the close's own,
    :meth:`DepthEstimator._rows_to_redo`); ``config`` / ``prior``: what it was decoded
    with; ``changed_rows``: the partial map's; ``frontier``: the next row to decode;
    ``ms``: time spent.

    The per-pixel latency floor is applied to each band right after its decode (it reads
    and moves single pixels only; ``floor_moved`` (H,) int32 counts its moves per row, the
    close adds those of the rows it keeps). The envelope's first pass
    (``envelope_lines_rows``) runs over the rows whose ± ``envelope_radius_px``
    neighbourhood is decoded (``envelope_rows``; its moves and suspect flags so far in
    ``envelope_moves`` / ``envelope_count`` / ``envelope_suspects``; what it read in
    ``lines_read`` / ``depths_read`` / ``times_read`` / ``gates_read``), and its second
    pass over the rows ``envelope_radius_px`` above (``pass2_rows``, moves in
    ``pass2_moves`` / ``pass2_count``, its region in ``region``) on copies of the rows
    read with the first pass's moves applied (``pass1_line`` / ``pass1_depth`` /
    ``pass1_gate``, rows ``< pass1_rows``): the close keeps each pass's answers but for
    the pixels whose inputs changed since, which it answers again (``stale`` /
    ``pass2_stale`` of them). The fused sub-line fit + support filter + triangulation
    (``refine_finish_rows``) also runs over the rows decoded so far that the envelope can
    no longer move: ``refine_step`` is the next step of its row loop, ``rows_read`` how
    many rows of ``line_int`` the envelope has read and ``finish_rows`` the finish (their
    lines as read are in ``lines_read``), ``out_line`` / ``out_depth`` its outputs. The
    close resumes the loop there when those rows of its final lines (after the floor, the
    layer split and the envelope) equal what was read, bit for bit, and runs it whole
    otherwise. The
    surface-support filter and the row mean follow the finish (rows ``< filtered_rows``,
    into ``filtered_line`` / ``filtered_depth``, the pixels they dropped in
    ``filtered_counts``): a close that resumed the finish goes on after them there.
    ``whole_field``: ``(field, votes)`` of the last band when every row was voted before
    the close (the whole field and the votes it was resolved from, copied), which the
    close takes when its votes are still the same bit for bit; ``whole_layer``: the layer
    split of every row's early depths then, which it takes when it decodes no row again
    and the floor moves no pixel.
    """

    def __init__(self, shape, config, prior, changed_rows):
        self.line_int = np.empty(shape, np.int32)
        self.band_of_row = np.full(shape[0], -1, np.int16)
        self.bands = []
        self.config = config
        self.prior = prior
        self.changed_rows = changed_rows
        self.frontier = 0
        self.ms = 0.0
        self.floor_moved = np.zeros(shape[0], np.int32)
        self.finish_blocked = False
        self.envelope_rows = 0
        self.envelope_moves = None
        self.envelope_count = 0
        self.envelope_suspects = None
        self.refine_step = 0
        self.rows_read = 0
        self.finish_rows = 0
        self.lines_read = None
        self.depths_read = None
        self.times_read = None
        self.gates_read = None
        self.pass1_line = None
        self.pass1_depth = None
        self.pass1_gate = None
        self.pass1_rows = 0
        self.pass1_applied = 0
        self.region = None
        self.pass2_moves = None
        self.pass2_count = 0
        self.pass2_rows = 0
        self.stale = 0
        self.pass2_stale = 0
        self.out_line = None
        self.out_depth = None
        self.filtered_rows = 0
        self.filtered_line = None
        self.filtered_depth = None
        self.filtered_counts = (0, 0)
        self.whole_field = None
        self.whole_layer = None

    @property
    def rows(self):
        """Return how many rows were decoded early."""
        return int(np.count_nonzero(self.band_of_row >= 0))

    def keep_rows(self, name, source, start, stop):
        """Copy rows ``[start, stop)`` of ``source`` into attribute ``name`` (made on first use).

        The snapshots of what an early pass read, for the close to compare with.
        """
        kept = getattr(self, name)
        if kept is None:
            kept = np.empty(source.shape, source.dtype)
            setattr(self, name, kept)
        kept[start:stop] = source[start:stop]


def _equal_bits(a, b):
    """Elementwise: the cells of two float64 grids with the same bits (bool)."""
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    return a.view(np.uint64) == b.view(np.uint64)


class DepthEstimator:
    """Depth from the events of one scan for a calibrated camera + raster projector."""

    def __init__(self, calib, config=None):
        self.calibration = cal.load_calibration(calib)
        self.config = (config or DepthConfig()).validated()
        self.geometry = geo.build_geometry(self.calibration)
        self._configure()

    def _configure(self):
        c = self.config
        self.backend = resolve_backend(c.backend)
        self.prior = lf.LatencyPrior.from_calibration(self.calibration, c.reflectance_max,
                                                      c.latency_tolerance_us)
        self.block_model = lf.BlockModel(self.geometry, self.calibration.extrinsics.T,
                                         c.latency_block_px)
        self.scan_window_us = float(c.scan_window_us or self.geometry.frame_period_us)
        self._scratch = None
        self._monotone = se.line_depth_monotonicity(self.geometry)
        self._row_slope = ln.line_row_slope(self.geometry)
        lines_of_rows = self._row_line_range()
        self.row_complete_us = self._row_completion_us(lines_of_rows)
        self.row_open_us = self._row_open_us(lines_of_rows)
        # each pixel row's two block-row taps of the bilinear field (the decode's rule)
        taps = lf._upsample_taps(self.geometry.height, c.latency_block_px,
                                 self.block_model.shape[0])
        self._row_taps = (taps[0], taps[1])
        taps = lf._upsample_taps(self.geometry.width, c.latency_block_px,
                                 self.block_model.shape[1])
        self._column_taps = (taps[0], taps[1])
        self._scratch_owner = None      # the EarlyDecode whose rows the scratch holds
        self._open_off_pixels = 0       # off_mask flags an unfinished refine left set
        self._refine_early_skips = 0    # scans whose finish waits for the close (retry)

    ROW_QUIET_US = 2000.0
    """Quiet time after which a row with events is taken as complete [µs] (0 = only by
    the depth range, :attr:`row_complete_us`): a surface 1.6 ms behind its row's others —
    0.4 m in front of a wall at 1 m — still comes in time (:meth:`PartialTimeMap.add`).
    Plane at 0.6 m / 1 m: every row decoded early instead of 328, the close 0.27 / 0.24
    of its time (with the whole-field band); the statue, the wires and the branch
    0.76–0.99 (their envelope moves keep the finish for the close) for 2–6 ms more work
    per scan while it arrives; doc/measurements.md, "Session 26"."""

    ROW_QUIET_PIXELS = 0.9
    """Fraction of a row's pixels with events before it can be taken as complete: a row
    with empty pixels waits for the depth range, as background events there would change
    it after its decode (0.25: the wire lamp's close 1.06 of its time)."""

    ROW_LATENCY_MARGIN_US = 1000.0
    """Latency allowed after a row's last possible line before its votes are counted [µs]
    (a later event still counts: it updates the row's votes on the spot)."""

    def _row_line_range(self):
        """Per row, the first and last line any depth in range can show it, or None.

        ``(first, last)`` (H,) float64 over ``[min_depth_m, max_depth_m]`` (a row's last
        line is ``inf`` when any pixel's is unknown; its first ignores those); None when
        the line is not monotone in depth, where the range's ends bound nothing.
        """
        if self._monotone == 0:
            return None
        g = self.geometry
        c = self.config
        with np.errstate(invalid='ignore', divide='ignore'):
            ends = np.stack([se.line_at_depth(g, np.full(g.shape, z)) for z in
                             (c.min_depth_m, c.max_depth_m)])
            first, last = np.min(ends, axis=0), np.max(ends, axis=0)
            row_first = np.min(np.where(np.isfinite(first), first, np.inf), axis=1)
            row_last = np.max(np.where(np.isfinite(last), last, np.inf), axis=1)
        return row_first, row_last

    def _row_open_us(self, lines_of_rows):
        """Per row, the earliest time any depth in range can light it [µs] (H,) float32.

        The first line of :meth:`_row_line_range` and its pass (no latency: a lower
        bound); ``inf`` when unknown (the quiet rule then never takes the row).
        """
        g = self.geometry
        out = np.full(g.height, np.inf, np.float32)
        if lines_of_rows is None:
            return out
        row_first = lines_of_rows[0]
        ok = np.isfinite(row_first)
        k = np.clip(np.floor(row_first[ok]), 0, g.lines - 1).astype(np.int64)
        phase = np.minimum(g.phase_even_us.min(axis=1), g.phase_odd_us.min(axis=1))[ok]
        out[ok] = g.line_start_us[k] + phase
        return out

    def _row_completion_us(self, lines_of_rows):
        """Per row, when its events are in [µs after the origin] (H,), non-decreasing.

        The last line of :meth:`_row_line_range`, its pass and the latency margin;
        ``inf`` (voted at the close) for rows whose last line is past the scan or unknown,
        and for every row when the line is not monotone in depth.
        """
        g = self.geometry
        out = np.full(g.height, np.inf)
        if lines_of_rows is None:
            return out
        nxt = np.ceil(lines_of_rows[1]) + 1.0
        ok = np.isfinite(nxt) & (nxt <= g.lines - 1)
        k = np.maximum(nxt[ok], 0).astype(np.int64)
        phase = np.maximum(g.phase_even_us.max(axis=1), g.phase_odd_us.max(axis=1))[ok]
        out[ok] = g.line_start_us[k] + phase + self.ROW_LATENCY_MARGIN_US
        return np.maximum.accumulate(out)

    def _buffers(self):
        """Scratch arrays of the numba path, allocated once and reused by every scan."""
        if self._scratch is None:
            height, width = self.geometry.shape
            self._scratch = {
                'time': np.empty(height * width, np.float32),
                'resid': np.empty((height, width), np.float32),
                'depth0': np.empty((height, width), np.float32),
                'row_latency': np.empty(width, np.float32),
                'run_start': np.empty((height, width), np.int32),
                'window_sum': np.empty(width, np.int32),
                'off_mask': np.zeros((height, width), np.uint8),
                'off_pixels': np.empty((height * width, 2), np.int32),
                'fit_row': np.empty(width, np.float64),
                'support_row': np.empty(width, np.int32),
                'support': np.empty((height, width), np.uint8),
                # refine_finish_rows's loop state between calls (an early finish)
                'refine_state': np.zeros(numba_kernels().REFINE_STATE_SIZE, np.int64),
                'refine_pairs': np.zeros((3, 2, width + 2), np.int32),
                'run_row': np.empty(width, np.int32),
                'refit_columns': np.empty((width, numba_kernels().REFIT_COLUMNS), np.int64),
                'gate': np.empty((height, width), np.uint8),
                'layer_pixels': np.zeros((height, width), np.uint8),
                'floor_flags': np.empty((height, width), np.uint8),
                'floor_rows': np.empty(height, np.int32),
                # the latency field's block rows upsampled along x, and one row of it
                'field_rows': np.empty((2, self.block_model.shape[0], width)),
                'row_fields': np.empty((2, width), np.float32),
                # envelope_stale's output and scratch (the close's check of early passes)
                'stale': np.empty((height, width), np.uint8),
                'stale_spread': np.empty((height, width), np.uint8),
                'stale_row': np.empty(width, np.uint8),
                'stale_rows': np.empty(height, np.uint8),
                'stale_prefix': np.empty(width + 1, np.int32),
            }
        return self._scratch

    def reconfigure(self, config):
        """Apply a new :class:`DepthConfig` (geometry kept)."""
        self.config = config.validated()
        self._configure()

    @property
    def shape(self):
        return self.geometry.shape

    def time_map(self, events, origin_us):
        """Return the :class:`~.time_map.TimeMap` of one scan's events."""
        c = self.config
        return build_time_map(events, origin_us, self.scan_window_us, self.geometry.width,
                              self.geometry.height, c.time_statistic, c.cluster_us,
                              self.backend)

    def warm_up(self, depth_m=1.0, near_m=0.6):
        """Run every stage once on a synthetic scan so the first real scan is not slow.

        The numba kernels load (or compile) on their first call — hundreds of ms that a
        node would otherwise spend on its first scan while packets pile up (the per-packet
        time map's kernels as well, when the configuration builds one, and the envelope's
        that run only after a move: ``surface_envelope.warm_up_kernels``). The scan: ON
        events at the exact beam times of a frontal plane at ``depth_m`` with a nearer
        patch at ``near_m`` (a second depth layer). Returns the :class:`DepthResult`.
        """
        from evspec_driver.core.events import EVENT_DTYPE
        calib = self.calibration
        rays = cal.pixel_rays(calib.camera)
        rays = rays / rays[..., 2:3]
        near = np.zeros(rays.shape[:2], bool)
        h, w = near.shape
        near[h // 3:h // 2, w // 3:2 * w // 3] = True
        z = np.where(near, near_m, depth_m)[..., None]
        line, sample = cal.project_to_projector(calib, rays * z)
        t_us = cal.scan_time_us(calib.scan, line, sample) + self.prior.offset_us + 2.0
        ok = np.isfinite(t_us) & (t_us >= 0) & (t_us < self.scan_window_us)
        y, x = np.nonzero(ok)
        order = np.argsort(t_us[ok], kind='stable')
        events = np.zeros(order.size, EVENT_DTYPE)
        events['t'] = np.round(t_us[ok][order]).astype(events['t'].dtype)
        events['x'], events['y'], events['p'] = x[order], y[order], 1
        partial = self.open_time_map(0)
        if partial is not None:     # the per-packet kernels too (depth_node's path)
            partial.add(events)
            self.depth_from_partial(partial)
        if self.backend == 'numba':
            se.warm_up_kernels(self.geometry)
        return self.depth_from_events(events, 0)

    def depth_from_events(self, events, origin_us, time_offset_us=0.0, power=1.0):
        """Return the :class:`DepthResult` of ``events`` (``EVENT_DTYPE``) of one scan.

        ``origin_us``: sensor time of the scan's trigger (frame start) [µs]; ``power``: the
        projector power 0–1 in force (RigState.power; scales the latency floor).
        """
        t0 = time.perf_counter()
        pixels = None
        if self.backend == 'numba' and self.config.time_statistic == 'first':
            # the fast path: no per-pixel counts, pixels counted in the kernel
            tm = self._first_time_map(events, origin_us)
            pixels = tm.pixels
        else:
            tm = self.time_map(events, origin_us)
        t1 = time.perf_counter()
        result = self.depth_from_time_map(tm.time_us, time_offset_us, power,
                                          pixels_with_events=pixels)
        result.ms['time_map'] = 1e3 * (t1 - t0)
        result.ms['total'] = result.ms['time_map'] + result.ms['depth']
        result.stats.update(events_used=tm.used, events_out_of_bounds=tm.out_of_bounds,
                            events_outside_window=tm.outside_window)
        return result

    def _first_time_map(self, events, origin_us):
        g = self.geometry
        for name in ('t', 'x', 'y', 'p'):
            if events.dtype.names is None or name not in events.dtype.names:
                raise TimeMapError('events must be a structured array with fields t, x, y, p')
        out = np.empty(g.height * g.width, np.float32)
        events = kernel_events(events)
        used, oob, outside, pixels = numba_kernels().time_map_first(
            events['t'], events['x'], events['y'], events['p'], np.int64(origin_us),
            self.scan_window_us, int(g.width), int(g.height), out)
        tm = TimeMap(out.reshape(g.height, g.width), None, int(used), int(oob),
                     int(outside))
        tm.pixels = int(pixels)
        return tm

    def open_time_map(self, origin_us):
        """Start a :class:`PartialTimeMap` for a scan at ``origin_us`` (None if unsupported).

        Only the numba ``first`` statistic is built packet by packet (its result does not
        depend on how the events are chunked); other configurations return None and the
        caller keeps :meth:`depth_from_events`.
        """
        if not self.incremental_time_map:
            return None
        return PartialTimeMap(self, origin_us)

    @property
    def incremental_time_map(self):
        """Tell whether this configuration builds time maps packet by packet."""
        return self.backend == 'numba' and self.config.time_statistic == 'first'

    def accepts_partial(self, partial, origin_us):
        """Tell whether ``partial`` was built for ``origin_us`` under the current config."""
        return (partial is not None and self.incremental_time_map
                and partial.origin_us == int(origin_us)
                and partial.window_us == self.scan_window_us
                and partial.time_us.shape == self.geometry.shape)

    def depth_from_partial(self, partial, time_offset_us=0.0, power=1.0):
        """Return the :class:`DepthResult` of a scan whose time map was built per packet.

        The same result as :meth:`depth_from_events` on all the scan's events;
        ``ms['time_map']`` is the time the per-packet updates took in total (spent while
        the scan was arriving, not at its close).
        """
        c = self.config
        votes = partial.votes if (partial.block, partial.row_step) == \
            (c.latency_block_px, c.latency_step) else None
        early = partial.early if votes is not None and time_offset_us == 0.0 else None
        result = self.depth_from_time_map(partial.time_us, time_offset_us, power,
                                          pixels_with_events=partial.pixels, votes=votes,
                                          early=early)
        result.ms['time_map'] = 0.0
        result.ms['time_map_incremental'] = partial.ms
        result.ms['total'] = result.ms['depth']
        result.stats.update(events_used=partial.used,
                            events_out_of_bounds=partial.out_of_bounds,
                            events_outside_window=partial.outside_window)
        return result

    def prior_for(self, power=1.0):
        """Return the latency prior with the projector ``power`` in the brightest surface."""
        if power is None or power == 1.0 or not 0.0 < power <= 1.0:
            return self.prior
        return replace(self.prior, reflectance_max=self.prior.reflectance_max * float(power))

    def latency_field(self, tmap, time_offset_us=0.0, power=1.0, votes=None,
                      block_rows=None):
        """Return the :class:`~.latency_field.LatencyField` of a time map.

        ``votes``: the block votes when already counted (:class:`PartialTimeMap`);
        ``block_rows``: ``(start, stop)``, only those block rows (an early decode's).
        """
        c = self.config
        return lf.estimate_latency_field(tmap, self.geometry, self.block_model,
                                         self.prior_for(power),
                                         c.latency_block_px, time_offset_us=time_offset_us,
                                         row_step=c.latency_step,
                                         per_pixel=c.per_pixel_latency, backend=self.backend,
                                         votes=votes, block_rows=block_rows)

    def depth_from_time_map(self, tmap, time_offset_us=0.0, power=1.0,
                            pixels_with_events=None, votes=None, early=None):
        """Return the :class:`DepthResult` of a time map (H, W) float32 [µs since origin].

        ``pixels_with_events``: the count when the caller knows it (else counted here);
        ``votes``: the latency field's block votes when already counted; ``early``: the
        :class:`EarlyDecode` of rows decoded while the scan arrived (its rows are kept
        where they equal what this decode would give, and redone elsewhere).
        """
        c = self.config
        g = self.geometry
        prior = self.prior_for(power)
        tmap = np.ascontiguousarray(tmap, np.float32)
        fast = self.backend == 'numba'
        owner, self._scratch_owner = self._scratch_owner, None
        if early is not None and not (owner is early and early.config is c
                                      and early.prior == prior and fast):
            early = None
        ms = {}
        t = time.perf_counter()
        field_ = self._whole_field_early(early, votes, time_offset_us)
        if field_ is None:
            field_ = self.latency_field(tmap, time_offset_us, power, votes)
        ms['latency'] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        self._gate_valid = False
        self._floor_screened = False
        if fast:
            if early is not None and not self._decode_in_kernel(field_, prior):
                early = None
            redo = self._rows_to_redo(early, field_, tmap) if early is not None else None
            line_int, resid, depth0 = self._decode(tmap, field_, prior, early, redo)
        else:
            line_int, resid, depth0 = ln.decode_lines(tmap, field_.pixel_us, g,
                                                      field_.inverse_reflectance, prior,
                                                      self.backend)
        floor_moved = self._enforce_floor(tmap, line_int, resid, depth0, prior)
        # nothing decoded or moved at the close: the lines and depths are the early ones
        as_early = early is not None and floor_moved == 0 and not redo.any()
        if early is not None:
            floor_moved += int(early.floor_moved[redo == 0].sum())
        ms['decode'] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        layer_blocks = relabelled = 0
        layer_pixels = None     # the pixels the layer decoded again: the envelope's near rule
        near = c.envelope and c.envelope_near
        if c.layer_split:
            layer = early.whole_layer if as_early else None
            if layer is None:
                layer = self._layer(tmap, depth0, prior)
            layer_blocks = layer.count
            if layer_blocks:
                if near and fast:
                    layer_pixels = self._buffers()['layer_pixels']
                    layer_pixels[:] = 0
                elif near:
                    layer_pixels = np.zeros(g.shape, np.uint8)
                # (a second surface's latency can put its pixels below the floor too)
                relabelled = ln.redecode_layer(
                    tmap, depth0, line_int, resid, layer, g, c.latency_block_px, prior,
                    self.backend, c.pixel_floor_tolerance_us if self._floor_on(prior)
                    else None, layer_pixels)
                if relabelled and self._gate_valid:
                    self._open_gate_in_layer_blocks(layer)
        ms['layer'] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        moved = envelope_early = 0
        # the rows the early envelope pass and finish read: unchanged so far? (compared
        # once; unless the envelope moves pixels, the finish needs no second look)
        read_same = fast and early is not None and early.rows_read > 0 and np.array_equal(
            line_int[:early.rows_read], early.lines_read[:early.rows_read])
        if c.envelope:
            gate = self._buffers()['gate'] if self._gate_valid else None
            first = self._early_envelope(early, line_int, depth0, tmap, redo, layer_pixels,
                                         read_same) \
                if fast and early is not None else None
            envelope_early = 0 if first is None else first[0]

            def second(region):
                return self._early_second_pass(early, line_int, depth0, tmap, layer_pixels,
                                               region)
            moved = se.envelope_redecode(line_int, depth0, tmap, g, prior.offset_us,
                                         radius=c.envelope_radius_px, backend=self.backend,
                                         monotone=self._monotone, gate=gate,
                                         first_pass=first,
                                         second_pass=second if fast and early is not None
                                         else None,
                                         near_mask=layer_pixels,
                                         surface_quantile=self._surface_quantile(),
                                         edge_screen=self._edge_screen(),
                                         iterations=c.envelope_passes)
        ms['envelope'] = 1e3 * (time.perf_counter() - t)
        support = c.min_support if c.outlier_filter else 0
        t = time.perf_counter()
        if fast:
            # refine + support filter + triangulation fused in one row-major kernel
            line, depth, rejected, valid, decoded, refined_early = self.refine_finish(
                line_int, support, early, unchanged=read_same and not moved)
            ms['refine'] = 0.0
        else:
            refined_early = 0
            fit = None
            if c.refine:
                fit = ln.refine_lines(line_int, c.refine_half_window, c.refine_jump_lines,
                                      c.refine_reject_lines, self.backend)
            ms['refine'] = 1e3 * (time.perf_counter() - t)
            t = time.perf_counter()
            line, depth, rejected = self.finalize(line_int, fit, support)
            valid = int(np.count_nonzero(np.isfinite(depth)))
            decoded = int(np.count_nonzero(line_int >= 0))
        ms['finalize'] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        off_surface = lateral_dropped = filtered_early = 0
        surface_support = self._surface_support(support)
        if surface_support or self._lateral_px:
            if refined_early and early.filtered_rows > 0:
                # the finish resumed after the early rows: their lines are the close's,
                # so the rows of them filtered while the scan arrived are final
                filtered_early = early.filtered_rows
                off_surface, lateral_dropped = self._surface_lateral(
                    line, depth, surface_support,
                    out=(early.filtered_line, early.filtered_depth),
                    rows=(filtered_early, line.shape[0]))
                off_surface += early.filtered_counts[0]
                lateral_dropped += early.filtered_counts[1]
                line, depth = early.filtered_line, early.filtered_depth
            else:
                off_surface, lateral_dropped = self._surface_lateral(line, depth,
                                                                     surface_support)
        valid -= off_surface + lateral_dropped
        ms['lateral'] = 1e3 * (time.perf_counter() - t)   # the surface filter + the row mean
        ms['depth'] = sum(ms.values())
        if early is not None:
            ms['decode_early'] = early.ms
        if pixels_with_events is None:
            pixels_with_events = int(np.count_nonzero(np.isfinite(tmap)))
        stats = {'pixels_with_events': int(pixels_with_events),
                 'decoded': int(decoded),
                 'rejected_support': int(rejected), 'rejected_surface': int(off_surface),
                 'rejected_lateral': int(lateral_dropped),
                 'layer_blocks': int(layer_blocks),
                 'layer_relabelled': int(relabelled), 'envelope_moved': int(moved),
                 'floor_moved': int(floor_moved),
                 'valid': int(valid),
                 'ambiguous_blocks': int(np.count_nonzero(field_.ambiguous))}
        return DepthResult(depth=depth, line=line, line_integer=line_int, time_us=tmap,
                           latency_field=field_, stats=stats, ms=ms,
                           early_rows=0 if early is None else
                           int(np.count_nonzero(redo == 0)),
                           early_refined_rows=refined_early,
                           early_envelope_rows=envelope_early,
                           early_envelope_stale=0 if early is None else early.stale,
                           early_second_pass_rows=0 if early is None else early.pass2_rows,
                           early_second_pass_stale=0 if early is None else early.pass2_stale,
                           early_filtered_rows=filtered_early)

    def _layer(self, tmap, depth0, prior):
        """Return the layer split's :class:`.latency_field.LayerField` of these depths."""
        c = self.config
        return lf.estimate_layer(tmap, depth0, self.geometry, self.block_model, prior,
                                 c.latency_block_px, backend=self.backend,
                                 surfaces=c.layer_surfaces, extend=c.layer_extend)

    @staticmethod
    def _whole_field_early(early, votes, time_offset_us):
        """Return the whole field an early decode resolved, if it is the close's (or None).

        It is when its votes equal the close's bit for bit (no event changed a voted
        pixel since) and the close resolves at no time offset (the early prior's power
        was checked with the early decode).
        """
        if early is None or early.whole_field is None or votes is None \
                or time_offset_us != 0.0:
            return None
        field_, seen = early.whole_field
        same = all(np.array_equal(a, b) for a, b in zip(votes, seen))
        return field_ if same else None

    def _decode_in_kernel(self, field_, prior):
        """Tell whether :meth:`_decode` runs the numba kernel (else the numpy path)."""
        correct = field_.corrects_distance
        return not ((correct and len(prior.coeffs) > 1) or not self.geometry.uniform_starts)

    def _decode(self, tmap, field_, prior, early=None, row_mask=None, first_block_row=0):
        """Integer lines with the numba kernel into reused scratch (numpy when it can't).

        ``early``: its ``line_int`` is decoded into (rows ``row_mask`` (H,) uint8 only,
        when given; the others keep what an earlier call wrote there and in the scratch);
        ``first_block_row``: the block row where ``field_``'s grids start (an early
        decode's field: the rows of ``row_mask`` have their taps inside it).
        """
        g = self.geometry
        correct = field_.corrects_distance
        if not self._decode_in_kernel(field_, prior):
            return ln.decode_lines(tmap, field_.pixel_us, g, field_.inverse_reflectance,
                                   prior, self.backend)
        b = self._buffers()
        line_int = early.line_int if early is not None else np.empty(g.shape, np.int32)
        screen = self._floor_screen_wanted(prior)
        law = _NO_LAW
        if screen:
            coeffs = (tuple(prior.coeffs) + (0.0, 0.0, 0.0))[:3]
            law = np.array((prior.offset_us,) + coeffs + (
                1.0 / prior.reflectance_max,
                self.config.pixel_floor_tolerance_us - numba_kernels().FLOOR_SCREEN_MARGIN_US))
        kernels = numba_kernels()
        if self.field_rows_in_decode:
            # the field's rows interpolated in the decode from the block grids upsampled
            # along x: no (H, W) latency maps written and read back
            # (an early decode's field has only some block rows: the buffer is filled
            # there and cut after them, so that the taps index it as the whole grid)
            stop = first_block_row + field_.filled_us.shape[0]
            rows = b['field_rows'][:, :stop]
            kernels.upsample_rows_x(field_.filled_us, int(field_.block), int(g.width),
                                    rows[0, first_block_row:])
            if correct:
                kernels.upsample_rows_x(field_.filled_inverse, int(field_.block),
                                        int(g.width), rows[1, first_block_row:])
            maps = (_NO_FIELD, _NO_FIELD)
            rows = (rows[0], rows[1] if correct else _NO_ROWS_F64)
        else:
            maps = (field_.pixel_us, field_.inverse_reflectance if correct else _NO_FIELD)
            rows = (_NO_ROWS_F64, _NO_ROWS_F64)
        kernels.decode_lines_split(
            tmap, maps[0], maps[1],
            float(prior.offset_us) if correct else 0.0,
            float(prior.coeffs[0]) if correct and prior.coeffs else 0.0,
            g.phase_even_us, g.phase_odd_us, g.scan_start_us, g.line_period_us,
            int(g.lines), g.line_centre, g.line_focal, g.coef_alpha, g.coef_beta, g.ray_a,
            g.ray_b, g.ray_norm2, g.ray_dot_centre, g.centre_norm2, b['row_latency'],
            line_int, b['resid'], b['depth0'], g.line_start_us, float(prior.offset_us),
            se.gate_cos_min(self._surface_quantile()),
            b['gate'] if self._gate_wanted() else _NO_GATE, law,
            b['floor_flags'] if screen else _NO_GATE, b['floor_rows'] if screen else _NO_ROWS,
            rows[0], rows[1], int(field_.block), b['row_fields'],
            _NO_MASK if row_mask is None else row_mask)
        self._gate_valid = self._gate_wanted()
        self._floor_screened = screen
        return line_int, b['resid'], b['depth0']

    decode_while_arriving = True
    """Decode the rows of a per-packet scan in bands while it arrives (False: all at the
    close; the same result, tests compare both). Read at every packet: depth_node turns it
    off while packets queue (``EARLY_BACKLOG_PACKETS``)."""

    refine_while_arriving = True
    """With :attr:`decode_while_arriving`: also run the envelope's first pass and the fused
    sub-line fit + support filter + triangulation over the rows decoded early (the close
    goes on after them where their inputs are unchanged; the same result, tests compare
    both)."""

    REFINE_EARLY_RETRY_SCANS = 8
    """Scans that leave the finish to the close after one whose early finish the close
    could not resume (a scene whose envelope or layer split moves lines in the early rows:
    the branch, the canopy), before it is tried again."""

    EARLY_BAND_ROWS = 128
    """Rows an early decode waits for before it runs: each run resolves the block rows
    around its band again (plane, one process: 64 rows took 0.64 ms off the close for
    1.66 ms more per scan while it arrived, 128 rows 0.67 for 1.32, 192 rows 0.44 for
    0.85)."""

    EARLY_MARGIN_BLOCK_ROWS = 1
    """Block rows below the voted ones that an early row's field taps keep clear of: an
    ambiguous block follows its neighbours' median and a missing one their mean, which
    rows still open can change (the close checks every kept row anyway)."""

    EARLY_CONTEXT_BLOCK_ROWS = 4
    """Block rows above a band's first tap that its field resolves too: the ambiguous
    blocks' neighbour median reaches 3 block rows (a missing block's fill may reach
    further: then the close finds the difference and redoes the row)."""

    def decode_early(self, partial):
        """Decode the rows of ``partial`` whose field is settled, if a band of them is due.

        Called by :meth:`PartialTimeMap.add` after each packet (numba path). The field is
        resolved from the votes of the rows voted so far, over the block rows of the band
        and :attr:`EARLY_CONTEXT_BLOCK_ROWS` above it; rows whose two field taps lie at
        least :attr:`EARLY_MARGIN_BLOCK_ROWS` above the first block row with open rows
        are decoded into ``partial.early`` (:class:`EarlyDecode`) and the scratch.
        The close (:meth:`depth_from_time_map`) keeps each of them only where its result
        is exactly its own.
        """
        c = self.config
        early = partial.early
        if early is not None and (early.config is not c or self._scratch_owner is not early):
            early = partial.early = None        # reconfigured, or the scratch reused since
        if self.backend != 'numba' or not self.field_rows_in_decode \
                or (partial.block, partial.row_step) != (c.latency_block_px, c.latency_step):
            return
        start = early.frontier if early is not None else 0
        height = self.geometry.height
        # every row voted (all quiet before the close): the rest in one band, with the
        # whole field — the close's own unless a later event changes the votes
        complete = partial.voted_rows >= height
        if complete:
            limit = height
        else:
            settled_block_rows = partial.voted_rows // c.latency_block_px \
                - self.EARLY_MARGIN_BLOCK_ROWS
            limit = int(np.searchsorted(self._row_taps[1], settled_block_rows, side='left'))
        if limit - start < (1 if complete else self.EARLY_BAND_ROWS):
            return
        t0 = time.perf_counter()
        prior = self.prior            # full power: the close drops the rows at another
        if complete:
            window = (0, self.block_model.shape[0])
            field_ = self.latency_field(partial.time_us, 0.0, 1.0, partial.votes_so_far)
        else:
            first_tap = int(self._row_taps[0][start])
            window = (max(first_tap - self.EARLY_CONTEXT_BLOCK_ROWS, 0),
                      partial.voted_rows // c.latency_block_px)
            field_ = self.latency_field(partial.time_us, 0.0, 1.0, partial.votes_so_far,
                                        block_rows=window)
        if not self._decode_in_kernel(field_, prior):
            return
        if early is None:
            early = partial.early = EarlyDecode(self.geometry.shape, c, prior,
                                                partial.changed_rows)
            if self._refine_early_skips:
                early.finish_blocked = True   # no early envelope / finish: none resumed lately
                self._refine_early_skips -= 1
        mask = np.zeros(self.geometry.height, np.uint8)
        mask[start:limit] = 1
        self._decode(partial.time_us, field_, prior, early, mask, window[0])
        self._floor_early(partial.time_us, early, prior, start, limit)
        inverse = field_.filled_inverse if field_.corrects_distance else None
        early.bands.append((window[0], field_.filled_us.copy(),
                            None if inverse is None else inverse.copy()))
        early.band_of_row[start:limit] = len(early.bands) - 1
        early.frontier = limit
        if complete:
            early.whole_field = (field_, tuple(np.copy(v) for v in partial.votes_so_far))
            if c.layer_split:
                # of every row's early depths: the close's when it decodes and moves none
                early.whole_layer = self._layer(partial.time_us, self._buffers()['depth0'],
                                                prior)
        self._scratch_owner = early
        if self.refine_while_arriving and not early.finish_blocked:
            self._finish_early(partial.time_us, early, limit)
        early.ms += 1e3 * (time.perf_counter() - t0)

    def _floor_early(self, tmap, early, prior, start, stop):
        """Apply the latency floor to the early rows ``[start, stop)`` just decoded.

        With the decode's own screen of those rows only (the close screens again; a pixel
        the floor moved stays: its new line passes the floor). Without that screen the
        floor waits for the close, and the finish cannot start early on these rows.
        """
        if not self._floor_on(prior):
            return
        if not self._floor_screened:
            early.finish_blocked = True
            return
        b = self._buffers()
        counts = np.zeros_like(b['floor_rows'])
        counts[start:stop] = b['floor_rows'][start:stop]
        if not counts.any():
            return
        before = early.line_int[start:stop].copy()
        ln.enforce_latency_floor(tmap, early.line_int, b['resid'], b['depth0'],
                                 self.geometry, prior, self.config.pixel_floor_tolerance_us,
                                 b['gate'] if self._gate_valid else None, self.backend,
                                 (b['floor_flags'], counts))
        early.floor_moved[start:stop] = np.count_nonzero(
            early.line_int[start:stop] != before, axis=1)

    def _rows_to_redo(self, early, field_, tmap):
        """(H,) uint8: 1 for the rows the close decodes, 0 for the early rows it keeps.

        An early row is kept when no later event changed its time-map row and every pixel
        of it with a time has the same four field blocks (its bilinear taps) as the
        close's field, bit for bit: a pixel without a time decodes to none whatever its
        field. (Missing blocks — an ROI, the sky — are filled from far neighbours, so a
        band's partial grid often differs there while no pixel with a time reads them.)
        """
        redo = np.ones(self.geometry.height, np.uint8)
        lo, hi = self._row_taps
        x0, x1 = self._column_taps
        correct = field_.corrects_distance
        unchanged = early.changed_rows == 0
        nby = field_.filled_us.shape[0]
        for band, (start, filled_us, filled_inverse) in enumerate(early.bands):
            if correct != (filled_inverse is not None):
                continue
            rows = slice(start, start + filled_us.shape[0])
            same = np.zeros((nby, filled_us.shape[1]), bool)  # (the band's block rows)
            same[rows] = _equal_bits(filled_us, field_.filled_us[rows])
            if correct:
                same[rows] &= _equal_bits(filled_inverse, field_.filled_inverse[rows])
            mine = (early.band_of_row == band) & unchanged
            whole = same.all(axis=1)
            keep = mine & whole[lo] & whole[hi]
            redo[keep] = 0
            check = np.flatnonzero(mine & ~keep)
            if check.size:
                pair = same[lo[check]] & same[hi[check]]        # (rows, nbx)
                exact = pair[:, x0] & pair[:, x1]               # (rows, W)
                ok = np.all(exact | ~np.isfinite(tmap[check]), axis=1)
                redo[check[ok]] = 0
        return redo

    def _floor_on(self, prior):
        return bool(self.config.pixel_floor and prior.has_law)

    def _enforce_floor(self, tmap, line_int, resid, depth0, prior):
        """Apply the per-pixel latency floor (``pixel_floor``); return the pixels moved."""
        c = self.config
        if not self._floor_on(prior):
            return 0
        b = self._buffers()
        gate = b['gate'] if self._gate_valid else None
        screened = (b['floor_flags'], b['floor_rows']) if self._floor_screened else None
        self._floor_screened = False
        return ln.enforce_latency_floor(tmap, line_int, resid, depth0, self.geometry, prior,
                                        c.pixel_floor_tolerance_us, gate, self.backend,
                                        screened)

    field_rows_in_decode = True
    """Let the decode interpolate the latency field's rows from the block grids (False:
    from the upsampled (H, W) maps; the same result, tests compare both)."""

    fuse_floor_screen = True
    """Let the decode make the latency floor's screen while each row is in cache (False:
    the floor screens the rows itself; the same result, tests compare both)."""

    def _floor_screen_wanted(self, prior):
        return bool(self.fuse_floor_screen and self._floor_on(prior) and self._gate_wanted()
                    and len(prior.coeffs) <= 3)

    use_envelope_gate = True
    """Let the decode flag the pixels the envelope can skip (False: the envelope tests all;
    the same result, tests compare both)."""

    def _surface_quantile(self):
        """Return the envelope's surface-gate quantile, or None with the gate off."""
        return se.SURFACE_QUANTILE if self.config.envelope_surface_gate else None

    def _edge_screen(self):
        """Return the envelope's edge-screen threshold [lines], or None with it off."""
        return se.EDGE_SCREEN_LINES if self.config.envelope_edge_screen else None

    def _gate_wanted(self):
        return bool(self.config.envelope and self.use_envelope_gate)

    def _open_gate_in_layer_blocks(self, layer):
        """Set the envelope gate to 1 (examine exactly) in blocks the layer re-decoded."""
        g = self.geometry
        block = self.config.latency_block_px
        nby, nbx = self.block_model.shape
        blocks = (layer.bin >= 0) & np.isfinite(layer.latency_us)
        mask = np.repeat(np.repeat(blocks.reshape(nby, nbx), block, 0), block, 1)
        gate = self._buffers()['gate']
        gate[mask[:g.height, :g.width]] = 1

    def refine_finish(self, line_int, min_support, early=None, unchanged=False):
        """Sub-line fit (when ``refine``), support filter and triangulation in one kernel.

        The numba counterpart of :func:`.lines.refine_lines` + :meth:`finalize` (the same
        results). Returns ``(line float32 (H, W), depth float32 (H, W) [m], rejected
        pixels, valid pixels, decoded pixels, rows finished early)`` (decoded: ``line_int
        ≥ 0``, counted in the kernel's last pass over each row rather than in a
        full-image numpy pass). ``early``: an :class:`EarlyDecode` whose rows the loop
        already ran over while the scan arrived (:meth:`_finish_early`); it resumes after
        them when their lines in ``line_int`` are still bit for bit what it read
        (``unchanged``: the caller knows they are).
        """
        line_int = np.ascontiguousarray(line_int, np.int32)
        resume = early is not None and early.finish_rows > 0 and (
            unchanged or np.array_equal(line_int[:early.finish_rows],
                                        early.lines_read[:early.finish_rows]))
        if resume:
            out_line, out_depth, start = early.out_line, early.out_depth, early.refine_step
        else:
            if early is not None and early.finish_rows > 0:
                # the close changed rows the finish had read (envelope moves, layer
                # re-decodes, late events): wasted work, so the next scans wait
                self._refine_early_skips = self.REFINE_EARLY_RETRY_SCANS
            out_line = np.empty(line_int.shape, np.float32)
            out_depth = np.empty(line_int.shape, np.float32)
            start = 0
        lag = self.config.refine_half_window if self.config.refine else 0
        rejected, valid, _, decoded = self._refine_rows(
            line_int, min_support, out_line, out_depth, start, line_int.shape[0] + lag)
        return (out_line, out_depth, int(rejected), int(valid), int(decoded),
                max(start - lag, 0))

    def _refine_rows(self, line_int, min_support, out_line, out_depth, step_from, step_to):
        """Run ``refine_finish_rows`` over loop steps ``[step_from, step_to)`` (scratch).

        A run from step 0 first clears the off-pixel flags an unfinished run left in the
        scratch (an early finish the close did not resume: the kernel wants them zero).
        """
        c = self.config
        g = self.geometry
        b = self._buffers()
        if step_from == 0 and self._open_off_pixels:
            flags = b['off_pixels'][:self._open_off_pixels]
            b['off_mask'][flags[:, 0], flags[:, 1]] = 0
        counts = numba_kernels().refine_finish_rows(
            line_int, bool(c.refine), int(c.refine_half_window), int(c.refine_jump_lines),
            float(c.refine_reject_lines), int(min_support), bool(g.analytic), g.line_centre,
            g.line_focal, g.coef_alpha, g.coef_beta, g.ray_a, g.ray_b, g.ray_x, g.ray_y,
            g.plane_normal, g.plane_offset, g.plane_table_steps, c.min_depth_m,
            c.max_depth_m, b['run_start'], b['window_sum'], b['off_mask'], b['off_pixels'],
            b['fit_row'], b['support_row'], out_line, out_depth, b['support'],
            int(step_from), int(step_to), b['refine_state'], b['refine_pairs'], b['run_row'],
            b['refit_columns'])
        lag = c.refine_half_window if c.refine else 0
        self._open_off_pixels = 0 if step_to >= line_int.shape[0] + lag else int(counts[2])
        return counts

    def _surface_support(self, support):
        """Return the surface filter's ``min_support`` (0 = off) for the finish's one."""
        return support if support > 0 and self.config.surface_support_lines > 0 else 0

    @property
    def _lateral_px(self):
        """Return the row mean's half width [px] (0 = off; none without the fit)."""
        c = self.config
        return int(c.refine_lateral_px) if c.refine and c.refine_lateral_px > 0 else 0

    def _surface_lateral(self, line, depth, surface_support, out=None, rows=None):
        """:func:`.lines.surface_lateral_rows` with this estimator's settings."""
        c = self.config
        return ln.surface_lateral_rows(
            line, depth, self.geometry, self._row_slope, c.surface_support_lines,
            surface_support, self._lateral_px, c.refine_lateral_lines, c.min_depth_m,
            c.max_depth_m, out=out, rows=rows, backend=self.backend)

    def _filter_early(self, early):
        """Filter and average the early rows the finish will not change again.

        Into ``early.filtered_line`` / ``filtered_depth`` (the finish's own rows stay as
        they are, for the close to read), the counts summed in ``early.filtered_counts``:
        the rows the finish made final (with the sub-line fit: its refits around the
        pixels it flagged run ``3·half + 1`` steps after them, see
        ``refine_finish_rows``) but the last, whose filter reads the row below.
        """
        c = self.config
        half = c.refine_half_window
        final = early.refine_step - (4 * half + 1 if c.refine else 0)
        stop = final - 1
        surface_support = self._surface_support(c.min_support if c.outlier_filter else 0)
        if stop <= early.filtered_rows or not (surface_support or self._lateral_px):
            return
        if early.filtered_line is None:
            early.filtered_line = np.empty(early.line_int.shape, np.float32)
            early.filtered_depth = np.empty(early.line_int.shape, np.float32)
        filtered, dropped = self._surface_lateral(
            early.out_line, early.out_depth, surface_support,
            out=(early.filtered_line, early.filtered_depth), rows=(early.filtered_rows, stop))
        early.filtered_counts = (early.filtered_counts[0] + filtered,
                                 early.filtered_counts[1] + dropped)
        early.filtered_rows = stop

    def _finish_early(self, tmap, early, rows):
        """Run the envelope's first pass and the finish over the first ``rows`` early rows.

        The envelope's rows whose ± radius lie inside them, the finish's steps that read
        only them (``< rows − 1`` without the sub-line fit, whose support pairs read one
        row further); the rows read are copied for the close's check.
        """
        c = self.config
        b = self._buffers()
        if early.out_line is None:
            early.out_line = np.empty(early.line_int.shape, np.float32)
            early.out_depth = np.empty(early.line_int.shape, np.float32)
        read_from = early.rows_read
        for name, source in (('lines_read', early.line_int), ('depths_read', b['depth0']),
                             ('times_read', tmap)):
            early.keep_rows(name, source, read_from, rows)
        early.rows_read = max(early.rows_read, rows)
        envelope_to = rows - c.envelope_radius_px
        if c.envelope and self._gate_valid and envelope_to > early.envelope_rows:
            if early.envelope_moves is None:
                early.envelope_moves = np.empty((early.line_int.size, 3), np.int32)
                early.envelope_suspects = np.zeros(early.line_int.shape, np.uint8)
            early.keep_rows('gates_read', b['gate'], early.envelope_rows, envelope_to)
            early.envelope_count = se.envelope_pass_rows(
                early.line_int, b['depth0'], tmap, self.geometry,
                early.prior.offset_us, self._monotone, b['gate'],
                early.envelope_moves,
                early.envelope_suspects if c.envelope_passes > 1 else se._NO_GATE,
                row_from=early.envelope_rows, row_to=envelope_to,
                first_move=early.envelope_count, radius=c.envelope_radius_px,
                surface_quantile=self._surface_quantile(), edge_screen=self._edge_screen())
            early.envelope_rows = envelope_to
            if c.envelope_passes == 2:
                self._second_pass_early(tmap, early, rows)
        readable = self._finish_readable(early, rows)
        lag = c.refine_half_window if c.refine else 0
        step_to = readable if lag else readable - 1
        if step_to <= early.refine_step:
            return
        support = c.min_support if c.outlier_filter else 0
        self._refine_rows(early.line_int, support, early.out_line, early.out_depth,
                          early.refine_step, step_to)
        early.refine_step = step_to
        early.finish_rows = max(early.finish_rows, readable)
        self._filter_early(early)

    def _second_pass_early(self, tmap, early, rows):
        """Run the envelope's second pass over the early rows its inputs are known for.

        On copies of the first ``rows`` rows read with the first pass's moves so far
        applied (``pass1_line`` / ``pass1_depth`` / ``pass1_gate``, made from the first
        move on: without one the second pass does not run at all): over the rows
        ``envelope_radius_px`` above the first pass's (``pass2_rows``), whose region
        (``region``: :func:`envelope_region_rows`) and window only read first-pass moves
        already found. The close answers again what changed since
        (:meth:`_early_second_pass`).
        """
        if not early.envelope_count:
            return
        c = self.config
        g = self.geometry
        b = self._buffers()
        kernels = numba_kernels()
        if early.region is None:
            early.region = np.zeros(early.line_int.shape, np.uint8)
            early.pass2_moves = np.empty((early.line_int.size, 3), np.int32)
        for name, source in (('pass1_line', early.line_int), ('pass1_depth', b['depth0']),
                             ('pass1_gate', b['gate'])):
            early.keep_rows(name, source, early.pass1_rows, rows)
        early.pass1_rows = rows
        applied = early.pass1_applied
        kernels.envelope_apply(early.envelope_moves[applied:], early.envelope_count - applied,
                               early.pass1_line, early.pass1_depth, early.pass1_gate,
                               g.ray_a, g.ray_b, g.line_centre, g.line_focal, g.coef_alpha,
                               g.coef_beta)
        early.pass1_applied = early.envelope_count
        radius = c.envelope_radius_px
        to = early.envelope_rows - radius
        if to <= early.pass2_rows:
            return
        kernels.envelope_region_rows(early.envelope_moves, early.envelope_count,
                                     max(radius, 1), early.pass1_gate,
                                     early.envelope_suspects, early.region,
                                     early.pass2_rows, to)
        early.pass2_count = se.envelope_pass_rows(
            early.pass1_line, early.pass1_depth, tmap, g, early.prior.offset_us,
            self._monotone, early.region, early.pass2_moves, se._NO_GATE, later_pass=True,
            row_from=early.pass2_rows, row_to=to, first_move=early.pass2_count,
            radius=radius, surface_quantile=self._surface_quantile(),
            edge_screen=self._edge_screen())
        early.pass2_rows = to

    def _early_second_pass(self, early, line_int, depth0, tmap, layer_pixels, region):
        """Return the early second envelope pass for the close's ``region``, or None.

        ``(rows, moves, count)`` for :func:`.surface_envelope.envelope_redecode`'s
        ``second_pass``: the early pass's moves of the pixels whose inputs are still what it
        read (:func:`envelope_stale` on the first pass's results: lines, depths, times,
        their region flag, the near rule), the others answered again now.
        """
        if early is None or early.pass2_rows <= 0:
            return None
        c = self.config
        b = self._buffers()
        rows = early.pass2_rows
        kept, stale = numba_kernels().envelope_stale(
            line_int, early.pass1_line, depth0.view(np.uint32),
            early.pass1_depth.view(np.uint32), tmap.view(np.uint32),
            early.times_read.view(np.uint32), region, early.region,
            layer_pixels if layer_pixels is not None else se._NO_GATE, early.envelope_rows,
            rows, c.envelope_radius_px, early.pass2_moves, early.pass2_count, se._NO_GATE,
            b['stale_spread'], b['stale_row'], b['stale_rows'], b['stale_prefix'],
            b['stale'])
        early.pass2_stale = int(stale)
        count = se.envelope_pass_rows(
            line_int, depth0, tmap, self.geometry, early.prior.offset_us, self._monotone,
            b['stale'], early.pass2_moves, se._NO_GATE, later_pass=True, row_from=0,
            row_to=rows, first_move=kept, radius=c.envelope_radius_px,
            near_mask=layer_pixels, surface_quantile=self._surface_quantile(),
            edge_screen=self._edge_screen())
        return (rows, early.pass2_moves, count)

    def _finish_readable(self, early, rows):
        """Return how many of the first ``rows`` early rows the finish may read now.

        Rows the envelope will not move at the close: its first pass may still move any
        pixel from ``envelope_rows`` on and moves the pixels it found early, and each
        further pass moves pixels within ``envelope_radius_px`` of the last one's, so
        the finish stays ``(envelope_passes − 1) · radius`` rows above both (a finish that
        read a row the close then changed is not resumed at all).
        """
        c = self.config
        if not c.envelope:
            return rows
        if not self._gate_valid:
            return 0        # no early envelope: any row may move at the close
        moved_from = early.envelope_rows
        if early.envelope_count:
            moved_from = min(moved_from,
                             int(early.envelope_moves[:early.envelope_count, 0].min()))
        return max(min(rows, moved_from - (c.envelope_passes - 1) * c.envelope_radius_px),
                   0)

    def _early_envelope(self, early, line_int, depth0, tmap, redo, layer_pixels, read_same):
        """Return the envelope's first pass over the early rows for the close, or None.

        ``(rows, moves, count, suspects)`` (``first_pass`` of
        :func:`.surface_envelope.envelope_redecode`; the pixels answered again in
        ``early.stale``); None when no early pass ran. When nothing it read changed — no
        row decoded again (``redo``), no layer split (``layer_pixels`` None: the pixels it
        decodes again take the near rule, even those it leaves on their line), its lines
        as read (``read_same``) — its moves and suspect flags as they are. Else the pixels
        whose answer may have changed (:func:`envelope_stale`: another gate, a near-rule
        pixel — the early pass ran without the rule — or another line, depth or time
        within ``envelope_radius_px``) are answered again, with the close's inputs,
        and their early moves and flags replaced: the same pass over those rows as the
        close's own, bit for bit, for the work of the pixels that changed.
        """
        if early.envelope_rows <= 0 or not self._gate_valid:
            return None
        rows = early.envelope_rows
        read = early.rows_read
        if read_same and layer_pixels is None and not redo[:read].any():
            return (rows, early.envelope_moves, early.envelope_count,
                    early.envelope_suspects)
        c = self.config
        b = self._buffers()
        gate = b['gate']
        moves = early.envelope_moves
        suspects = early.envelope_suspects if c.envelope_passes > 1 else se._NO_GATE
        kept, stale = numba_kernels().envelope_stale(
            line_int, early.lines_read, depth0.view(np.uint32),
            early.depths_read.view(np.uint32), tmap.view(np.uint32),
            early.times_read.view(np.uint32), gate, early.gates_read,
            layer_pixels if layer_pixels is not None else se._NO_GATE, read, rows,
            c.envelope_radius_px, moves, early.envelope_count, suspects,
            b['stale_spread'], b['stale_row'], b['stale_rows'], b['stale_prefix'], b['stale'])
        count = se.envelope_pass_rows(
            line_int, depth0, tmap, self.geometry, early.prior.offset_us, self._monotone,
            b['stale'], moves, suspects, row_from=0, row_to=rows, first_move=kept,
            radius=c.envelope_radius_px, near_mask=layer_pixels,
            surface_quantile=self._surface_quantile(), edge_screen=self._edge_screen())
        early.stale = int(stale)
        return (rows, moves, count, early.envelope_suspects)

    def finalize(self, line_int, fit, min_support):
        """Line choice (fit, else integer), support filter and triangulation.

        Returns ``(line float32 (H, W), depth float32 (H, W) [m], rejected pixels)``.
        """
        c = self.config
        g = self.geometry
        if self.backend == 'numba':
            empty = np.zeros((0, 0), np.float32)
            support = ln.support_count(line_int, c.refine_jump_lines, self.backend) \
                if min_support > 0 else np.zeros((0, 0), np.uint8)
            out_line = np.empty(line_int.shape, np.float32)
            out_depth = np.empty(line_int.shape, np.float32)
            rejected = numba_kernels().finalize(
                line_int, fit if fit is not None else empty, support, int(min_support),
                bool(g.analytic), g.line_centre, g.line_focal, g.coef_alpha, g.coef_beta,
                g.ray_a, g.ray_b, g.ray_x, g.ray_y, g.plane_normal, g.plane_offset,
                g.plane_table_steps, c.min_depth_m, c.max_depth_m, out_line, out_depth)
            return out_line, out_depth, rejected
        line = line_int.astype(np.float32)
        line[line_int < 0] = np.nan
        if fit is not None:
            line = np.where(np.isfinite(fit), fit, line).astype(np.float32)
        rejected = 0
        if min_support > 0:
            weak = (ln.support_count(line_int, c.refine_jump_lines, 'numpy') < min_support) \
                & (line_int >= 0)
            rejected = int(np.count_nonzero(weak))
            line[weak] = np.nan
        return line, self.triangulate(line), rejected

    def triangulate(self, line):
        """Depth (H, W) float32 [m] of fractional lines (H, W); NaN outside the range."""
        c = self.config
        z = geo.depth_from_line(self.geometry, np.asarray(line, np.float32))
        with np.errstate(invalid='ignore'):
            return np.where((z >= c.min_depth_m) & (z <= c.max_depth_m), z,
                            np.nan).astype(np.float32)
