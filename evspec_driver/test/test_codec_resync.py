"""Decoders after lost packets: ``resync()`` drops what a lost word would mistime, nothing else.

EVT 3.0 packets are cut from the camera's word stream (no TIME_HIGH of their own), so a
lost packet that held a TIME_HIGH leaves the next ≤ 4 ms of events 4 096 µs early; a lost
ADDR_Y or VECT_BASE_X puts events on the wrong row or column. After ``resync()`` every
event a decoder still returns is one the camera sent, with its time, in order.
"""

import numpy as np
import pytest

from evspec_driver.core.codec_errors import BACKENDS, numba_kernels
from evspec_driver.core.events import EVENT_DTYPE
from evspec_driver.core.evt2 import Evt2Decoder, encode_evt2
from evspec_driver.core.evt3 import Evt3Decoder, Evt3Encoder
from evspec_driver.core.packets import Evt3Packetizer

AVAILABLE_BACKENDS = [name for name in BACKENDS if name == 'numpy' or numba_kernels()]
TIME_LOOP_US = 1 << 24


def random_events(rng, start_us, span_us, count, width=640, height=480):
    events = np.zeros(count, EVENT_DTYPE)
    events['t'] = np.sort(rng.integers(start_us, start_us + span_us, count))
    events['x'] = rng.integers(0, width, count)
    events['y'] = rng.integers(0, height, count)
    events['p'] = rng.integers(0, 2, count)
    return events


def evt3_packets(events, packet_us=1000):
    """EVT 3.0 words of ``events`` cut into ``packet_us`` packets as the driver cuts them."""
    words = Evt3Encoder(640, 480).encode(events)
    packetizer = Evt3Packetizer(packet_us, max_events=0)
    return [c.payload for c in packetizer.feed(words) + packetizer.flush()]


def decode_with_losses(decoder, packets, lost, resync=True):
    """Per kept packet: (events decoded, the same packet's events without any loss)."""
    truth = type(decoder)(640, 480, backend=decoder.backend)
    out = []
    for i, packet in enumerate(packets):
        expected, _ = truth.decode(packet)
        if i in lost:
            continue
        if resync and i - 1 in lost:
            decoder.resync()
        events, _ = decoder.decode(packet)
        out.append((events, expected))
    return out


def only_true_events(pairs):
    """Every decoded packet is a suffix of its true events (events dropped at its start only)."""
    return all(events.size <= expected.size and
               np.array_equal(events, expected[expected.size - events.size:])
               for events, expected in pairs)


@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_evt3_resync_drops_what_a_lost_time_high_would_mistime(backend):
    rng = np.random.default_rng(1)
    events = random_events(rng, 100_000, 60_000, 120_000)
    packets = evt3_packets(events)
    lost = set(rng.choice(np.arange(2, len(packets)), 8, replace=False).tolist())
    naive = decode_with_losses(Evt3Decoder(640, 480, backend=backend), packets, lost,
                               resync=False)
    shifts = np.concatenate([e['t'][e['t'] != x['t']].astype(np.int64)
                             - x['t'][e['t'] != x['t']].astype(np.int64)
                             for e, x in naive if e.size == x.size])
    # the hazard: whole TIME_HIGH steps early (one per TIME_HIGH lost)
    assert shifts.size > 0 and shifts.max() < 0 and not np.any(shifts % 4096)

    decoder = Evt3Decoder(640, 480, backend=backend)
    pairs = decode_with_losses(decoder, packets, lost)
    assert only_true_events(pairs)
    kept = sum(e.size for e, _ in pairs)
    sent = sum(x.size for _, x in pairs)
    # at most the ≤ 4.1 ms to the next TIME_HIGH after each loss (2 000 events/ms here)
    assert sent - kept <= len(lost) * 4100 * 2
    assert kept > 0.6 * sent
    assert decoder.stats.resyncs == len({i for i in lost if i - 1 not in lost})


def test_evt3_resync_gives_the_same_events_on_both_backends():
    if 'numba' not in AVAILABLE_BACKENDS:
        pytest.skip('numba not importable')
    rng = np.random.default_rng(2)
    # cut anywhere between words (not only at time words): every state a loss can leave
    words = b''.join(evt3_packets(random_events(rng, 0, 40_000, 60_000)))
    cuts = np.sort(rng.choice(np.arange(1, len(words) // 2), 80, replace=False)) * 2
    packets = [words[a:b] for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(words)])]
    lost = set(rng.choice(np.arange(1, len(packets)), 20, replace=False).tolist())
    results = {}
    for backend in ('numba', 'numpy'):
        decoder = Evt3Decoder(640, 480, backend=backend)
        times = []
        for i, packet in enumerate(packets):
            if i in lost:
                continue
            if i - 1 in lost:
                decoder.resync()
            decoded, _ = decoder.decode(packet)
            times.append((decoded, decoder.last_time_us))
        results[backend] = (np.concatenate([e for e, _ in times]),
                            decoder.stats.as_dict(), [t for _, t in times])
    assert np.array_equal(results['numba'][0], results['numpy'][0])
    assert results['numba'][1] == results['numpy'][1]
    assert results['numba'][2] == results['numpy'][2]       # the time it carries on from


@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_evt3_resync_keeps_the_rollover_count_across_the_gap(backend):
    rng = np.random.default_rng(3)
    events = random_events(rng, TIME_LOOP_US - 12_000, 24_000, 30_000)  # across 2^24 µs
    packets = evt3_packets(events)
    middle = len(packets) // 2
    for lost_index in range(middle - 2, middle + 3):      # losses around the rollover
        decoder = Evt3Decoder(640, 480, backend=backend)
        pairs = decode_with_losses(decoder, packets, {lost_index})
        assert only_true_events(pairs)
        decoded = np.concatenate([e for e, _ in pairs])
        assert decoded['t'].max() == events['t'].max() > TIME_LOOP_US
        assert decoder.stats.time_loops == 1


@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_evt2_resync_waits_for_the_next_time_high(backend):
    rng = np.random.default_rng(4)
    events = random_events(rng, 5_000, 20_000, 20_000)
    data = np.frombuffer(encode_evt2(events), '<u4')
    cuts = np.arange(0, data.size, 500)
    packets = [data[c:c + 500].tobytes() for c in cuts]
    lost = {5, 9, 10, 17}
    naive = decode_with_losses(Evt2Decoder(640, 480, backend=backend), packets, lost,
                               resync=False)
    assert not only_true_events(naive)       # a stale time base mistimes the next words
    decoder = Evt2Decoder(640, 480, backend=backend)
    pairs = decode_with_losses(decoder, packets, lost)
    assert only_true_events(pairs)
    assert sum(x.size - e.size for e, x in pairs) < 0.05 * sum(x.size for _, x in pairs)
    assert decoder.stats.resyncs == 3


@pytest.mark.parametrize('backend', AVAILABLE_BACKENDS)
def test_resync_drops_a_half_word_left_from_the_packet_before(backend):
    rng = np.random.default_rng(5)
    data = b''.join(evt3_packets(random_events(rng, 0, 5_000, 4_000)))
    split = len(data) // 4 * 2 + 1              # odd: a half word waits in the decoder
    decoder = Evt3Decoder(640, 480, backend=backend)
    decoder.decode(data[:split])
    decoder.resync()
    events, _ = decoder.decode(data[split + 1:])   # the packet after a lost one
    assert decoder.stats.dropped_words >= 1 and decoder.stats.trailing_bytes == 0
    truth, _ = Evt3Decoder(640, 480, backend=backend).decode(data)
    assert events.size and np.array_equal(events, truth[truth.size - events.size:])
