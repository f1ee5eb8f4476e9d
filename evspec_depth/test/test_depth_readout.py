"""Readout saturation: busy runs of the event stream at the sensor's readout limit."""

import numpy as np
import pytest

from evspec_depth.core.readout import ReadoutMonitor

BACKENDS = ('numpy', 'numba')


def _backend_or_skip(backend):
    if backend == 'numba':
        from evspec_depth.core.backend import numba_kernels
        if numba_kernels() is None:
            pytest.skip('numba not importable')


def _brute_force(t, threshold, saturated_run_us):
    """(busy µs, longest run, saturated runs) from one bincount over the whole stream."""
    busy = np.bincount(t - t.min()) >= threshold
    runs, run = [], 0
    for b in busy:
        if b:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    if run:
        runs.append(run)
    return int(busy.sum()), max(runs, default=0), sum(r >= saturated_run_us for r in runs)


@pytest.mark.parametrize('backend', BACKENDS)
def test_runs_equal_one_pass_over_the_whole_stream_however_it_is_cut(backend):
    _backend_or_skip(backend)
    rng = np.random.default_rng(5)
    for _ in range(200):
        bursts = [rng.integers(a, a + rng.integers(1, 60), rng.integers(0, 3000))
                  for a in rng.integers(0, 3000, rng.integers(1, 6))]
        t = np.sort(np.concatenate(bursts + [rng.integers(0, 4000, 10)]))
        monitor = ReadoutMonitor(limit_mev_s=rng.uniform(5, 60),
                                 saturated_run_us=int(rng.integers(2, 50)), backend=backend)
        for part in np.split(t, np.sort(rng.integers(0, t.size, rng.integers(0, 8)))):
            monitor.add(part)
        monitor.add(np.array([t.max() + 10]))            # closes the last µs
        want = _brute_force(t, monitor.threshold, monitor.saturated_run_us)
        assert (monitor.busy_us, monitor.longest_run_us, monitor.saturated_runs) == want


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_long_run_at_the_limit_is_saturated_and_line_bursts_are_not(backend):
    _backend_or_skip(backend)
    limit = 50
    line_bursts = np.concatenate([np.repeat(np.arange(s, s + 12), limit)
                                  for s in range(0, 13_000, 18)])   # 12 µs per 18 µs line
    monitor = ReadoutMonitor(limit, backend=backend)
    monitor.add(line_bursts)
    assert monitor.saturated_runs == 0 and monitor.take_longest() == 12
    backlog = np.repeat(np.arange(20_000, 21_500), limit)           # 1.5 ms at the limit
    monitor.add(backlog)
    monitor.add(np.array([30_000]))
    assert monitor.saturated_runs == 1 and monitor.take_longest() == 1500
    assert monitor.take_longest() == 0                              # a new window


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_jump_back_starts_afresh_and_a_reordered_packet_counts_into_its_last_us(backend):
    _backend_or_skip(backend)
    monitor = ReadoutMonitor(10, saturated_run_us=5, backend=backend)
    monitor.add(np.repeat(np.arange(5_000_000, 5_000_004), 10))   # a 4 µs run, open
    monitor.add(np.repeat(np.arange(10), 10))                     # bag loop: time back 5 s
    monitor.add(np.array([100]))
    assert monitor.busy_us == 4 + 10 and monitor.saturated_runs == 1   # 10 µs after it
    monitor = ReadoutMonitor(10, backend=backend)
    monitor.add(np.full(6, 50))
    monitor.add(np.full(4, 49))          # earlier than the last µs seen: counted into it
    monitor.add(np.array([60]))
    assert monitor.busy_us == 1


def test_a_sparse_packet_spanning_seconds_counts_the_same_runs():
    monitor = ReadoutMonitor(10, saturated_run_us=3, backend='numpy')
    t = np.concatenate([np.repeat([0, 1, 2], 10), np.repeat([4_000_000, 4_000_001], 10),
                        [9_000_000]])
    monitor.add(t)
    assert (monitor.busy_us, monitor.longest_run_us, monitor.saturated_runs) == (5, 3, 1)


def test_the_warm_up_compiles_for_decoded_events_and_leaves_no_counts():
    monitor = ReadoutMonitor()
    monitor.warm_up()
    assert (monitor.busy_us, monitor.longest_run_us, monitor.saturated_runs) == (0, 0, 0)
    with pytest.raises(ValueError, match='limit_mev_s'):
        ReadoutMonitor(0.0)


def test_a_canopy_scan_saturates_the_readout_unless_the_off_threshold_is_raised(calib):
    """The rig's dense canopy: Gen3.1's OFF default backs the readout up for ms."""
    from evspec_driver.core import projector as pj
    from evspec_driver.core import scenes
    from evspec_driver.core.virtual_rig import VirtualRig
    scene = scenes.make_scene('canopy', seed=3, distance_m=0.8)
    longest = {}
    for off in (221, 150):
        rig = VirtualRig(scene, calib, seed=3, encode=False, projector=pj.ProjectorState('SCAN'))
        rig.set_biases({'bias_diff_off': off})
        frame = rig.frame()
        monitor = ReadoutMonitor()
        monitor.add(frame.events['t'])
        monitor.add(np.array([frame.events['t'].max() + 5]))
        longest[off] = (monitor.longest_run_us, monitor.saturated_runs)
    # measured: 6 417 µs (1 run ≥ 1 ms) at 221, 415 µs at 150
    assert longest[221][0] > 3000 and longest[221][1] == 1
    assert longest[150][0] < 1000 and longest[150][1] == 0
