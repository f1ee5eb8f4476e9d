"""In-process tests of segmentation_node: pairing, outputs, bad inputs, diagnostics."""

import array
import subprocess
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from evspec_driver.ros_utils import SENSOR_QOS, reliable_qos
from evspec_segmentation.conversions import (ImageFormatError, cube_to_rgb, image_to_depth,
                                             image_to_rgb)
from evspec_segmentation.segmentation_node import SegmentationNode


def _image(array_hw, encoding, stamp_ns, step=None, frame_id='evspec_camera_optical_frame'):
    msg = Image()
    a = np.ascontiguousarray(array_hw)
    msg.height, msg.width = a.shape[:2]
    msg.encoding = encoding
    row = a.shape[1] * (a.shape[2] if a.ndim == 3 else 1) * a.itemsize
    step = step or row
    padded = np.zeros((a.shape[0], step), np.uint8)
    padded[:, :row] = a.view(np.uint8).reshape(a.shape[0], row)
    msg.step = step
    msg.data = array.array('B', padded.tobytes())
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10 ** 9)
    msg.header.frame_id = frame_id
    return msg


def _scene(h=96, w=128):
    """Small synthetic RGB-D frame: a green leaf disc and a brown bar on black, far NaN."""
    rgb = np.zeros((h, w, 3), np.uint8)
    depth = np.full((h, w), np.nan, np.float32)
    yy, xx = np.mgrid[:h, :w]
    leaf = (yy - 40) ** 2 + (xx - 40) ** 2 < 20 ** 2
    bar = (np.abs(yy - 75) < 5) & (xx > 20)
    rgb[leaf] = (60, 110, 0)
    depth[leaf] = 0.95
    rgb[bar] = (80, 60, 0)
    depth[bar] = 1.0
    return rgb, depth


class _Harness(Node):
    def __init__(self, ros):
        super().__init__('seg_test_harness', context=ros.context)
        self.rgb_pub = self.create_publisher(Image, 'spectral/rgb', reliable_qos())
        self.depth_pub = self.create_publisher(Image, 'depth/image', SENSOR_QOS)
        self.labels, self.overlays, self.diagnostics = [], [], []
        self.create_subscription(Image, 'segmentation/labels', self.labels.append,
                                 reliable_qos())
        self.create_subscription(Image, 'segmentation/overlay', self.overlays.append,
                                 reliable_qos())
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)

    def _on_diag(self, msg):
        for status in msg.status:
            if 'segmentation' in status.name:
                self.diagnostics.append(status)

    def last_values(self):
        status = self.diagnostics[-1]
        return status, {kv.key: kv.value for kv in status.values}


def _start(ros, **overrides):
    params = [Parameter(k, value=v) for k, v in overrides.items()]
    node = ros.add(SegmentationNode(context=ros.context, parameter_overrides=params))
    harness = ros.add(_Harness(ros))
    assert ros.spin_until(lambda: harness.rgb_pub.get_subscription_count() > 0 and
                          harness.depth_pub.get_subscription_count() > 0 and
                          node._labels_pub.get_subscription_count() > 0 and
                          node._overlay_pub.get_subscription_count() > 0, 10.0)
    return node, harness


def test_paired_rgb_and_depth_give_labels_and_overlay(ros):
    node, harness = _start(ros)
    rgb, depth = _scene()
    stamp = 1_700_000_000_123_456_789
    harness.rgb_pub.publish(_image(rgb, 'rgb8', stamp))
    harness.depth_pub.publish(_image(depth, '32FC1', stamp + 10_000_000))   # 10 ms apart
    assert ros.spin_until(lambda: harness.labels and harness.overlays, 20.0)
    labels, overlay = harness.labels[0], harness.overlays[0]
    assert labels.encoding == 'mono8' and overlay.encoding == 'rgb8'
    assert (labels.height, labels.width) == rgb.shape[:2]
    assert (labels.header.stamp.sec * 10 ** 9 + labels.header.stamp.nanosec) == \
        stamp + 10_000_000                           # the depth image's header
    assert labels.header.frame_id == 'evspec_camera_optical_frame'
    values = np.frombuffer(labels.data, np.uint8).reshape(labels.height, labels.width)
    assert set(np.unique(values)) <= {0, 1, 2}
    assert np.mean(values[np.isnan(depth)] == 0) > 0.9            # far black: background
    assert ros.spin_until(lambda: harness.diagnostics and
                          'fraction_leaf' in harness.last_values()[1], 5.0)
    status, kv = harness.last_values()
    assert int(kv['published']) == 1 and int(kv['paired']) == 1
    total = sum(float(kv[f'fraction_{c}']) for c in ('background', 'leaf', 'branch'))
    assert total == pytest.approx(1.0, abs=1e-3)
    assert float(kv['latency_ms']) > 0


def test_one_stream_stopping_is_counted_and_reported(ros):
    node, harness = _start(ros, stream_timeout_s=0.5, max_pending=3)
    rgb, depth = _scene(48, 64)
    sent = 0
    for k in range(60):                                 # depth only: colour has stopped
        harness.depth_pub.publish(_image(depth, '32FC1', (k + 1) * 10 ** 8))
        sent += 1
        ros.spin_for(0.1)
        if harness.diagnostics and 'unpaired' in harness.last_values()[0].message:
            break
    status, kv = harness.last_values()
    assert 'unpaired' in status.message and 'spectral/rgb' in status.message
    assert status.level == b'\x01'                      # WARN
    assert ros.spin_until(lambda: node.counters['depth_received'] == sent, 2.0)
    assert int(kv['published']) == 0 and node.counters['published'] == 0
    assert node._pairer.counters['unpaired_depth'] >= sent - 3 - 1
    assert not harness.labels


