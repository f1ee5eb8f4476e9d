"""Depth images and point clouds ⇄ sensor_msgs, nothing else (no algorithms here).

Building: every ``data`` field is one ``array.array('B')`` allocated at its final size;
numpy writes the pixels / points straight into it through a buffer view, so building an
Image or PointCloud2 costs one pass over the output and no intermediate ``bytes`` (the
generated setter takes an ``array.array('B')`` as is; anything else is copied element
by element, ~0.1 s per million — DESIGN §7).

Reading: :func:`image_to_numpy` and :func:`pointcloud2_to_numpy` view ``data`` without
copying and honour ``step`` / ``row_step``, ``is_bigendian`` and the encoding. Organised
clouds come back (H, W) — not flattened (ros2/common_interfaces#236).
"""

import array

import numpy as np

IMAGE_ENCODINGS = {'32FC1': (np.float32, 1), 'mono8': (np.uint8, 1), 'rgb8': (np.uint8, 3),
                   'bgr8': (np.uint8, 3), '16UC1': (np.uint16, 1), 'mono16': (np.uint16, 1)}
POINT_FIELD_FLOAT32 = 7           # sensor_msgs/PointField.FLOAT32
POINT_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4')])
POINT_RGB_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('rgb', '<f4')])


class ConversionError(ValueError):
    """A message whose encoding, sizes or fields cannot be converted."""


def _kernels():
    """Return the numba kernels of ``core`` (one-pass cloud fill), or None without numba."""
    from evspec_depth.core.backend import numba_kernels
    return numba_kernels()


def byte_buffer(nbytes):
    """Return ``(array.array('B') of nbytes, writable uint8 numpy view of it)``."""
    buf = array.array('B', bytes(1)) * int(nbytes) if nbytes else array.array('B')
    view = np.frombuffer(buf, dtype=np.uint8) if nbytes else np.zeros(0, np.uint8)
    return buf, view


def depth_image_msg(depth, header):
    """Build a ``sensor_msgs/Image`` 32FC1 [m] (NaN = no depth, REP 118) from (H, W)."""
    from sensor_msgs.msg import Image
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ConversionError(f'depth must be (H, W), got shape {depth.shape}')
    height, width = depth.shape
    buf, view = byte_buffer(height * width * 4)
    view.view('<f4').reshape(height, width)[:] = depth
    msg = Image(height=height, width=width, encoding='32FC1', is_bigendian=False,
                step=width * 4)
    msg.header = header
    msg.data = buf
    return msg


def image_to_numpy(msg):
    """View an Image's pixels as (H, W) or (H, W, C) numpy (no copy; honours ``step``)."""
    if msg.encoding not in IMAGE_ENCODINGS:
        raise ConversionError(f'unsupported image encoding {msg.encoding!r}; expected one '
                              f'of {", ".join(IMAGE_ENCODINGS)}')
    dtype, channels = IMAGE_ENCODINGS[msg.encoding]
    dtype = np.dtype(dtype).newbyteorder('>' if msg.is_bigendian else '<')
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if step < width * channels * dtype.itemsize or len(msg.data) < step * height:
        raise ConversionError(f'image {width}x{height} {msg.encoding}: step {step} and '
                              f'{len(msg.data)} bytes are too small')
    raw = np.frombuffer(msg.data, dtype=np.uint8, count=step * height).reshape(height, step)
    pixels = raw[:, :width * channels * dtype.itemsize].view(dtype)
    pixels = pixels.reshape(height, width, channels) if channels > 1 else pixels
    return pixels


def point_fields(with_rgb):
    """Return the PointField list: x, y, z float32 (+ rgb packed as float32, PCL style)."""
    from sensor_msgs.msg import PointField
    names = ('x', 'y', 'z', 'rgb') if with_rgb else ('x', 'y', 'z')
    return [PointField(name=n, offset=4 * i, datatype=POINT_FIELD_FLOAT32, count=1)
            for i, n in enumerate(names)]


def pack_rgb(rgb):
    """Pack (..., 3) uint8 colours into float32 values (0x00RRGGBB bit pattern)."""
    rgb = np.asarray(rgb, np.uint8)
    packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) \
        | rgb[..., 2].astype(np.uint32)
    return packed.view(np.float32)


