"""segmentation_node: leaf / branch / background masks from RGB-D.

Subscribes to ``spectral/rgb`` (``sensor_msgs/Image`` rgb8 / bgr8 / rgba8 / bgra8,
reliable), ``spectral/cube`` (``evspec_msgs/MultispectralCube`` with R, G, B bands,
reliable; parameter ``use_cube``) and ``depth/image`` (``sensor_msgs/Image`` 32FC1 [m], NaN
= none, or 16UC1 [mm]; sensor-data QoS). Colour and depth are paired by header stamp
(:class:`~evspec_segmentation.core.sync.StampPairer`, ``sync_tolerance_s``); each pair goes
through graph segmentation + the shallow CNN
(:class:`~evspec_segmentation.core.classifier.SegmentClassifier`) and out on
``segmentation/labels`` (mono8: 0 background, 1 leaf, 2 branch) and
``segmentation/overlay`` (rgb8), both with the depth image's header. A depth-only or
colour-only model (parameter ``model``) needs only its own stream.

Threads: callbacks only convert, validate and pair; inference runs on a worker thread
behind a bounded queue (``queue_size``, drop-oldest, counted). Unpaired frames, size
mismatches, bad encodings and empty images are counted and dropped (warning throttled);
``/diagnostics`` (1 Hz) carries the counters, the class fractions of the last output, the
latency and, when one stream has stopped while the other goes on, says so.
"""

import collections
import threading
import time
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import Image

from evspec_driver.ros_utils import (SENSOR_QOS, declare_bool, declare_float, declare_int,
                                     declare_str, diagnostic_array, reliable_qos, run_node)
from evspec_segmentation.conversions import (ImageFormatError, cube_to_rgb, image_to_depth,
                                             image_to_rgb, labels_to_image, rgb_to_image)
from evspec_segmentation.core.classifier import (SegmentClassifier, class_fractions,
                                                 label_overlay, shipped_model_path)
from evspec_segmentation.core.cnn import ModelError
from evspec_segmentation.core.graph_segmentation import SegmentationInputError
from evspec_segmentation.core.sync import StampPairer

WARN_PERIOD_S = 5.0


@dataclass(frozen=True)
class SegmentationConfig:
    """The node's parameters after validation (units in the names)."""

    model: str
    sync_tolerance_s: float
    depth_weight: float
    overlay_alpha: float
    queue_size: int
    max_pending: int
    stream_timeout_s: float
    use_cube: bool


def _stamp_s(header):
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _weight(value):
    """Node parameter → classifier override: a negative weight means the model's own."""
    return None if value < 0 else float(value)


