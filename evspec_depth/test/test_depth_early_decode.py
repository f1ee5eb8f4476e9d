"""The rows decoded while a scan arrives (``DepthEstimator.decode_while_arriving``).

Every test compares the per-packet path with the whole scan's depth bit for bit: the early
rows may only ever save time at the close, never change a pixel.
"""

import numpy as np
import pytest

from evspec_depth.core import pipeline
from evspec_depth.core.pipeline import DepthEstimator


@pytest.fixture
def plane_scan(calib, plane_frames):
    """Return ``(estimator, events, origin_us)`` of the second plane frame (numba only)."""
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable: only the numba path decodes early')
    frames, _ = plane_frames
    f = frames[1]
    return DepthEstimator(calib), f.events, int(f.triggers['t'][0])


def _packets(events, packet_us=1000):
    t_rel = events['t'] - events['t'][0]
    cuts = np.searchsorted(t_rel, np.arange(packet_us, int(t_rel[-1]) + packet_us,
                                            packet_us))
    return np.split(events, cuts)


def _partial(est, events, origin):
    partial = est.open_time_map(origin)
    for chunk in _packets(events):
        partial.add(chunk)
    return partial


def _assert_same(result, reference):
    np.testing.assert_array_equal(result.depth, reference.depth)
    np.testing.assert_array_equal(result.line, reference.line)
    np.testing.assert_array_equal(result.line_integer, reference.line_integer)
    assert result.stats == reference.stats


def test_rows_decoded_while_the_scan_arrives_give_the_whole_scans_depth(plane_scan,
                                                                        monkeypatch):
    est, events, origin = plane_scan
    reference = est.depth_from_events(events, origin)
    partial = _partial(est, events, origin)
    early = partial.early
    assert early is not None and len(early.bands) >= 1
    assert early.rows >= 0.6 * est.geometry.height      # rows past the scan's end wait
    state = est._buffers()['refine_state']
    assert 0 < state[4] <= state[3]     # off pixels refitted while it arrived
    result = est.depth_from_partial(partial)
    _assert_same(result, reference)
    assert result.early_rows == early.rows       # nothing changed since: all kept
    # the envelope's first pass ran over them too (all but the last envelope_radius_px),
    # the finish over the rows its further passes cannot move, (envelope_passes − 1) ·
    # radius above (all but the last refine_half_window rows it read), and the surface
    # filter + row mean over the rows the refits around the fit's off pixels (3·half + 1
    # rows behind it) no longer change, but the last
    c = est.config
    half, radius = c.refine_half_window, c.envelope_radius_px
    assert result.early_envelope_rows == early.rows - radius
    readable = early.rows - radius - (c.envelope_passes - 1) * radius
    assert early.finish_rows == readable
    assert result.early_refined_rows == readable - half
    assert result.early_filtered_rows == readable - 4 * half - 2 > 0
    assert result.ms['decode_early'] > 0
    monkeypatch.setattr(DepthEstimator, 'refine_while_arriving', False)
    unrefined = est.depth_from_partial(_partial(est, events, origin))
    _assert_same(unrefined, reference)
    assert unrefined.early_refined_rows == 0 and unrefined.early_rows == early.rows
    assert unrefined.early_filtered_rows == 0
    monkeypatch.setattr(DepthEstimator, 'decode_while_arriving', False)
    off = _partial(est, events, origin)
    assert off.early is None
    plain = est.depth_from_partial(off)
    _assert_same(plain, reference)
    assert plain.early_rows == 0