def pointcloud_msg(depth, ray_x, ray_y, header, organized=True, rgb=None):
    """Build a ``sensor_msgs/PointCloud2`` from a depth image and the camera rays.

    ``depth`` (H, W) [m] (NaN = none), ``ray_x`` / ``ray_y`` (H, W): ray directions at
    ``z = 1`` (``x = Z · ray_x``). ``organized``: H × W cloud with NaN points
    (``is_dense`` false), else only valid points, 1 × N (``is_dense`` true). ``rgb``:
    optional (H, W, 3) uint8 colours → an ``rgb`` field.
    """
    from sensor_msgs.msg import PointCloud2
    depth = np.asarray(depth, np.float32)
    height, width = depth.shape
    dtype = POINT_RGB_DTYPE if rgb is not None else POINT_DTYPE
    if organized:
        mask = None
        n_h, n_w = height, width
    else:
        mask = np.isfinite(depth)
        n_h, n_w = 1, int(np.count_nonzero(mask))
    buf, view = byte_buffer(n_h * n_w * dtype.itemsize)
    points = view.view(dtype).reshape(n_h, n_w) if n_w else np.zeros((n_h, 0), dtype)
    kernels = _kernels() if mask is None and rgb is None else None
    if kernels is not None and depth.flags.c_contiguous and \
            ray_x.dtype == np.float32 and ray_y.dtype == np.float32:
        kernels.fill_xyz(depth, ray_x, ray_y, view.view('<f4'))
    elif mask is None:
        np.multiply(depth, ray_x, out=points['x'])
        np.multiply(depth, ray_y, out=points['y'])
        points['z'] = depth
        if rgb is not None:
            points['rgb'] = pack_rgb(rgb)
    elif n_w:
        z = depth[mask]
        points['x'][0] = z * ray_x[mask]
        points['y'][0] = z * ray_y[mask]
        points['z'][0] = z
        if rgb is not None:
            points['rgb'][0] = pack_rgb(np.asarray(rgb)[mask])
    msg = PointCloud2(height=n_h, width=n_w, fields=point_fields(rgb is not None),
                      is_bigendian=False, point_step=dtype.itemsize,
                      row_step=dtype.itemsize * n_w, is_dense=not organized)
    msg.header = header
    msg.data = buf
    return msg


def pointcloud2_to_numpy(msg):
    """View a PointCloud2's float32 fields as structured (H, W); copies only padded rows."""
    fields = sorted(msg.fields, key=lambda f: f.offset)
    for f in fields:
        if f.datatype != POINT_FIELD_FLOAT32 or f.count != 1:
            raise ConversionError(f'field {f.name!r}: only float32 count-1 fields are '
                                  'supported')
    order = '>' if msg.is_bigendian else '<'
    dtype = np.dtype({'names': [f.name for f in fields],
                      'formats': [order + 'f4'] * len(fields),
                      'offsets': [f.offset for f in fields],
                      'itemsize': int(msg.point_step)})
    height, width = int(msg.height), int(msg.width)
    row_step = int(msg.row_step)
    if row_step < width * msg.point_step or len(msg.data) < row_step * height:
        raise ConversionError(f'cloud {width}x{height}: row_step {row_step} and '
                              f'{len(msg.data)} bytes do not fit')
    raw = np.frombuffer(msg.data, dtype=np.uint8, count=row_step * height)
    raw = raw.reshape(height, row_step)[:, :width * msg.point_step]
    return np.ascontiguousarray(raw).view(dtype).reshape(height, width)


def camera_info_msg(calib, header):
    """Build the depth image's ``sensor_msgs/CameraInfo`` (the calibrated camera)."""
    from evspec_driver.conversions import camera_info_msg as driver_camera_info
    from evspec_driver.core.calibration import camera_info_fields
    return driver_camera_info(camera_info_fields(calib, 'camera'), header.stamp,
                              header.frame_id)


def packet_payload(msg):
    """Return ``(words bytes view, encoding)`` of an EventPacket, validated.

    Raises ``evspec_driver.conversions.PacketFormatError`` for an unknown encoding, a
    big-endian packet or a byte count that is not whole words.
    """
    from evspec_driver.conversions import packet_words
    words = packet_words(msg)
    return words.view(np.uint8), msg.encoding