class SegmentationNode(Node):
    """Fuses an RGB image and a depth image into a per-pixel material label map."""

    def __init__(self, **kwargs):
        super().__init__('evspec_segmentation', **kwargs)
        self.config = self._declare_parameters()
        path = self.config.model or str(shipped_model_path('rgbd'))
        try:
            self.classifier = SegmentClassifier(path,
                                                depth_weight=_weight(self.config.depth_weight))
        except ModelError as error:
            raise ValueError(f"parameter 'model': {error}") from None
        self.counters = collections.Counter()
        self._lock = threading.Lock()
        self._work = collections.deque()
        self._work_ready = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._pairer = StampPairer(self.config.sync_tolerance_s, self.config.max_pending)
        self._last_arrival = {'colour': None, 'depth': None}
        self._last_output = None         # (fractions, latency_ms, segments)
        self._last_error = ''
        self._last_warn = {}

        self._labels_pub = self.create_publisher(Image, 'segmentation/labels', reliable_qos())
        self._overlay_pub = self.create_publisher(Image, 'segmentation/overlay',
                                                  reliable_qos())
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        if self.classifier.needs_rgb:
            self.create_subscription(Image, 'spectral/rgb', self._on_rgb, reliable_qos())
            if self.config.use_cube:
                from evspec_msgs.msg import MultispectralCube
                self.create_subscription(MultispectralCube, 'spectral/cube', self._on_cube,
                                         reliable_qos())
        if self.classifier.needs_depth:
            self.create_subscription(Image, 'depth/image', self._on_depth, SENSOR_QOS)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(1.0, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._run_worker, name='segmentation_worker',
                                        daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'ready: {self.classifier.modality} model {self.classifier.model.source} '
            f'({self.classifier.model.parameter_count()} weights), sync tolerance '
            f'{self.config.sync_tolerance_s} s')

    # ------------------------------------------------------------------ parameters

    def _declare_parameters(self):
        return SegmentationConfig(
            model=declare_str(self, 'model', '',
                              'segment classifier weights (.npz); empty = the shipped RGBD '
                              'model', read_only=True),
            sync_tolerance_s=declare_float(self, 'sync_tolerance_s', 0.5, 0.0, 60.0,
                                           'largest stamp difference of a paired RGB and '
                                           'depth image [s]'),
            depth_weight=declare_float(self, 'depth_weight', -1.0, -1.0, 100.0,
                                       'weight of depth against colour in the graph '
                                       'segmentation [1/m]; -1 = the value the model was '
                                       'trained with'),
            overlay_alpha=declare_float(self, 'overlay_alpha', 0.5, 0.0, 1.0,
                                        'share of the label colour in segmentation/overlay '
                                        '[1]'),
            queue_size=declare_int(self, 'queue_size', 2, 1, 32,
                                   'paired frames waiting for the classifier; beyond it the '
                                   'oldest is dropped and counted [frames]', read_only=True),
            max_pending=declare_int(self, 'max_pending', 8, 1, 256,
                                    'unpaired frames kept per stream while waiting for a '
                                    'partner [frames]', read_only=True),
            stream_timeout_s=declare_float(self, 'stream_timeout_s', 2.0, 0.1, 600.0,
                                           'a stream silent this long while the other '
                                           'arrives is reported as stopped [s]'),
            use_cube=declare_bool(self, 'use_cube', True,
                                  'also take colour from spectral/cube (R, G, B bands)',
                                  read_only=True))

    def _validate_parameters(self, parameters):
        for p in parameters:
            if p.name == 'depth_weight' and not (p.value >= 0.0 or p.value == -1.0):
                return SetParametersResult(successful=False,
                                           reason='depth_weight must be -1 (the model\'s) or '
                                                  'in [0, 100] [1/m]')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters):
        values = {p.name: p.value for p in parameters}
        with self._lock:
            fields = {k: getattr(self.config, k) for k in SegmentationConfig.__annotations__}
            fields.update({k: v for k, v in values.items() if k in fields})
            self.config = SegmentationConfig(**fields)
            if 'sync_tolerance_s' in values:
                self._pairer.tolerance_s = float(values['sync_tolerance_s'])
            if 'depth_weight' in values:
                self.classifier = SegmentClassifier(self.classifier.model,
                                                    depth_weight=_weight(values['depth_weight']))

    # ------------------------------------------------------------------ callbacks

    def _warn(self, key, text):
        now = time.monotonic()
        if now - self._last_warn.get(key, -1e9) >= WARN_PERIOD_S:
            self._last_warn[key] = now
            self.get_logger().warning(text)

    def _bad_input(self, topic, error):
        self.counters['bad_input'] += 1
        self._last_error = f'{topic}: {error}'
        self._warn(topic, f'dropped a {topic} message: {error}')

    def _on_rgb(self, msg):
        self.counters['colour_received'] += 1
        try:
            rgb = image_to_rgb(msg)
        except ImageFormatError as error:
            self._bad_input('spectral/rgb', error)
            return
        self._offer('colour', msg.header, rgb)

    def _on_cube(self, msg):
        self.counters['cube_received'] += 1
        try:
            rgb = cube_to_rgb(msg)
        except ImageFormatError as error:
            self._bad_input('spectral/cube', error)
            return
        self._offer('colour', msg.header, rgb)

    def _on_depth(self, msg):
        self.counters['depth_received'] += 1
        try:
            depth = image_to_depth(msg)
        except ImageFormatError as error:
            self._bad_input('depth/image', error)
            return
        self._offer('depth', msg.header, depth)

    def _offer(self, stream, header, array):
        """Pair (or pass through, for a one-modality model) and queue the work."""
        self._last_arrival[stream] = time.monotonic()
        if not (self.classifier.needs_rgb and self.classifier.needs_depth):
            rgb, depth = (array, None) if stream == 'colour' else (None, array)
            self._enqueue(header, rgb, depth)
            return
        with self._lock:
            pair = self._pairer.add(stream, _stamp_s(header), (header, array))
        if pair is None:
            return
        (colour_header, rgb), (depth_header, depth), _, _ = pair
        if rgb.shape[:2] != depth.shape:
            self._bad_input('pair', f'colour image is {rgb.shape[1]}x{rgb.shape[0]} but '
                                    f'depth image is {depth.shape[1]}x{depth.shape[0]}')
            self.counters['size_mismatch'] += 1
            return
        self._enqueue(depth_header, rgb, depth)

    def _enqueue(self, header, rgb, depth):
        with self._work_ready:
            self._work.append((header, rgb, depth))
            while len(self._work) > self.config.queue_size:
                self._work.popleft()
                self.counters['queue_dropped'] += 1
            self._work_ready.notify()

    # ------------------------------------------------------------------ worker

    def _run_worker(self):
        while not self._stop.is_set():
            with self._work_ready:
                while not self._work and not self._stop.is_set():
                    self._work_ready.wait(0.2)
                if self._stop.is_set():
                    return
                header, rgb, depth = self._work.popleft()
                classifier, alpha = self.classifier, self.config.overlay_alpha
            t0 = time.perf_counter()
            try:
                result = classifier.predict(rgb, depth)
            except (SegmentationInputError, ValueError) as error:
                self._bad_input('segmentation', error)
                continue
            latency_ms = 1e3 * (time.perf_counter() - t0)
            try:
                self._labels_pub.publish(labels_to_image(result.labels, header))
                self._overlay_pub.publish(rgb_to_image(label_overlay(rgb, result.labels,
                                                                     alpha), header))
            except Exception as error:  # noqa: B902 - a context shut down mid-publish
                if self._stop.is_set():
                    return
                self._last_error = f'publish: {error}'
                continue
            self.counters['published'] += 1
            self._last_output = (class_fractions(result.labels), latency_ms,
                                 result.timings_ms['segments'])

    def destroy_node(self):
        """Stop the worker thread, then destroy the node."""
        self._stop.set()
        with self._work_ready:
            self._work_ready.notify_all()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=2.0)
        return super().destroy_node()

    # ------------------------------------------------------------------ diagnostics

    def _stream_states(self):
        now = time.monotonic()
        needed = [s for s, need in (('colour', self.classifier.needs_rgb),
                                    ('depth', self.classifier.needs_depth)) if need]
        ages = {s: (None if self._last_arrival[s] is None else now - self._last_arrival[s])
                for s in needed}
        stopped = [s for s in needed
                   if any(ages[o] is not None and ages[o] < self.config.stream_timeout_s
                          for o in needed if o != s)
                   and (ages[s] is None or ages[s] >= self.config.stream_timeout_s)]
        return ages, stopped

    def _publish_diagnostics(self):
        with self._lock:
            counters = dict(self._pairer.counters)
        counters.update(self.counters)
        ages, stopped = self._stream_states()
        values = {k: counters.get(k, 0) for k in (
            'colour_received', 'cube_received', 'depth_received', 'paired', 'published',
            'unpaired_colour', 'unpaired_depth', 'time_resets', 'size_mismatch', 'bad_input',
            'queue_dropped')}
        values['modality'] = self.classifier.modality
        values['model'] = self.classifier.model.source
        for s, age in ages.items():
            values[f'{s}_age_s'] = 'never' if age is None else f'{age:.2f}'
        if self._last_output is not None:
            fractions, latency_ms, segments = self._last_output
            values.update({f'fraction_{k}': f'{v:.4f}' for k, v in fractions.items()})
            values['latency_ms'] = f'{latency_ms:.1f}'
            values['segments'] = segments
        if self._last_error:
            values['last_error'] = self._last_error
        topic = {'colour': 'spectral/rgb', 'depth': 'depth/image'}
        if stopped:
            level = DiagnosticStatus.WARN
            message = 'unpaired: ' + ', '.join(
                f'no {topic[s]} for {self.config.stream_timeout_s:g} s while the other '
                'stream arrives' for s in stopped) + '; no output'
        elif counters.get('published', 0) == 0:
            level = DiagnosticStatus.OK if not counters.get('bad_input') else \
                DiagnosticStatus.WARN
            message = 'waiting for ' + ' + '.join(topic[s] for s in ages)
            if counters.get('bad_input'):
                message += f'; dropped {counters["bad_input"]} bad inputs'
        else:
            level = DiagnosticStatus.OK
            message = f'{counters["published"]} label maps published'
        self._diagnostics.publish(diagnostic_array(self, 'segmentation', level, message,
                                                   values))


def main(args=None):
    """Entry point of ``ros2 run evspec_segmentation segmentation_node``."""
    return run_node(SegmentationNode, args, program='segmentation_node')
