"""Scan assembly (triggers, blanking gaps, phase lock, states, resets) and the stream."""

import numpy as np
import pytest

from evspec_depth.core.scans import (PROJECTOR_FLASH, PROJECTOR_SCAN, RigTimeline,
                                     ScanAssembler)
from evspec_depth.core.stream import DepthStream, PacketDecoder, PacketError
from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE
from evspec_driver.core.packets import EventPacketizer

PERIOD = 16667


def synthetic_frames(n, start=1000, per_frame=3000, triggers=True, seed=0):
    """Events spread over the 13 ms active part of ``n`` frames (+ a few in blanking)."""
    rng = np.random.default_rng(seed)
    ev, tr = [], []
    for k in range(n):
        t0 = start + k * PERIOD
        t = np.sort(t0 + 20 + rng.integers(0, 13000, per_frame))
        blank = t0 + 13500 + rng.integers(0, 3000, 3)
        frame = np.zeros(t.size + blank.size, EVENT_DTYPE)
        frame['t'] = np.sort(np.concatenate([t, blank]))
        frame['x'] = rng.integers(0, 640, frame.size)
        frame['y'] = rng.integers(0, 480, frame.size)
        frame['p'] = 1
        ev.append(frame)
        if triggers:
            trig = np.zeros(1, TRIGGER_DTYPE)
            trig['t'], trig['p'] = t0, 1
            tr.append(trig)
    events = np.concatenate(ev)
    trigs = np.concatenate(tr) if tr else np.zeros(0, TRIGGER_DTYPE)
    return events, trigs


def feed(assembler, events, triggers, chunk_us=1000):
    """Push in 1 ms chunks, as packets would arrive; return all scans."""
    scans = []
    t_end = int(events['t'][-1]) + 1
    t_start = min(int(events['t'][0]), int(triggers['t'][0]) if triggers.size else 1 << 62)
    for lo in range(t_start, t_end, chunk_us):
        e = events[(events['t'] >= lo) & (events['t'] < lo + chunk_us)]
        tr = triggers[(triggers['t'] >= lo) & (triggers['t'] < lo + chunk_us)]
        got, _ = assembler.push(e, tr, token=lo)
        scans += got
    return scans + assembler.flush()


def test_scan_events_are_joined_only_when_read():
    """A closed scan keeps its packets' chunks; ``events`` joins them on the first read.

    Joining ≈ 300 k packed records costs ≈ 4 ms at the close (measured in the live node):
    a per-packet time map never needs the joined array.
    """
    events, triggers = synthetic_frames(2)
    scans = feed(ScanAssembler(tail_us=600), events, triggers)
    scan = scans[0]
    assert scan._events is None and len(scan._chunks) > 10       # not joined at the close
    assert scan.event_count == 3000 and scan._events is None
    inside = events[(events['t'] >= 1000) & (events['t'] < 1000 + 13600)]
    np.testing.assert_array_equal(scan.events, inside)
    assert scan.events is scan.events and scan._chunks is None     # joined once


def test_scans_start_at_triggers_and_close_after_the_active_part():
    events, triggers = synthetic_frames(4)
    asm = ScanAssembler(tail_us=600)
    scans = feed(asm, events, triggers)
    assert [s.origin_us for s in scans] == [1000 + k * PERIOD for k in range(4)]
    assert all(s.origin_source == 'trigger' for s in scans)
    assert all(s.event_count == 3000 for s in scans)       # blanking events left out
    assert asm.counters['events_between_scans'] == 12
    assert scans[0].tokens[0] == 1000 and scans[0].t_last_us < 1000 + 13600


def test_a_missing_trigger_is_replaced_by_the_phase_locked_origin():
    events, triggers = synthetic_frames(4)
    asm = ScanAssembler()
    scans = feed(asm, events, triggers[[0, 1, 3]])
    assert [s.origin_us for s in scans] == [1000 + k * PERIOD for k in range(4)]
    assert [s.origin_source for s in scans] == ['trigger', 'trigger', 'locked', 'trigger']
    assert asm.counters['missed_triggers'] == 1


