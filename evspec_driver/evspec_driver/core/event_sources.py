"""Event sources behind driver_node's replay backends (pure Python, no ROS).

A source yields ``(pace_us, item)`` in stream order, where ``item`` is an
:class:`~.packets.EventChunk` (EVT 3.0 payload of one packet) or a :class:`RigSnapshot`
(the rig state that applies from ``effective_time_us``), and ``pace_us`` is the time since
the start of the stream [µs] at which the item exists (a packet: its last event) — what
real-time pacing waits for.

- :class:`RecordingSource`: a Prophesee RAW file (EVT 3.0 words passed through unchanged,
  EVT 2.0 transcoded) or a DAT file (transcoded), cut into ``packet_time_us`` packets.
- :class:`BagEventSource`: a rosbag2 recording of this stack (evspec_msgs EventPacket +
  RigState) or of a metavision_driver camera (event_camera_msgs EventPacket), paced by the
  bag's receive times; EVT 2.0 packets are transcoded.

Bad files fail at construction with a typed error naming the file (``CodecError``,
``BagError``); bad words mid-stream are counted by the decoders, never raised.
"""

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .bags import RIG_STATE_TYPE, BagError, BagReader, deserialize
from .biases import DEFAULT_BIASES
from .codec_errors import CodecError
from .evt2 import Evt2Decoder
from .packets import EventPacketizer, Evt3Packetizer
from .raw_file import open_event_file

PROJECTOR_OFF, PROJECTOR_SCAN, PROJECTOR_FLASH = 0, 1, 2
PROJECTOR_MODE_NAMES = {PROJECTOR_OFF: 'OFF', PROJECTOR_SCAN: 'SCAN', PROJECTOR_FLASH: 'FLASH'}


@dataclass(frozen=True)
class RigSnapshot:
    """What RigState carries: biases and projector state from ``effective_time_us`` on."""

    effective_time_us: int = 0
    biases: dict = field(default_factory=lambda: dict(DEFAULT_BIASES), hash=False)
    projector_mode: int = PROJECTOR_OFF
    band_name: str = ''
    wavelength_nm: float = 0.0
    bandwidth_nm: float = 0.0
    power: float = 0.0
    sweep_id: int = 0
    sweep_step: int = -1
    sweep_band_index: int = -1

    def with_changes(self, **changes):
        """Return a copy with some fields changed (``biases`` merged, not replaced)."""
        if 'biases' in changes:
            changes['biases'] = {**self.biases, **changes['biases']}
        return replace(self, **changes)


class RecordingSource:
    """A RAW (EVT 3.0 / 2.0) or DAT file as EVT 3.0 packets of ``packet_time_us``."""

    def __init__(self, path, packet_time_us=1000, max_events=200_000, chunk_bytes=4 << 20):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f'{self.path}: no such file')
        try:
            self.reader = open_event_file(self.path, chunk_bytes=chunk_bytes)
        except CodecError as error:
            message = str(error)
            raise CodecError(message if str(self.path) in message or self.path.name in message
                             else f'{self.path}: {message}') from error
        self.format = self.reader.format
        self.width = self.reader.header.width
        self.height = self.reader.header.height
        self.packet_time_us = int(packet_time_us)
        self.max_events = int(max_events)
        self.packetizer = None

    @property
    def stats(self):
        """Return the decoder counters (dropped words, out-of-bounds events, truncation)."""
        return self.reader.stats

    def items(self):
        """Yield ``(pace_us, EventChunk)`` for the whole file, in order.

        ``pace_us`` is the packet's last sensor time since the first: a camera can send a
        packet only once its last event has happened.
        """
        start = None
        for chunk in self._chunks():
            if chunk.first_time_us < 0:
                continue  # words before the first time base carry nothing decodable
            if start is None:
                start = chunk.first_time_us
            yield chunk.last_time_us - start, chunk

    def _chunks(self):
        if self.format == 'evt3':
            # Pass the sensor's own words through; only choose where packets end.
            self.packetizer = Evt3Packetizer(self.packet_time_us, self.max_events)
            header = self.reader.header
            with self.path.open('rb') as stream:
                stream.seek(header.data_offset)
                # Decode alongside so the decoder's counters describe the file.
                for block in iter(lambda: stream.read(self.reader.chunk_bytes), b''):
                    self.reader.decoder.decode(block)
                    yield from self.packetizer.feed(block)
            self.reader.decoder.finish()
            yield from self.packetizer.flush()
            return
        self.packetizer = EventPacketizer(self.packet_time_us, self.max_events,
                                          width=self.width, height=self.height)
        for events, triggers in self.reader:
            yield from self.packetizer.feed(events, triggers)
        yield from self.packetizer.flush()