def test_late_events_in_decoded_rows_are_decoded_again_at_the_close(plane_scan):
    est, events, origin = plane_scan
    partial = _partial(est, events, origin)
    early = partial.early
    # a pixel of an early row fires 5 µs earlier after its row was decoded, a pixel of
    # another (outside the plane's ROI: no time yet) gets its first event
    first = partial.time_us
    early_rows = early.band_of_row >= 0
    lit = np.argwhere(np.isfinite(first) & early_rows[:, None])
    dark = np.argwhere(~np.isfinite(first) & early_rows[:, None])
    (v0, u0), (v1, u1) = lit[len(lit) // 2], dark[-1]
    late = events[:2].copy()
    late['x'], late['y'], late['p'] = [u0, u1], [v0, v1], 1
    late['t'] = [origin + int(first[v0, u0]) - 5, events['t'][-1]]
    partial.add(late)
    assert partial.changed_rows[v0] and partial.changed_rows[v1]
    result = est.depth_from_partial(partial)
    reference = est.depth_from_events(np.concatenate([events, late]), origin)
    _assert_same(result, reference)
    assert 0 < result.early_rows <= early.rows - 2
    # the finish had read the changed rows: it runs whole at the close; the envelope's
    # first pass keeps its early rows but answers again the pixels within its radius of
    # the rows decoded again (the late votes changed the field around v0 too: its rows
    # there are decoded again)
    assert early.finish_rows > min(v0, v1) and result.early_refined_rows == 0
    assert result.early_envelope_rows == early.envelope_rows
    width = est.geometry.width
    assert 0 < result.early_envelope_stale < 0.5 * early.envelope_rows * width


def test_a_band_decoded_with_a_field_the_close_does_not_find_is_decoded_again(
        plane_scan, monkeypatch):
    """Rows decoded with a wrong field (2 µs off in one block row) are redone, not kept."""
    est, events, origin = plane_scan
    reference = est.depth_from_events(events, origin)
    true_field = DepthEstimator.latency_field
    block_row = 8

    def skewed(self, *args, **kwargs):
        field_ = true_field(self, *args, **kwargs)
        start = (kwargs.get('block_rows') or (0, 0))[0]
        if kwargs.get('block_rows') and start <= block_row < \
                start + field_.filled_us.shape[0]:
            field_.filled_us[block_row - start] += 2.0
        return field_

    monkeypatch.setattr(DepthEstimator, 'latency_field', skewed)
    partial = _partial(est, events, origin)
    monkeypatch.setattr(DepthEstimator, 'latency_field', true_field)
    result = est.depth_from_partial(partial)
    _assert_same(result, reference)
    lo, hi = est._row_taps
    touched = np.count_nonzero((partial.early.band_of_row >= 0)
                               & ((lo == block_row) | (hi == block_row)))
    assert touched > 0 and result.early_rows == partial.early.rows - touched


def test_early_rows_are_dropped_when_the_scratch_or_the_prior_changed(plane_scan, calib,
                                                                      plane_frames):
    est, events, origin = plane_scan
    # another scan's depth in between overwrites the scratch the early rows left there
    partial = _partial(est, events, origin)
    frames, _ = plane_frames
    est.depth_from_events(frames[0].events, int(frames[0].triggers['t'][0]))
    result = est.depth_from_partial(partial)
    _assert_same(result, est.depth_from_events(events, origin))
    assert result.early_rows == 0
    # the projector's power at the close is not the one the rows were decoded with
    partial = _partial(est, events, origin)
    result = est.depth_from_partial(partial, power=0.5)
    _assert_same(result, est.depth_from_events(events, origin, power=0.5))
    assert result.early_rows == 0
    # reconfigured between the packets: the next band starts over with the new config
    partial = est.open_time_map(origin)
    packets = _packets(events)
    for chunk in packets[:9]:
        partial.add(chunk)
    est.reconfigure(est.config.with_changes(min_support=2))
    for chunk in packets[9:]:
        partial.add(chunk)
    assert partial.early is None or partial.early.config is est.config
    result = est.depth_from_partial(partial)
    _assert_same(result, est.depth_from_events(events, origin))


def _second_frame_at_1m(calib, scene, seed):
    """Return ``(events, origin_us)`` of a scene's second rendered scan at 1 m."""
    from evspec_depth.core.backend import numba_kernels
    from evspec_driver.core.virtual_rig import VirtualRig
    if numba_kernels() is None:
        pytest.skip('numba not importable: only the numba path decodes early')
    rig = VirtualRig(scene, calib, seed=seed, scene_params={'distance_m': 1.0},
                     encode=False)
    rig.frame()
    frame = rig.frame()
    return frame.events, int(frame.triggers['t'][0])


def test_a_layered_scene_decodes_early_as_it_would_at_the_close(calib):
    """The branch at 1 m (layers, envelope moves, the floor): the same depth."""
    events, origin = _second_frame_at_1m(calib, 'branch', 3)
    est = DepthEstimator(calib)
    reference = est.depth_from_events(events, origin)
    assert reference.stats['layer_blocks'] and reference.stats['envelope_moved']
    result = est.depth_from_partial(_partial(est, events, origin))
    _assert_same(result, reference)
    assert result.early_rows > 0
    # the layer split re-decoded pixels: the finish runs whole; the envelope's first pass
    # answers again only the pixels the layer changed and those around them (and the
    # near-rule pixels), keeping the early answers of the others
    assert reference.stats['layer_relabelled'] > 0
    assert result.early_refined_rows == 0
    assert result.early_envelope_rows > 0.9 * est.geometry.height
    assert 0 < result.early_envelope_stale < 0.2 * result.early_envelope_rows * \
        est.geometry.width
    # its second pass too, over the rows whose first-pass moves were all found early
    radius = est.config.envelope_radius_px
    assert result.early_second_pass_rows == result.early_envelope_rows - radius
    assert 0 < result.early_second_pass_stale < 0.2 * result.early_second_pass_rows * \
        est.geometry.width


def test_the_band_policy_leaves_rows_without_settled_taps_to_the_close(plane_scan):
    est, events, origin = plane_scan
    partial = est.open_time_map(origin)
    block = est.config.latency_block_px
    lo, hi = est._row_taps
    for chunk in _packets(events):
        partial.add(chunk)
        if partial.early is not None:
            decoded = np.flatnonzero(partial.early.band_of_row >= 0)
            settled = partial.voted_rows // block - est.EARLY_MARGIN_BLOCK_ROWS
            assert hi[decoded].max() < settled
    assert isinstance(partial.early, pipeline.EarlyDecode)


def _kernel_scratch_clean(est):
    return not est._buffers()['off_mask'].any() and est._open_off_pixels == 0


def test_an_early_finish_left_open_does_not_leak_into_the_next_scans(plane_scan, calib,
                                                                     plane_frames):
    """An unclosed scan's finish flags in the scratch: the next whole finish clears them.

    (A scan whose close never comes: a reset, a dropped scan.)
    """
    est, events, origin = plane_scan
    partial = _partial(est, events, origin)
    assert partial.early.rows_read > 0 and est._open_off_pixels > 0
    assert est._buffers()['off_mask'].any()
    frames, _ = plane_frames
    other = frames[0].events, int(frames[0].triggers['t'][0])
    _assert_same(est.depth_from_events(*other), DepthEstimator(calib).depth_from_events(*other))
    assert _kernel_scratch_clean(est)
    result = est.depth_from_partial(partial)     # its scratch was taken: the whole finish
    _assert_same(result, est.depth_from_events(events, origin))
    assert result.early_refined_rows == 0 and _kernel_scratch_clean(est)
    resumed = est.depth_from_partial(_partial(est, events, origin))
    assert resumed.early_refined_rows > 0 and _kernel_scratch_clean(est)


def test_scans_wait_with_the_finish_after_one_the_close_could_not_resume(plane_scan):
    est, events, origin = plane_scan
    retry = est.REFINE_EARLY_RETRY_SCANS
    partial = _partial(est, events, origin)
    lit = np.argwhere(np.isfinite(partial.time_us)
                      & (np.arange(partial.time_us.shape[0]) < partial.early.rows_read)[:, None])
    v, u = (int(i) for i in lit[len(lit) // 2])
    late = events[:1].copy()
    late['x'], late['y'], late['p'] = u, v, 1
    late['t'] = origin + int(partial.time_us[v, u]) - 5
    partial.add(late)               # a row the finish had read changes
    assert est.depth_from_partial(partial).early_refined_rows == 0
    for _ in range(retry):
        partial = _partial(est, events, origin)
        assert partial.early.rows_read == 0 and partial.early.rows > 0
        result = est.depth_from_partial(partial)
        assert result.early_refined_rows == 0 and result.early_rows > 0
    assert est.depth_from_partial(_partial(est, events, origin)).early_refined_rows > 0


def test_without_the_latency_floor_the_early_finish_still_resumes(plane_scan, calib):
    _, events, origin = plane_scan
    est = DepthEstimator(calib, pipeline.DepthConfig(pixel_floor=False))
    result = est.depth_from_partial(_partial(est, events, origin))
    _assert_same(result, est.depth_from_events(events, origin))
    assert result.early_refined_rows > 0 and result.stats['floor_moved'] == 0


def test_the_envelopes_first_pass_goes_on_from_the_early_rows_with_their_moves(calib,
                                                                               monkeypatch):
    """Envelope moves found in early rows (the wire globe at 1 m, no layer split) count."""
    from evspec_depth.core.backend import numba_kernels
    events, origin = _second_frame_at_1m(calib, 'wire_globe', 0)
    est = DepthEstimator(calib, pipeline.DepthConfig(layer_split=False))
    reference = est.depth_from_events(events, origin)
    counted = {}
    kernel = numba_kernels().envelope_lines_rows

    def spy(*args):
        moves = kernel(*args)
        counted.setdefault(args[-3], moves - args[-1])      # moves of the early rows
        return moves

    monkeypatch.setattr(numba_kernels(), 'envelope_lines_rows', spy)
    result = est.depth_from_partial(_partial(est, events, origin))
    _assert_same(result, reference)
    assert result.early_envelope_rows > 0 and reference.stats['envelope_moved'] > 0
    early_moves = sum(n for start, n in counted.items() if start < result.early_envelope_rows)
    assert early_moves > 0


def test_rows_quiet_after_their_surface_swept_past_are_decoded_before_the_depth_range_says(
        calib, monkeypatch):
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable: only the numba path decodes early')
    from evspec_depth.tools.depth_bench import simulate
    _, events, origin, _ = simulate(calib, 'plane', 0.6, 2, 0)[1]     # rows full of events
    est = DepthEstimator(calib)
    reference = est.depth_from_events(events, origin)
    quiet = _partial(est, events, origin)
    # every row fell quiet before the scan's end: all decoded early, the last band with
    # the whole field, which the close takes instead of resolving its own
    assert quiet.early.rows == est.geometry.height and quiet.early.whole_field is not None
    resolved, split = [], []
    field_of, layer_of = DepthEstimator.latency_field, DepthEstimator._layer
    monkeypatch.setattr(DepthEstimator, 'latency_field',
                        lambda self, *a, **k: resolved.append(1) or field_of(self, *a, **k))
    monkeypatch.setattr(DepthEstimator, '_layer',
                        lambda self, *a, **k: split.append(1) or layer_of(self, *a, **k))
    _assert_same(est.depth_from_partial(quiet), reference)
    assert resolved == [] and split == []       # and the early layer split of every row
    # a late event changes a voted pixel's votes: the close resolves the field again
    late_partial = _partial(est, events, origin)
    first = late_partial.time_us
    v, u = np.argwhere(np.isfinite(first))[len(np.argwhere(np.isfinite(first))) // 3]
    u -= u % est.config.latency_step                       # a voting pixel
    if not np.isfinite(first[v, u]):
        pytest.skip('no time at the voting pixel')
    late = events[:1].copy()
    late['x'], late['y'], late['p'], late['t'] = u, v, 1, origin + int(first[v, u]) - 7
    late_partial.add(late)
    resolved.clear()
    split.clear()
    with_late = est.depth_from_partial(late_partial)
    assert resolved == [1] and split == [1]
    _assert_same(with_late, est.depth_from_events(np.concatenate([events, late]), origin))
    monkeypatch.setattr(DepthEstimator, 'latency_field', field_of)
    monkeypatch.setattr(DepthEstimator, '_layer', layer_of)
    # a layered scene (the branch at 1 m, rows full of the wall's events): the same
    _, branch, branch_origin, _ = simulate(calib, 'branch', 1.0, 2, 0)[1]
    layered = _partial(est, branch, branch_origin)
    assert layered.early.whole_layer is not None and layered.early.whole_layer.count > 0
    _assert_same(est.depth_from_partial(layered), est.depth_from_events(branch, branch_origin))
    monkeypatch.setattr(DepthEstimator, 'ROW_QUIET_US', 0.0)
    ranged = _partial(est, events, origin)
    _assert_same(est.depth_from_partial(ranged), reference)
    # by the depth range alone the rows below ≈ 410 wait for the close (0.2 m could light
    # them after the scan); quiet full rows are voted 2 ms after their last event
    assert quiet.early.rows > ranged.early.rows + 64
    # the rule itself: rows full of events, quiet since ROW_QUIET_US, their earliest
    # possible line as long ago
    monkeypatch.setattr(DepthEstimator, 'ROW_QUIET_US', 2000.0)
    partial = est.open_time_map(origin)
    height, width = est.geometry.shape
    partial.row_pixels[:] = width
    partial.row_last_us[:] = 5000.0
    late = max(7000.0, float(est.row_open_us.max()) + 2000.0)
    assert partial._quiet_rows(late) == height
    assert partial._quiet_rows(6999.0) == 0                 # events 1.999 ms ago
    partial.row_pixels[3] = int(0.8 * width)                # a row with empty pixels waits
    assert partial._quiet_rows(late) == 3
    monkeypatch.setattr(DepthEstimator, 'ROW_QUIET_US', 0.0)
    assert partial._quiet_rows(late) == 0


def test_the_stale_early_envelope_pixels_are_those_whose_inputs_changed():
    """``envelope_stale`` against its definition, on random maps (numba kernel alone)."""
    from evspec_depth.core.backend import numba_kernels
    kernels = numba_kernels()
    if kernels is None:
        pytest.skip('numba not importable')
    rng = np.random.default_rng(4)
    height, width, radius, read, rows = 40, 50, 3, 36, 33
    lines_read = rng.integers(-1, 700, (height, width)).astype(np.int32)
    depths_read = rng.uniform(0.3, 2.0, (height, width)).astype(np.float32)
    line, depth = lines_read.copy(), depths_read.copy()
    line[5, 7] += 1                 # another line
    depth[20, 0] = np.nextafter(depth[20, 0], np.float32(3))   # one ulp: another depth
    line[35, 49] -= 1               # read by rows 32..38: rows < 33 only count
    line[38, 10] += 1               # beyond the rows read: not a change of the pass's
    gates_read = rng.integers(0, 2, (height, width)).astype(np.uint8)
    gate = gates_read.copy()
    gate[12, 30] ^= 1
    near = np.zeros((height, width), np.uint8)
    near[25, 25] = 1
    times_read = rng.uniform(0, 14000, (height, width)).astype(np.float32)
    times_read[rng.random((height, width)) < 0.3] = np.nan
    times = times_read.copy()
    times[15, 44] = 100.0           # a late event, earlier than the pixel's first
    times[30, 3] = np.nan if np.isfinite(times[30, 3]) else 50.0

    changed = np.zeros((height, width), bool)
    changed[:read] = (line[:read] != lines_read[:read]) | (
        depth[:read].view(np.uint32) != depths_read[:read].view(np.uint32)) | (
        times[:read].view(np.uint32) != times_read[:read].view(np.uint32))
    pad = np.pad(changed, radius)
    spread = np.zeros((height, width), bool)
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            spread |= pad[radius + dv:radius + dv + height, radius + du:radius + du + width]
    stale = (spread | (gate != gates_read) | (near != 0))[:rows]

    moves = np.array([[v, u, 1] for v in range(0, rows, 2) for u in range(0, width, 3)],
                     np.int32)
    count = len(moves)
    moves = np.concatenate([moves, np.full((5, 3), -7, np.int32)])
    expected_moves = moves[:count][~stale[moves[:count, 0], moves[:count, 1]]]
    suspects = rng.integers(0, 2, (height, width)).astype(np.uint8)
    before = suspects.copy()
    out = np.full((height, width), 9, np.uint8)
    kept, flagged = kernels.envelope_stale(
        line, lines_read, depth.view(np.uint32), depths_read.view(np.uint32),
        times.view(np.uint32), times_read.view(np.uint32), gate, gates_read, near, read, rows,
        radius, moves, count, suspects,
        np.empty((height, width), np.uint8), np.empty(width, np.uint8),
        np.empty(height, np.uint8), np.empty(width + 1, np.int32), out)
    assert flagged == np.count_nonzero(stale)
    np.testing.assert_array_equal(out[:rows], (stale & (gate[:rows] != 0)).astype(np.uint8))
    np.testing.assert_array_equal(out[rows:], 9)        # rows after are not touched
    assert kept == len(expected_moves) and 0 < kept < count    # in order, compacted
    np.testing.assert_array_equal(moves[:kept], expected_moves)
    np.testing.assert_array_equal(suspects[:rows], np.where(stale, 0, before[:rows]))
    np.testing.assert_array_equal(suspects[rows:], before[rows:])
    assert stale[2, 4] and stale[8, 10] and not stale[9, 11]    # the line at (5, 7), ± 3
    assert stale[17, 0] and stale[32, 46] and not stale[1, 49]
    assert stale[12, 41] and stale[18, 47] and not stale[12, 40]     # the time at (15, 44)
    assert stale[27, 0] and stale[32, 6]                              # the one at (30, 3)


def test_scans_closed_where_the_stream_closes_them_give_the_whole_scans_depth(calib):
    """The statue at 0.5 m, three scans cut at the assembler's close (layers, moves).

    Rows still open at the close, rows decoded again, layer pixels the layer split left
    on their line (near-rule pixels all the same): every scan as the whole scan's.
    """
    from evspec_depth.core.backend import numba_kernels
    from evspec_depth.core.scans import ScanAssembler
    from evspec_driver.core.virtual_rig import VirtualRig
    if numba_kernels() is None:
        pytest.skip('numba not importable: only the numba path decodes early')
    est = DepthEstimator(calib)
    g = est.geometry
    close_after = ScanAssembler(g.frame_period_us, g.active_scan_us,
                                g.scan_start_us).close_after_us
    rig = VirtualRig('statue', calib, seed=0, scene_params={'distance_m': 0.5},
                     encode=False)
    stale = []
    for frame in rig.frames(3):
        origin = int(frame.triggers['t'][0])
        events = frame.events[:np.searchsorted(frame.events['t'], origin + close_after)]
        result = est.depth_from_partial(_partial(est, events, origin))
        _assert_same(result, est.depth_from_events(events, origin))
        assert 0 < result.early_rows < g.height
        stale.append(result.early_envelope_stale)
    assert max(stale) > 0


def test_the_second_passs_region_by_rows_is_the_whole_regions():
    """``envelope_region_rows`` over row ranges in turn equals ``envelope_region``."""
    from evspec_depth.core.backend import numba_kernels
    kernels = numba_kernels()
    if kernels is None:
        pytest.skip('numba not importable')
    rng = np.random.default_rng(7)
    height, width, radius = 60, 70, 3
    gate = (rng.random((height, width)) < 0.8).astype(np.uint8)
    suspects = (rng.random((height, width)) < 0.3).astype(np.uint8)
    for count in (12, 900):         # the few-moves and the many-moves paths
        cells = rng.choice(height * width, count, replace=False)
        cells.sort()                # row order, as a pass lists them
        moves = np.stack([cells // width, cells % width, np.zeros(count, np.int64)],
                         axis=1).astype(np.int32)
        whole = np.zeros((height, width), np.uint8)
        kernels.envelope_region(moves, count, radius, gate, suspects, whole)
        by_rows = np.zeros((height, width), np.uint8)
        for start, stop in ((0, 7), (7, 8), (8, 31), (31, 60)):
            kernels.envelope_region_rows(moves, count, radius, gate, suspects, by_rows,
                                         start, stop)
        np.testing.assert_array_equal(by_rows, whole)
        assert whole.any()