def test_stamps_beyond_tolerance_never_pair(ros):
    node, harness = _start(ros, sync_tolerance_s=0.01)
    rgb, depth = _scene(48, 64)
    harness.rgb_pub.publish(_image(rgb, 'rgb8', 10 ** 9))
    harness.depth_pub.publish(_image(depth, '32FC1', 10 ** 9 + 50_000_000))    # 50 ms
    ros.spin_for(1.0)
    assert not harness.labels
    assert node.counters['published'] == 0


def test_size_mismatch_and_bad_messages_are_dropped_and_counted(ros):
    node, harness = _start(ros)
    rgb, depth = _scene(48, 64)
    harness.rgb_pub.publish(_image(rgb, 'rgb8', 10 ** 9))
    harness.depth_pub.publish(_image(depth[:40], '32FC1', 10 ** 9))           # 64x40 vs 64x48
    harness.rgb_pub.publish(_image(rgb, 'mono8', 2 * 10 ** 9))                # wrong encoding
    empty = Image(encoding='32FC1')
    harness.depth_pub.publish(empty)                                          # empty frame
    assert ros.spin_until(lambda: node.counters['bad_input'] >= 3, 5.0)
    assert node.counters['size_mismatch'] == 1
    assert ros.spin_until(lambda: harness.diagnostics and
                          'last_error' in harness.last_values()[1], 5.0)
    assert not harness.labels
    # the node is still alive and processes a good pair afterwards
    harness.rgb_pub.publish(_image(rgb, 'rgb8', 3 * 10 ** 9))
    harness.depth_pub.publish(_image(depth, '32FC1', 3 * 10 ** 9))
    assert ros.spin_until(lambda: harness.labels, 20.0)


def test_corrupt_model_file_stops_startup_with_exit_code_2(tmp_path, ros_env):
    corrupt = tmp_path / 'broken_model.npz'
    corrupt.write_bytes(b'not a model')
    code = ('import sys; from evspec_segmentation.segmentation_node import main; '
            f'sys.exit(main(["--ros-args", "-p", "model:={corrupt}"]))')
    result = subprocess.run([sys.executable, '-c', code], env=ros_env, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'broken_model.npz' in result.stderr and 'model' in result.stderr
    assert 'Traceback' not in result.stderr


# ------------------------------------------------------------------ conversions

def test_conversions_honour_step_encoding_and_endianness():
    rgb, depth = _scene(6, 5)
    rgb[0, 0] = (1, 2, 3)
    msg = _image(rgb, 'rgb8', 0, step=20)                # 15 bytes of pixels + 5 padding
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)
    bgr = _image(np.ascontiguousarray(rgb[..., ::-1]), 'bgr8', 0)
    np.testing.assert_array_equal(image_to_rgb(bgr), rgb)
    d = np.where(np.isnan(depth), np.float32(np.nan), depth)
    got = image_to_depth(_image(d, '32FC1', 0, step=24))
    np.testing.assert_array_equal(np.isnan(got), np.isnan(d))
    big = _image(d.astype('>f4'), '32FC1', 0)
    big.is_bigendian = 1
    np.testing.assert_allclose(image_to_depth(big)[~np.isnan(d)], d[~np.isnan(d)])
    mm = _image(np.where(np.isnan(d), 0, d * 1000).astype(np.uint16), '16UC1', 0)
    np.testing.assert_allclose(image_to_depth(mm)[~np.isnan(d)], d[~np.isnan(d)], atol=1e-3)
    assert np.isnan(image_to_depth(mm)[np.isnan(d)]).all()
    short = _image(rgb, 'rgb8', 0)
    short.data = short.data[:-4]
    with pytest.raises(ImageFormatError, match='bytes'):
        image_to_rgb(short)
    with pytest.raises(ImageFormatError, match='empty'):
        image_to_depth(Image(encoding='32FC1'))


def test_cube_to_rgb_picks_bands_by_name_or_wavelength():
    from evspec_msgs.msg import MultispectralCube
    h, w = 2, 3
    cube = MultispectralCube(height=h, width=w)
    cube.band_names = ['NIR850', 'B', 'G', 'R']
    cube.wavelengths_nm = [850.0, 450.0, 520.0, 638.0]
    planes = np.stack([np.full((h, w), v, np.float32) for v in (0.9, 0.1, 0.2, 0.3)])
    planes[3, 0, 0] = np.nan
    cube.reflectance = array.array('f', planes.tobytes())
    rgb = cube_to_rgb(cube)
    assert rgb.shape == (h, w, 3)
    assert rgb[0, 1].tolist() == [round(255 * 0.3 ** (1 / 2.2)), round(255 * 0.2 ** (1 / 2.2)),
                                  round(255 * 0.1 ** (1 / 2.2))]
    assert rgb[0, 0, 0] == 0                                      # NaN = no estimate
    cube.band_names = ['a', 'b', 'c', 'd']                        # names unknown: wavelengths
    np.testing.assert_array_equal(cube_to_rgb(cube), rgb)
    cube.wavelengths_nm = [850.0, 800.0, 750.0, 700.0]
    with pytest.raises(ImageFormatError, match='red band'):
        cube_to_rgb(cube)
