"""rosbag2 (MCAP) reading and writing with ``rosbags``, without a ROS installation.

Pure Python (no rclpy, no generated message modules): messages cross this module as CDR
bytes, exactly as DDS carries them, so recording and replay never re-serialise. The type
store is ROS 2 Jazzy's plus this stack's interfaces, whose definitions are read from the
installed ``evspec_msgs`` .msg files, and ``event_camera_msgs/msg/EventPacket`` (field for
field our EventPacket) so bags from a metavision_driver camera read the same way.

Errors are :class:`BagError` with a message naming the bag and the problem.
"""

from dataclasses import dataclass
from pathlib import Path

EVSPEC_EVENT_PACKET = 'evspec_msgs/msg/EventPacket'
ECOSYSTEM_EVENT_PACKET = 'event_camera_msgs/msg/EventPacket'
EVENT_PACKET_TYPES = (EVSPEC_EVENT_PACKET, ECOSYSTEM_EVENT_PACKET)
RIG_STATE_TYPE = 'evspec_msgs/msg/RigState'
EVSPEC_MESSAGES = ('EventPacket', 'RigState', 'MultispectralCube')


class BagError(ValueError):
    """A bag that cannot be opened, read or written; the message names bag and problem."""


def _evspec_msg_dir():
    """Folder of evspec_msgs' .msg files: the ament index, else this source checkout."""
    try:
        from ament_index_python.packages import get_package_share_directory
        folder = Path(get_package_share_directory('evspec_msgs')) / 'msg'
        if folder.is_dir():
            return folder
    except (ImportError, LookupError, ValueError):
        pass
    folder = Path(__file__).resolve().parents[3] / 'evspec_msgs' / 'msg'
    if folder.is_dir():
        return folder
    raise BagError('cannot find the evspec_msgs message definitions '
                   '(neither installed in the ament index nor in this source tree)')


_TYPESTORE = None


def typestore():
    """Return the shared Typestore: ROS 2 Jazzy + evspec_msgs + event_camera_msgs packet."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        store = get_typestore(Stores.ROS2_JAZZY)
        folder = _evspec_msg_dir()
        types = {}
        for name in EVSPEC_MESSAGES:
            text = (folder / f'{name}.msg').read_text()
            types.update(get_types_from_msg(text, f'evspec_msgs/msg/{name}'))
            if name == 'EventPacket':
                types.update(get_types_from_msg(text, ECOSYSTEM_EVENT_PACKET))
        store.register(types)
        _TYPESTORE = store
    return _TYPESTORE


@dataclass(frozen=True)
class QosProfile:
    """The QoS a topic was offered with, as rosbag2 records it (names as in rclpy)."""

    reliability: str = 'reliable'        # 'reliable' | 'best_effort'
    durability: str = 'volatile'         # 'volatile' | 'transient_local'
    history: str = 'keep_last'           # 'keep_last' | 'keep_all'
    depth: int = 10

    def to_rosbags(self):
        """Convert to a ``rosbags.interfaces.Qos``."""
        from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                        QosReliability, QosTime)
        unset = QosTime(sec=0, nsec=0)
        return Qos(history=QosHistory[self.history.upper()], depth=int(self.depth),
                   reliability=QosReliability[self.reliability.upper()],
                   durability=QosDurability[self.durability.upper()],
                   deadline=unset, lifespan=unset, liveliness=QosLiveliness.AUTOMATIC,
                   liveliness_lease_duration=unset, avoid_ros_namespace_conventions=False)

    @classmethod
    def from_rosbags(cls, qos):
        """Convert from a ``rosbags.interfaces.Qos``."""
        def name(value):
            return value.name.lower()
        reliability = name(qos.reliability)
        durability = name(qos.durability)
        return cls(reliability=reliability if reliability in ('reliable', 'best_effort')
                   else 'reliable',
                   durability=durability if durability in ('volatile', 'transient_local')
                   else 'volatile',
                   history='keep_all' if name(qos.history) == 'keep_all' else 'keep_last',
                   depth=max(1, int(qos.depth)))


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: name, type, message count and the QoS it was offered with."""

    name: str
    msgtype: str
    count: int
    qos: QosProfile