def test_without_triggers_scans_are_cut_at_the_blanking_gap():
    events, _ = synthetic_frames(3)
    asm = ScanAssembler(use_triggers=False)
    scans = feed(asm, events, np.zeros(0, TRIGGER_DTYPE))
    assert len(scans) == 3 and all(s.origin_source == 'gap' for s in scans)
    for k, s in enumerate(scans):
        assert abs(s.events['t'][0] - (1020 + k * PERIOD)) < 100
        assert s.event_count >= 2990


def push_by_ms(assembler, events, triggers, after=None):
    """Push 1 ms chunks from t = 0 without flushing; ``after(lo)`` runs after each push.

    Returns the scans the pushes (and whatever ``after`` returns, a list) handed on.
    """
    scans = []
    for lo in range(0, int(events['t'][-1]) + 1, 1000):
        e = events[(events['t'] >= lo) & (events['t'] < lo + 1000)]
        tr = triggers[(triggers['t'] >= lo) & (triggers['t'] < lo + 1000)]
        scans += assembler.push(e, tr)[0]
        if after is not None:
            scans += after(lo) or []
    return scans


def test_flash_states_are_not_scans_and_time_going_back_resets():
    events, triggers = synthetic_frames(3)
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_SCAN)
    timeline.add(1000 + PERIOD, PROJECTOR_FLASH)
    timeline.add(1000 + 2 * PERIOD, PROJECTOR_SCAN, power=0.5)
    asm = ScanAssembler(timeline=timeline)
    scans = feed(asm, events, triggers)
    assert [s.origin_us for s in scans] == [1000, 1000 + 2 * PERIOD]
    assert asm.counters['not_scan'] == 1 and timeline.power_at(1000 + 2 * PERIOD) == 0.5
    again, reset = asm.push(events[:10], triggers[:1])
    assert reset and asm.resets == 1


def test_a_state_that_arrives_after_its_trigger_is_honoured_at_the_close():
    # the SCAN state ending a sweep travels on another topic than the events: when a
    # trigger finds only an inherited FLASH state (begun long before, nothing later
    # known), the scan opens tentatively (no per-packet work) and the timeline decides at
    # its close
    events, triggers = synthetic_frames(3)
    for late_state in (True, False):
        timeline = RigTimeline()
        timeline.add(0, PROJECTOR_FLASH)            # the sweep's last flash
        opened = []
        asm = ScanAssembler(timeline=timeline, accumulator=lambda origin: opened.append(
            origin))
        scans = []
        for k, start in enumerate(range(0, int(events['t'][-1]) + 1, 1000)):
            chunk = events[(events['t'] >= start) & (events['t'] < start + 1000)]
            trig = triggers[(triggers['t'] >= start) & (triggers['t'] < start + 1000)]
            scans += asm.push(chunk, trig)[0]
            if k == 3 and late_state:
                timeline.add(1000, PROJECTOR_SCAN)  # 3 ms after the scan's trigger
        scans += asm.flush()
        if late_state:
            assert [s.origin_us for s in scans] == [1000, 1000 + PERIOD, 1000 + 2 * PERIOD]
            assert scans[0].event_count > 2900 and asm.counters['not_scan'] == 0
            assert opened == [1000 + PERIOD, 1000 + 2 * PERIOD]  # the tentative one: none
        else:
            assert scans == [] and asm.counters['not_scan'] == 3 and opened == []


def test_scans_wait_for_a_state_that_arrives_after_their_close():
    events, triggers = synthetic_frames(3)
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_FLASH)
    asm = ScanAssembler(timeline=timeline)
    scans = push_by_ms(asm, events, triggers)
    assert scans == [] and asm.pending == 3 and asm.counters['not_scan'] == 0
    timeline.add(1000, PROJECTOR_SCAN)          # the lost sample, repaired at last
    released = asm.release_pending()
    assert [s.origin_us for s in released] == [1000, 1000 + PERIOD, 1000 + 2 * PERIOD]
    assert [s.index for s in released] == [0, 1, 2] and asm.pending == 0
    assert all(s.event_count > 2900 for s in released)
    # a state that never comes: the scan is given up after STATE_GRACE_US of sensor time
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_FLASH)
    asm = ScanAssembler(timeline=timeline)
    feed_scans = [asm.push(events[events['t'] < 1000 + PERIOD + 100], triggers[:2])[0]]
    assert asm.pending == 1             # the scan at 1000 (the one at 1000 + PERIOD open)
    asm.STATE_GRACE_US = 20_000         # (1 s by default)
    late = np.zeros(1, EVENT_DTYPE)
    late['t'] = 1000 + 20_000 + 1
    feed_scans.append(asm.push(late)[0])
    assert asm.pending == 0 and asm.counters['not_scan'] == 1 and feed_scans == [[], []]


