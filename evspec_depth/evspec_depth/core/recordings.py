"""Event recordings for the offline tools: RAW / DAT files and rosbag2 bags → event chunks.

:func:`iter_recording` yields :class:`RecordingChunk` (decoded events, triggers, the rig
states that arrived with them, and the recorded header stamp for bags) in stream order,
so the offline tools run exactly the scan assembly and depth of the live node. No ROS.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evspec_driver.core.events import TRIGGER_DTYPE


class RecordingError(ValueError):
    """A recording that cannot be read (missing, not RAW/DAT/bag, no event topic)."""


@dataclass
class RecordingChunk:
    """A piece of a recording.

    Events (``EVENT_DTYPE``), triggers (``TRIGGER_DTYPE``), rig states ``[(t_us, mode,
    power)]``, the packet's recorded stamp [ns] (0 for files) and, for bags, how many
    packets the recording lost just before this one (``seq`` gap; the decoder then
    resynchronises: the events that would need a lost word are dropped, not mistimed).
    """

    events: np.ndarray
    triggers: np.ndarray
    states: list = field(default_factory=list)
    stamp_ns: int = 0
    frame_id: str = ''
    lost_before: int = 0


def is_bag(path):
    """Tell whether ``path`` is a rosbag2 folder (metadata.yaml) or a .mcap / .db3 file."""
    p = Path(path)
    return (p.is_dir() and (p / 'metadata.yaml').is_file()) or p.suffix in ('.mcap', '.db3')


def iter_recording(path, width=None, height=None, event_topic=None):
    """Yield :class:`RecordingChunk` from a RAW / DAT file or a bag (see the module doc)."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f'{p}: no such file or bag')
    if is_bag(p):
        yield from _iter_bag(p, width, height, event_topic)
        return
    from evspec_driver.core.codec_errors import CodecError
    from evspec_driver.core.raw_file import open_event_file
    try:
        reader = open_event_file(p, width=width, height=height)
    except CodecError as error:
        raise RecordingError(f'{p}: {error}') from error
    for events, triggers in reader:
        yield RecordingChunk(events, triggers)


def recording_geometry(path):
    """Sensor ``(width, height)`` of a RAW / DAT header or a bag's first packet (or None)."""
    p = Path(path)
    if is_bag(p):
        from evspec_driver.core.bags import BagReader, deserialize
        with BagReader(p) as reader:
            topics = reader.event_topics()
            for _, msgtype, _, cdr in reader.messages(topics=[t.name for t in topics]):
                msg = deserialize(cdr, msgtype)
                return int(msg.width), int(msg.height)
        return None
    from evspec_driver.core.prophesee_header import read_header
    header = read_header(p)
    return (header.width, header.height) if header.width else None


def _iter_bag(path, width, height, event_topic):
    from evspec_driver.core.bags import RIG_STATE_TYPE, BagError, BagReader, deserialize
    from evspec_driver.core.packets import packets_lost
    from .stream import PacketDecoder, PacketError
    try:
        reader = BagReader(path)
    except BagError as error:
        raise RecordingError(str(error)) from error
    with reader:
        topics = [t.name for t in reader.event_topics()]
        if event_topic:
            topics = [t for t in topics if t == event_topic]
        if not topics:
            raise RecordingError(f'{path}: no EventPacket topic'
                                 + (f' {event_topic!r}' if event_topic else ''))
        states = [t.name for t in reader.topics() if t.msgtype == RIG_STATE_TYPE]
        decoder = None
        pending = []
        last_seq = None
        for topic, msgtype, _, cdr in reader.messages(topics=[topics[0], *states]):
            msg = deserialize(cdr, msgtype)
            if msgtype == RIG_STATE_TYPE:
                pending.append((int(msg.effective_time_us), int(msg.projector_mode),
                                float(msg.power)))
                continue
            if decoder is None:
                decoder = PacketDecoder(width or msg.width, height or msg.height)
            seq = int(getattr(msg, 'seq', 0))
            lost = packets_lost(last_seq, seq)
            last_seq = seq or last_seq
            if lost:
                decoder.resync()
            payload = np.asarray(msg.events, np.uint8)
            try:
                events, triggers = decoder.decode(payload, str(msg.encoding), msg.width,
                                                  msg.height)
            except PacketError:
                continue
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            yield RecordingChunk(events, triggers, pending, stamp, str(msg.header.frame_id),
                                 lost)
            pending = []
        if pending:
            yield RecordingChunk(np.zeros(0, decoder_dtype()), np.zeros(0, TRIGGER_DTYPE),
                                 pending)


def decoder_dtype():
    from evspec_driver.core.events import EVENT_DTYPE
    return EVENT_DTYPE
