"""Offline reading of bags that lost packets: counted per chunk, nothing decoded mistimed."""

from pathlib import Path

import numpy as np
import pytest

from evspec_depth.core.recordings import iter_recording
from evspec_driver.core.bags import EVSPEC_EVENT_PACKET, BagReader, BagWriter, deserialize
from evspec_driver.core.evt3 import Evt3Decoder

SAMPLE_BAG = Path(__file__).resolve().parents[2] / 'bags' / 'masoala_canopy'


@pytest.mark.skipif(not (SAMPLE_BAG / 'metadata.yaml').exists(),
                    reason='bags/masoala_canopy not generated')
def test_a_bag_with_a_seq_gap_resyncs_the_decoder(tmp_path):
    records = []
    with BagReader(SAMPLE_BAG) as reader:
        for topic, msgtype, stamp, cdr in reader.messages(topics=['/events']):
            records.append((stamp, cdr, deserialize(cdr, msgtype)))
            if len(records) == 60:
                break
    payloads = [np.asarray(msg.events, np.uint8).tobytes() for _, _, msg in records]
    truth = Evt3Decoder(640, 480)
    expected = [truth.decode(p)[0] for p in payloads]
    # a packet holding a TIME_HIGH word and events, past the first few
    lost = next(i for i, p in enumerate(payloads) if i > 20 and expected[i].size
                and np.any(np.frombuffer(p, '<u2') >> 12 == 0x8))
    bag = tmp_path / 'gap'
    with BagWriter(bag) as writer:
        writer.add_topic('/events', EVSPEC_EVENT_PACKET)
        for i, (stamp, cdr, _) in enumerate(records):
            if i != lost:
                writer.write('/events', stamp, cdr)
    chunks = list(iter_recording(bag))
    kept = [i for i in range(len(records)) if i != lost]
    assert [c.lost_before for c in chunks] == [int(i == lost + 1) for i in kept]
    for chunk, i in zip(chunks, kept):
        want = expected[i]
        got = chunk.events
        assert got.size <= want.size and np.array_equal(got, want[want.size - got.size:]), i
    after = chunks[kept.index(lost + 1)]
    assert after.events.size < expected[lost + 1].size      # waited for the time base