class BagWriter:
    """Write CDR messages into a new rosbag2 MCAP bag (metadata.yaml + .mcap).

    Use as a context manager; ``add_topic`` before ``write``. Message definitions are
    embedded from :func:`typestore`, so Foxglove and ``ros2 bag play`` need no local types.

    ``compression``: ``None`` (plain MCAP chunks) or ``'zstd'``: MCAP chunks compressed with
    zstd inside the .mcap — what ``ros2 bag record --storage-preset-profile zstd_fast``
    writes. It is storage-level compression, so metadata.yaml keeps ``compression_format``
    and ``compression_mode`` empty; rosbag2's mcap plugin, Foxglove, ``mcap`` and
    :class:`BagReader` read such files directly.
    """

    COMPRESSIONS = (None, 'zstd')

    def __init__(self, path, compression=None):
        from rosbags.rosbag2 import StoragePlugin, Writer
        self.path = Path(path)
        if compression not in self.COMPRESSIONS:
            raise BagError(f'{self.path}: compression must be one of {self.COMPRESSIONS}, '
                           f'got {compression!r}')
        if self.path.exists():
            raise BagError(f'{self.path}: already exists; choose a new bag folder')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression == 'zstd':
            from rosbags.rosbag2 import CompressionFormat, CompressionMode
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.compression = compression
        self._connections = {}
        self.counts = {}
        self.bytes_written = 0

    def __enter__(self):
        self._writer.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def add_topic(self, name, msgtype, qos=QosProfile()):
        """Declare a topic (type like 'sensor_msgs/msg/Image'); idempotent per name."""
        if name in self._connections:
            return
        store = typestore()
        if msgtype not in store.types:
            raise BagError(f'{self.path}: unknown message type {msgtype!r} for {name}')
        self._connections[name] = self._writer.add_connection(
            name, msgtype, typestore=store, offered_qos_profiles=[qos.to_rosbags()])
        self.counts[name] = 0

    def write(self, name, timestamp_ns, cdr):
        """Append one CDR-serialised message received (or stamped) at ``timestamp_ns``."""
        self._writer.write(self._connections[name], int(timestamp_ns), cdr)
        self.counts[name] += 1
        self.bytes_written += len(cdr)

    def write_message(self, name, timestamp_ns, message):
        """Serialise a rosbags message object of the topic's type and append it."""
        connection = self._connections[name]
        self.write(name, timestamp_ns, typestore().serialize_cdr(message, connection.msgtype))

    def close(self):
        """Finish the MCAP file and write metadata.yaml (safe to call twice)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class BagReader:
    """Read a rosbag2 bag (MCAP or sqlite3) as CDR messages, with clear errors."""

    def __init__(self, path):
        from rosbags.rosbag2 import Reader
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f'{self.path}: no such bag')
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as error:  # rosbags raises several types; all mean "unreadable"
            raise BagError(f'{self.path}: not a readable rosbag2 bag ({error})') from error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """Close the bag (safe to call twice)."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    @property
    def start_time_ns(self):
        return self._reader.start_time

    @property
    def end_time_ns(self):
        return self._reader.end_time

    def topics(self):
        """All topics as :class:`TopicInfo`, in connection order."""
        infos = {}
        for connection in self._reader.connections:
            profiles = getattr(connection.ext, 'offered_qos_profiles', None) or []
            qos = QosProfile.from_rosbags(profiles[0]) if profiles else QosProfile()
            previous = infos.get(connection.topic)
            count = connection.msgcount + (previous.count if previous else 0)
            infos[connection.topic] = TopicInfo(connection.topic, connection.msgtype, count, qos)
        return list(infos.values())

    def event_topics(self):
        """Topics carrying EventPacket (ours or event_camera_msgs')."""
        return [info for info in self.topics() if info.msgtype in EVENT_PACKET_TYPES]

    def messages(self, topics=None, start_ns=None):
        """Yield ``(topic, msgtype, timestamp_ns, cdr)`` in time order.

        A bag cut short (a truncated MCAP) raises :class:`BagError` at the point where it
        stops being readable, after yielding everything before it.
        """
        connections = [c for c in self._reader.connections
                       if topics is None or c.topic in topics]
        try:
            stream = self._reader.messages(connections=connections, start=start_ns)
            for connection, timestamp, raw in stream:
                yield connection.topic, connection.msgtype, timestamp, raw
        except Exception as error:
            raise BagError(f'{self.path}: unreadable from here on ({error})') from error


def deserialize(cdr, msgtype):
    """Deserialise CDR bytes of ``msgtype`` into a rosbags message object.

    ``uint8[]`` fields come back as numpy uint8 arrays viewing the CDR buffer (no copy).
    """
    try:
        return typestore().deserialize_cdr(cdr, msgtype)
    except Exception as error:
        raise BagError(f'cannot deserialise a {msgtype} message: {error}') from error


def _header(stamp_ns, frame_id):
    store = typestore()
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return store.types['std_msgs/msg/Header'](
        stamp=store.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        frame_id=frame_id)


def rig_state_record(snapshot, stamp_ns, frame_id):
    """Build a rosbags ``evspec_msgs/msg/RigState`` from a RigSnapshot (for writing bags)."""
    import numpy as np
    names = sorted(snapshot.biases)
    return typestore().types[RIG_STATE_TYPE](
        header=_header(stamp_ns, frame_id), effective_time_us=int(snapshot.effective_time_us),
        bias_names=names, bias_values=np.array([snapshot.biases[n] for n in names], np.int32),
        projector_mode=int(snapshot.projector_mode), band_name=snapshot.band_name,
        wavelength_nm=float(snapshot.wavelength_nm), bandwidth_nm=float(snapshot.bandwidth_nm),
        power=float(snapshot.power), sweep_id=int(snapshot.sweep_id),
        sweep_step=int(snapshot.sweep_step), sweep_band_index=int(snapshot.sweep_band_index))


def camera_info_record(fields, stamp_ns, frame_id=None):
    """Build a rosbags ``sensor_msgs/msg/CameraInfo`` from ``camera_info_fields`` output."""
    import numpy as np
    store = typestore()
    roi = store.types['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                          width=0, do_rectify=False)
    return store.types['sensor_msgs/msg/CameraInfo'](
        header=_header(stamp_ns, frame_id or fields['frame_id']), height=fields['height'],
        width=fields['width'], distortion_model=fields['distortion_model'],
        d=np.array(fields['d'], np.float64), k=np.array(fields['k'], np.float64),
        r=np.array(fields['r'], np.float64), p=np.array(fields['p'], np.float64),
        binning_x=0, binning_y=0, roi=roi)
