"""In-process rosbag2 recording and replay nodes (the ROS side of core/bags.py).

:class:`BagRecorder` subscribes to topics with ``raw=True`` and writes the CDR bytes
straight into an MCAP bag (no deserialisation, no re-serialisation); :class:`BagPlayer`
publishes a bag's CDR bytes with their original timing, the recorded QoS and ``/clock``.
The ``bag_record`` / ``bag_play`` executables are thin wrappers; tests and the demo use the
classes directly in one process.
"""

import importlib
import threading
import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from evspec_driver.core.bags import BagError, BagReader, BagWriter, QosProfile


def message_class(msgtype):
    """Return the generated rclpy class of 'pkg/msg/Type' (ImportError if absent)."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def qos_to_rclpy(profile):
    """Convert a :class:`core.bags.QosProfile` to an rclpy QoSProfile."""
    return QoSProfile(
        reliability=ReliabilityPolicy.BEST_EFFORT if profile.reliability == 'best_effort'
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if profile.durability == 'transient_local'
        else DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_ALL if profile.history == 'keep_all'
        else HistoryPolicy.KEEP_LAST,
        depth=profile.depth)


def qos_from_rclpy(qos):
    """Convert an rclpy QoSProfile to a :class:`core.bags.QosProfile` (as bags record)."""
    return QosProfile(
        reliability='best_effort' if qos.reliability == ReliabilityPolicy.BEST_EFFORT
        else 'reliable',
        durability='transient_local' if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        else 'volatile',
        history='keep_all' if qos.history == HistoryPolicy.KEEP_ALL else 'keep_last',
        depth=max(1, int(qos.depth)))


class BagRecorder(Node):
    """Record the given topics into a new MCAP bag; types and QoS come from the graph.

    A topic is subscribed as soon as a publisher for it is seen, with a QoS that matches
    the publisher (reliable publishers are recorded reliably, best-effort ones best effort,
    transient-local ones transient local so latched state is not missed) and a deep queue
    so bursts are not dropped by the recorder. The first publisher's offered QoS is written
    to the bag, so replay offers the same. Memory is bounded by ``queue_depth`` messages per
    topic (the DDS reader queue that absorbs bursts: 20 000 x 1 ms packets is 20 s of
    nominal traffic, or a 1 s burst at 10x and more). Fast DDS holds at most 5000 samples
    per reader unless its profile says more: ``config/fastdds_evspec.xml`` (env.sh
    exports it) lifts that to 20 000; without it a reader keeps 5000.
    """

    def __init__(self, bag_path, topics, queue_depth=20000, **kwargs):
        super().__init__('evspec_bag_recorder', **kwargs)
        self.writer = BagWriter(bag_path).__enter__()
        self._lock = threading.Lock()
        self._wanted = [self.resolve_topic_name(name) for name in topics]
        self._queue_depth = int(queue_depth)
        self._recorded_topics = {}
        self.started_ns = None
        self.last_ns = None
        self.bytes_written = 0
        self._discovery_timer = self.create_timer(0.1, self._discover)
        self._discover()

    @property
    def counts(self):
        return dict(self.writer.counts)

    @property
    def pending_topics(self):
        return [name for name in self._wanted if name not in self._recorded_topics]

    def _discover(self):
        types = dict(self.get_topic_names_and_types())
        for name in self.pending_topics:
            publishers = self.get_publishers_info_by_topic(name)
            if name not in types or not publishers:
                continue
            msgtype = types[name][0]
            offered = qos_from_rclpy(publishers[0].qos_profile)
            try:
                msg_class = message_class(msgtype)
                self.writer.add_topic(name, msgtype, offered)
            except (ImportError, AttributeError, BagError) as error:
                self.get_logger().error(f'cannot record {name} ({msgtype}): {error}')
                self._wanted.remove(name)
                continue
            record_qos = QoSProfile(
                reliability=ReliabilityPolicy.RELIABLE if offered.reliability == 'reliable'
                else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL
                if offered.durability == 'transient_local' else DurabilityPolicy.VOLATILE,
                history=HistoryPolicy.KEEP_LAST, depth=self._queue_depth)
            self._recorded_topics[name] = self.create_subscription(
                msg_class, name, lambda cdr, topic=name: self._write(topic, cdr), record_qos,
                raw=True)
            self.get_logger().info(f'recording {name} ({msgtype}, {offered.reliability})')
        if not self.pending_topics:
            self._discovery_timer.cancel()

    def _write(self, topic, cdr):
        with self._lock:
            if self.writer is None:
                return
            now_ns = self.get_clock().now().nanoseconds
            self.writer.write(topic, now_ns, cdr)
            if self.started_ns is None:
                self.started_ns = now_ns
            # Drain what else is queued for this topic right here: one executor round trip
            # per message costs ~100 µs in rclpy, which a 10 kHz burst cannot afford.
            subscription = self._recorded_topics[topic]
            for _ in range(self._queue_depth):
                with subscription.handle:
                    taken = subscription.handle.take_message(subscription.msg_type, True)
                if taken is None:
                    break
                now_ns = self.get_clock().now().nanoseconds
                self.writer.write(topic, now_ns, taken[0])
            self.last_ns = now_ns

    def close(self):
        """Finish the bag (idempotent); returns per-topic message counts."""
        with self._lock:
            counts = dict(self.writer.counts) if self.writer else {}
            if self.writer is not None:
                self.bytes_written = self.writer.bytes_written
                self.writer.close()
                self.writer = None
        return counts

    def destroy_node(self):
        self.close()
        return super().destroy_node()


class BagPlayer(Node):
    """Publish a bag's messages with their original timing (scaled by ``rate``).

    Publishes every topic whose type is importable with the QoS it was recorded with, and
    ``/clock`` (bag time) at ``clock_hz`` so nodes running with ``use_sim_time`` follow the
    bag. ``loop`` restarts at the end (bag time jumps back;
    consumers reset on that). ``start_offset_s`` skips the bag's first seconds. Playback
    runs in its own thread; the executor only serves discovery.
    """

    def __init__(self, bag_path, rate=1.0, loop=False, start_offset_s=0.0, topics=None,
                 publish_clock=True, clock_hz=100.0, **kwargs):
        super().__init__('evspec_bag_player', **kwargs)
        if not rate > 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        self.reader = BagReader(bag_path)
        self.rate = float(rate)
        self.loop = bool(loop)
        self.start_offset_ns = int(start_offset_s * 1e9)
        self.published = {}
        self.skipped_topics = {}
        self._replay_publishers = {}
        for info in self.reader.topics():
            if topics is not None and info.name not in topics:
                continue
            try:
                msg_class = message_class(info.msgtype)
            except (ImportError, AttributeError, ValueError) as error:
                self.skipped_topics[info.name] = f'type {info.msgtype} not importable: {error}'
                self.get_logger().warning(f'not replaying {info.name}: '
                                          f'{self.skipped_topics[info.name]}')
                continue
            self._replay_publishers[info.name] = self.create_publisher(
                msg_class, info.name, qos_to_rclpy(info.qos))
            self.published[info.name] = 0
        self._clock_publisher = self.create_publisher(Clock, '/clock', 10) \
            if publish_clock else None
        self._clock_period_ns = int(1e9 / clock_hz)
        self.loops_done = 0
        self.finished = threading.Event()
        self._stop = threading.Event()
        self._thread = None
        self.error = None

    def start(self):
        """Start playback in a background thread."""
        thread = threading.Thread(target=self._play, name='bag_player', daemon=True)
        thread.start()
        self._thread = thread       # published started: stop() from another thread joins it
        return self

    def stop(self, timeout_s=2.0):
        """Stop playback and wait for the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _publish_clock(self, bag_ns):
        if self._clock_publisher is not None:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            self._clock_publisher.publish(msg)

    def _play(self):
        try:
            while not self._stop.is_set():
                self._play_once()
                self.loops_done += 1
                if not self.loop:
                    break
        except BagError as error:
            self.error = str(error)
            self.get_logger().error(self.error)
        finally:
            self.finished.set()

    def _play_once(self):
        first_ns = self.reader.start_time_ns + self.start_offset_ns
        wall_start = time.monotonic()
        next_clock_ns = first_ns
        stream = self.reader.messages(topics=list(self._replay_publishers), start_ns=first_ns)
        for topic, _, stamp_ns, cdr in stream:
            due = wall_start + (stamp_ns - first_ns) / 1e9 / self.rate
            while True:  # sleep until due, keeping /clock ticking meanwhile
                if self._stop.is_set():
                    return
                now = time.monotonic()
                bag_now_ns = first_ns + int((now - wall_start) * self.rate * 1e9)
                if bag_now_ns >= next_clock_ns:
                    self._publish_clock(min(bag_now_ns, stamp_ns))
                    next_clock_ns = bag_now_ns + self._clock_period_ns
                if now >= due:
                    break
                time.sleep(min(due - now, self._clock_period_ns / 1e9 / self.rate, 0.05))
            self._replay_publishers[topic].publish(bytes(cdr))
            self.published[topic] += 1

    def destroy_node(self):
        self.stop()
        self.reader.close()
        return super().destroy_node()