def test_a_flash_with_its_own_state_gets_no_per_packet_work_and_is_not_a_scan():
    events, triggers = synthetic_frames(2)
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_SCAN)
    timeline.add(1000 + PERIOD - 200, PROJECTOR_FLASH)   # announced just before its trigger
    opened = []
    asm = ScanAssembler(timeline=timeline, accumulator=opened.append)
    scans = feed(asm, events, triggers) + asm.flush()
    assert [s.origin_us for s in scans] == [1000] and opened == [1000]
    assert asm.counters['not_scan'] == 1
    assert timeline.known_after(1000) and not timeline.known_after(1000 + PERIOD - 200)


def _restore_after_a_sweep(first_arrival_us, release_between):
    """Feed a sweep's last flash, then its restore at the next scan's trigger, state by state.

    The restore is three bias states (the projector still FLASH) and the projector's SCAN,
    all at the trigger's time, as the spectral node sends them and the sample bag holds
    them; one arrives after each 1 ms push from ``first_arrival_us`` on;
    ``release_between``: the node's worker also decides its pending scans after each.
    """
    events, triggers = synthetic_frames(3)
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_FLASH)                     # the sweep's last flash
    asm = ScanAssembler(timeline=timeline)
    states = [PROJECTOR_FLASH] * 3 + [PROJECTOR_SCAN]

    def arrive(lo):
        if lo >= first_arrival_us and states:
            timeline.add(1000 + PERIOD, states.pop(0))
            return asm.release_pending() if release_between else []

    scans = push_by_ms(asm, events, triggers, arrive)
    return scans + asm.flush(), asm


@pytest.mark.parametrize('release_between', [False, True])
@pytest.mark.parametrize('first_arrival_us', [16000, 32000])
def test_the_scan_after_a_sweep_survives_its_restore_arriving_state_by_state(
        first_arrival_us, release_between):
    # the canopy sample's 7th scan was dropped as a flash under load: its trigger shares
    # the effective time of the restore's states, the first three of which still say FLASH
    # — here they arrive before its trigger is seen (16 ms) or after its close (32 ms)
    scans, asm = _restore_after_a_sweep(first_arrival_us, release_between)
    assert [s.origin_us for s in scans] == [1000 + PERIOD, 1000 + 2 * PERIOD]
    assert scans[0].event_count > 2900
    assert asm.counters['not_scan'] == 1                 # the flash at 1000


def test_a_flash_state_that_comes_while_its_scan_is_open_still_drops_it():
    events, triggers = synthetic_frames(2)
    timeline = RigTimeline()
    timeline.add(0, PROJECTOR_SCAN)
    asm = ScanAssembler(timeline=timeline)

    def arrive(lo):
        if lo == 20000:                         # its FLASH state, 2.3 ms after its trigger
            timeline.add(1000 + PERIOD, PROJECTOR_FLASH)
            timeline.add(1000 + PERIOD + 20_000, PROJECTOR_SCAN)   # and the next one

    scans = push_by_ms(asm, events, triggers, arrive) + asm.flush()
    assert [s.origin_us for s in scans] == [1000] and asm.counters['not_scan'] == 1


def test_an_empty_scan_is_counted():
    asm = ScanAssembler()
    trig = np.zeros(2, TRIGGER_DTYPE)
    trig['t'], trig['p'] = [1000, 1000 + PERIOD], 1
    scans, _ = asm.push(np.zeros(0, EVENT_DTYPE), trig)
    assert len(scans) == 1 and scans[0].event_count == 0
    assert asm.counters['empty_scans'] == 1


