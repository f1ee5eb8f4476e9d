"""Depth Image / PointCloud2 ⇄ numpy: round trips, step / row_step, organised vs dense."""

import numpy as np
import pytest
from std_msgs.msg import Header

from evspec_depth import conversions as conv


def _depth():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.2, (6, 8)).astype(np.float32)
    depth[1, 2] = np.nan
    return depth


def test_depth_image_round_trip_and_padded_step():
    depth = _depth()
    msg = conv.depth_image_msg(depth, Header(frame_id='cam'))
    assert (msg.encoding, msg.step, msg.height, msg.width) == ('32FC1', 32, 6, 8)
    assert msg.header.frame_id == 'cam' and len(msg.data) == 6 * 8 * 4
    np.testing.assert_array_equal(conv.image_to_numpy(msg), depth)
    padded = np.zeros((6, 10), np.float32)
    padded[:, :8] = depth
    msg.step = 40
    msg.data = padded.tobytes()
    np.testing.assert_array_equal(conv.image_to_numpy(msg), depth)
    msg.encoding = '64FC3'
    with pytest.raises(conv.ConversionError):
        conv.image_to_numpy(msg)


def test_organised_and_dense_clouds():
    depth = _depth()
    rx = np.tile(np.linspace(-0.5, 0.5, 8, dtype=np.float32), (6, 1))
    ry = np.tile(np.linspace(-0.4, 0.4, 6, dtype=np.float32)[:, None], (1, 8))
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[..., 0] = 200
    cloud = conv.pointcloud_msg(depth, rx, ry, Header(), organized=True, rgb=rgb)
    assert (cloud.height, cloud.width, cloud.point_step) == (6, 8, 16) and not cloud.is_dense
    pts = conv.pointcloud2_to_numpy(cloud)
    np.testing.assert_array_equal(pts['z'], depth)
    np.testing.assert_allclose(pts['x'], depth * rx)
    assert pts['rgb'].view(np.uint32)[0, 0] == 200 << 16
    dense = conv.pointcloud_msg(depth, rx, ry, Header(), organized=False)
    assert (dense.height, dense.width) == (1, 47) and dense.is_dense
    assert np.all(np.isfinite(conv.pointcloud2_to_numpy(dense)['z']))


def test_organised_cloud_kernel_and_numpy_paths_give_the_same_bytes(monkeypatch):
    """The one-pass numba fill and the numpy field writes build identical clouds."""
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.3, 2.0, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    ray_x = rng.uniform(-0.5, 0.5, depth.shape).astype(np.float32)
    ray_y = rng.uniform(-0.4, 0.4, depth.shape).astype(np.float32)
    fast = conv.pointcloud_msg(depth, ray_x, ray_y, Header())
    monkeypatch.setattr(conv, '_kernels', lambda: None)
    slow = conv.pointcloud_msg(depth, ray_x, ray_y, Header())
    assert bytes(fast.data) == bytes(slow.data)
    points = conv.pointcloud2_to_numpy(fast)
    np.testing.assert_array_equal(points['z'], depth)