def snapshot_from_rig_state(msg):
    """Build a :class:`RigSnapshot` from a deserialised RigState (rosbags or rclpy message)."""
    return RigSnapshot(
        effective_time_us=int(msg.effective_time_us),
        biases={str(n): int(v) for n, v in zip(msg.bias_names, msg.bias_values)},
        projector_mode=int(msg.projector_mode), band_name=str(msg.band_name),
        wavelength_nm=float(msg.wavelength_nm), bandwidth_nm=float(msg.bandwidth_nm),
        power=float(msg.power), sweep_id=int(msg.sweep_id), sweep_step=int(msg.sweep_step),
        sweep_band_index=int(msg.sweep_band_index))


@dataclass(frozen=True)
class BagPacket:
    """An event packet read from a bag: its EVT 3.0 chunk and the recorded header stamp."""

    chunk: object
    stamp_ns: int
    width: int
    height: int


class BagEventSource:
    """Event packets (and rig states) of a rosbag2 bag, paced by the bag's receive times.

    event_topic: which EventPacket topic to replay; default the only one (a bag with none,
    or with several and no choice, raises :class:`BagError`).
    """

    def __init__(self, path, event_topic=None, packet_time_us=1000):
        self.path = Path(path)
        self.reader = BagReader(self.path)
        topics = self.reader.event_topics()
        if not topics:
            names = ', '.join(t.name for t in self.reader.topics()) or 'none'
            self.reader.close()
            raise BagError(f'{self.path}: no EventPacket topic in this bag (topics: {names})')
        if event_topic:
            chosen = [t for t in topics if t.name == event_topic]
            if not chosen:
                raise BagError(f'{self.path}: no EventPacket topic {event_topic!r} '
                               f'(has {", ".join(t.name for t in topics)})')
        elif len(topics) > 1:
            raise BagError(f'{self.path}: several EventPacket topics '
                           f'({", ".join(t.name for t in topics)}); choose one')
        else:
            chosen = topics
        self.event_topic = chosen[0].name
        self.state_topics = [t.name for t in self.reader.topics() if t.msgtype == RIG_STATE_TYPE]
        self.packet_time_us = int(packet_time_us)
        self.width = self.height = None
        self.bad_packets = 0
        self._evt2 = None
        self._first_packet()

    def _first_packet(self):
        for _, msgtype, _, cdr in self.reader.messages(topics=[self.event_topic]):
            msg = deserialize(cdr, msgtype)
            self.width, self.height = int(msg.width), int(msg.height)
            return
        raise BagError(f'{self.path}: topic {self.event_topic} holds no message')

    def items(self):
        """Yield ``(pace_us, BagPacket | RigSnapshot)`` in bag order."""
        start_ns = None
        topics = [self.event_topic, *self.state_topics]
        for topic, msgtype, timestamp_ns, cdr in self.reader.messages(topics=topics):
            if start_ns is None:
                start_ns = timestamp_ns
            pace_us = (timestamp_ns - start_ns) // 1000
            msg = deserialize(cdr, msgtype)
            if msgtype == RIG_STATE_TYPE:
                yield pace_us, snapshot_from_rig_state(msg)
                continue
            for chunk in self._packet_chunks(msg):
                stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                yield pace_us, BagPacket(chunk, stamp_ns, int(msg.width), int(msg.height))

    def _packet_chunks(self, msg):
        from .packets import EventChunk, evt3_event_count
        payload = np.asarray(msg.events, dtype=np.uint8)
        if msg.encoding == 'evt3' and not msg.is_bigendian and payload.size % 2 == 0:
            words = payload.view('<u2')
            events, triggers = evt3_event_count(words)
            return [EventChunk(payload.tobytes(), -1, -1, events, triggers)]
        if msg.encoding == 'evt2' and not msg.is_bigendian and payload.size % 4 == 0:
            if self._evt2 is None:
                self._evt2 = (Evt2Decoder(width=msg.width, height=msg.height),
                              EventPacketizer(self.packet_time_us, width=msg.width,
                                              height=msg.height))
            decoder, packetizer = self._evt2
            return packetizer.feed(*decoder.decode(payload))
        self.bad_packets += 1
        return []

    def close(self):
        """Close the bag."""
        self.reader.close()


__all__ = ['BagEventSource', 'BagPacket', 'PROJECTOR_MODE_NAMES', 'RecordingSource',
           'RigSnapshot', 'snapshot_from_rig_state']