def test_packet_decoder_rejects_unknown_encodings_and_wrong_geometry():
    dec = PacketDecoder(640, 480)
    with pytest.raises(PacketError, match='encoding'):
        dec.decode(b'\x00\x00', 'evt4')
    with pytest.raises(PacketError, match='1280x720'):
        dec.decode(b'\x00\x00', 'evt3', 1280, 720)


@pytest.mark.parametrize('use_triggers', [True, False])
def test_stream_depth_with_and_without_triggers(calib, plane_frames, use_triggers):
    frames, gt = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    chunks = []
    for f in frames:
        chunks += packetizer.feed(f.events, f.triggers)
    chunks += packetizer.flush()
    decoder = PacketDecoder(640, 480)
    stream = DepthStream(calib, use_triggers=use_triggers, nominal_depth_m=0.7)
    out = []
    for i, chunk in enumerate(chunks):
        ev, tr = decoder.decode(chunk.payload, 'evt3', 640, 480)
        out += stream.process(ev, tr, token=i)
    out += stream.flush()
    results = [o for o in out if o.result is not None]
    assert len(results) == 2
    for item, frame in zip(results, frames):
        assert item.scan.origin_us == int(frame.triggers['t'][0])
        depth = item.result.depth
        have = np.isfinite(depth) & gt['lit']
        err = depth[have] - gt['depth'][have]
        assert have.sum() > 0.98 * 320 * 240
        assert np.sqrt(np.mean(err ** 2)) < 0.002
    sources = [o.scan.origin_source for o in results]
    assert sources == (['trigger', 'trigger'] if use_triggers else ['gap', 'locked'])


@pytest.mark.parametrize('use_triggers', [True, False])
def test_time_map_built_per_packet_gives_the_same_depth(calib, plane_frames, use_triggers):
    """Per-packet time maps (trigger / locked scans) equal the whole-scan path bit for bit."""
    from evspec_depth.core.backend import numba_kernels
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    frames, _ = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    chunks = []
    for f in frames:
        chunks += packetizer.feed(f.events, f.triggers)
    chunks += packetizer.flush()
    out = {}
    for incremental in (True, False):
        decoder = PacketDecoder(640, 480)
        stream = DepthStream(calib, use_triggers=use_triggers, nominal_depth_m=0.7,
                             incremental=incremental)
        items = []
        for i, chunk in enumerate(chunks):
            ev, tr = decoder.decode(chunk.payload, 'evt3', 640, 480)
            items += stream.process(ev, tr, token=i)
        items += stream.flush()
        out[incremental] = [o for o in items if o.result is not None]
    assert len(out[True]) == len(out[False]) == 2
    built = [o.scan.partial is not None for o in out[True]]
    assert built == ([True, True] if use_triggers else [False, True])   # gap: origin later
    # depth from a per-packet time map never joins the scan's event chunks
    assert all(o.scan._events is None for o in out[True] if o.scan.partial is not None)
    for a, b in zip(out[True], out[False]):
        np.testing.assert_array_equal(a.result.time_us, b.result.time_us)
        np.testing.assert_array_equal(a.result.depth, b.result.depth)
        for key in ('events_used', 'pixels_with_events', 'valid'):
            assert a.result.stats[key] == b.result.stats[key]


def _first_plane_scan(calib, plane_frames):
    """Return ``(estimator, events, origin_us)`` of the first plane frame (numba only)."""
    from evspec_depth.core.backend import numba_kernels
    from evspec_depth.core.pipeline import DepthEstimator
    if numba_kernels() is None:
        pytest.skip('numba not importable')
    frames, _ = plane_frames
    return DepthEstimator(calib), frames[0].events, int(frames[0].triggers['t'][0])


def _assert_votes_of(partial, time_us, est):
    """Assert the per-packet votes equal ``block_hough`` of ``time_us`` bit for bit."""
    from evspec_depth.core import latency_field as lf
    ref = lf.block_hough(time_us, est.geometry, est.config.latency_block_px,
                         row_step=est.config.latency_step, backend='numba')
    for a, b in zip(partial.votes, ref):
        np.testing.assert_array_equal(a, b)


def test_per_packet_votes_equal_block_hough_in_any_chunk_order(calib, plane_frames):
    """Check the per-packet latency votes equal block_hough of the final map bit for bit."""
    est, events, origin = _first_plane_scan(calib, plane_frames)
    rng = np.random.default_rng(6)
    # duplicate a slice with later and earlier times: slots get lowered out of order
    extra = events[rng.integers(0, events.size, 5000)].copy()
    extra['t'] = extra['t'] + rng.integers(-30, 30, extra.size)
    mixed = np.concatenate([events, extra])
    partial = est.open_time_map(origin)
    for chunk in np.array_split(mixed[rng.permutation(mixed.size)], 7):
        partial.add(chunk)
    whole = est.time_map(mixed, origin)
    np.testing.assert_array_equal(partial.time_us, whole.time_us)
    _assert_votes_of(partial, whole.time_us, est)


def test_rows_are_voted_as_they_complete_and_late_events_keep_them_exact(
        calib, plane_frames):
    """Check rows are voted during the scan and late events there keep the votes exact.

    A row past its last possible line is voted before the close; a pixel firing after its
    row was voted (a first time, or an earlier one) updates the votes on the spot.
    """
    est, events, origin = _first_plane_scan(calib, plane_frames)
    done = np.isfinite(est.row_complete_us)
    assert 0 < done.sum() < done.size and np.all(np.diff(est.row_complete_us[done]) >= 0)
    # 1 ms packets in time order, then late events in the first rows (voted by then):
    # one at a pixel without a time yet, one lowering a pixel's time
    t_rel = events['t'] - events['t'][0]
    cuts = np.searchsorted(t_rel, np.arange(1000, int(t_rel[-1]) + 1000, 1000))
    partial = est.open_time_map(origin)
    for chunk in np.split(events, cuts):
        partial.add(chunk)
    assert partial.voted_rows > 0
    late = events[:2].copy()
    first = partial.time_us
    free = np.argwhere(~np.isfinite(first[:partial.voted_rows, ::4]))
    had = np.argwhere(np.isfinite(first[:partial.voted_rows, ::4]))
    (v0, u0), (v1, u1) = free[0] if free.size else had[-1], had[0]
    late['x'] = [4 * u0, 4 * u1]
    late['y'] = [v0, v1]
    late['p'] = 1
    late['t'] = [events['t'][-1], origin + int(first[v1, 4 * u1]) - 3]
    partial.add(late)
    whole = est.time_map(np.concatenate([events, late]), origin)
    np.testing.assert_array_equal(partial.time_us, whole.time_us)
    _assert_votes_of(partial, whole.time_us, est)
    assert partial.voted_rows == est.geometry.height


def test_dropping_the_open_scans_partial_falls_back_to_the_whole_scan(calib, plane_frames):
    """A scan whose per-packet map was dropped mid-way gets the same depth from all events."""
    frames, _ = plane_frames
    packetizer = EventPacketizer(1000, 200000, 640, 480)
    chunks = []
    for f in frames:
        chunks += packetizer.feed(f.events, f.triggers)
    chunks += packetizer.flush()
    decoder = PacketDecoder(640, 480)
    stream = DepthStream(calib, nominal_depth_m=0.7)
    reference = DepthStream(calib, nominal_depth_m=0.7, incremental=False)
    ref_decoder = PacketDecoder(640, 480)
    out, ref, dropped = [], [], 0
    for i, chunk in enumerate(chunks):
        ev, tr = decoder.decode(chunk.payload, 'evt3', 640, 480)
        out += stream.process(ev, tr, token=i)
        if i == len(chunks) // 4:
            dropped += stream.assembler.drop_partial()
        ev, tr = ref_decoder.decode(chunk.payload, 'evt3', 640, 480)
        ref += reference.process(ev, tr, token=i)
    out += stream.flush()
    ref += reference.flush()
    assert dropped == 1
    partials = [o.scan.partial is not None for o in out if o.result is not None]
    assert partials == [False, True]
    for a, b in zip([o for o in out if o.result is not None],
                    [o for o in ref if o.result is not None]):
        np.testing.assert_array_equal(a.result.depth, b.result.depth)
