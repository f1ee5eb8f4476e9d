"""Image / MultispectralCube messages ⇄ numpy, nothing else.

Received images are read through their buffer honouring ``step`` (row stride in bytes),
``encoding`` and ``is_bigendian`` (``np.frombuffer(...).reshape(h, step // itemsize)[:,
:w·channels]``); published images are filled with one memcpy (``array.array('B')``, never
element by element: DESIGN §7).

Accepted inputs:

- colour ``sensor_msgs/Image``: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` → (H, W, 3) uint8 RGB;
- depth ``sensor_msgs/Image``: ``32FC1`` [m] (NaN = none, REP 118) and ``16UC1`` [mm]
  (0 = none) → (H, W) float32 [m], NaN = none; non-finite and ≤ 0 values become NaN;
- ``evspec_msgs/MultispectralCube`` with red / green / blue bands (by name R/G/B or
  red/green/blue, else the bands nearest 638 / 520 / 450 nm within 40 nm) → (H, W, 3)
  uint8 through :func:`evspec_segmentation.core.dataset.encode_rgb8` (NaN → 0).
"""

import array

import numpy as np

from evspec_segmentation.core.dataset import encode_rgb8

__all__ = ['ImageFormatError', 'image_to_rgb', 'image_to_depth', 'cube_to_rgb',
           'labels_to_image', 'rgb_to_image', 'COLOUR_ENCODINGS', 'DEPTH_ENCODINGS']

COLOUR_ENCODINGS = {'rgb8': (3, (0, 1, 2)), 'bgr8': (3, (2, 1, 0)),
                    'rgba8': (4, (0, 1, 2)), 'bgra8': (4, (2, 1, 0))}
DEPTH_ENCODINGS = ('32FC1', '16UC1')
RGB_BANDS = (('r', 'red', 638.0), ('g', 'green', 520.0), ('b', 'blue', 450.0))
BAND_TOLERANCE_NM = 40.0


class ImageFormatError(ValueError):
    """A message that cannot be read as the expected image (encoding, size, step, length)."""


def _rows(msg, itemsize, channels):
    """Return a (H, W·channels) view of ``msg.data`` with the right stride."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise ImageFormatError(f'empty image ({w}x{h})')
    row_bytes = w * channels * itemsize
    if step < row_bytes:
        raise ImageFormatError(f'step {step} < width {w} x {channels} x {itemsize} bytes')
    if step % itemsize:
        raise ImageFormatError(f'step {step} is not a multiple of {itemsize} bytes')
    raw = msg.data
    if len(raw) < step * (h - 1) + row_bytes:
        raise ImageFormatError(f'data has {len(raw)} bytes, {w}x{h} with step {step} needs '
                               f'{step * (h - 1) + row_bytes}')
    buffer = np.frombuffer(raw, dtype=np.uint8, count=min(len(raw), step * h))
    if buffer.size < step * h:     # last row not padded to the full step
        buffer = np.concatenate([buffer, np.zeros(step * h - buffer.size, np.uint8)])
    return buffer.reshape(h, step)[:, :row_bytes]


def image_to_rgb(msg):
    """Colour ``sensor_msgs/Image`` → (H, W, 3) uint8 RGB (copy)."""
    spec = COLOUR_ENCODINGS.get(msg.encoding)
    if spec is None:
        raise ImageFormatError(f'colour image encoding {msg.encoding!r} not supported '
                               f'(use {", ".join(COLOUR_ENCODINGS)})')
    channels, order = spec
    rows = _rows(msg, 1, channels).reshape(int(msg.height), int(msg.width), channels)
    return np.ascontiguousarray(rows[:, :, list(order)])


def image_to_depth(msg):
    """Depth ``sensor_msgs/Image`` (32FC1 m or 16UC1 mm) → (H, W) float32 [m], NaN = none."""
    if msg.encoding == '32FC1':
        dtype = np.dtype('>f4' if msg.is_bigendian else '<f4')
        scale = 1.0
    elif msg.encoding == '16UC1':
        dtype = np.dtype('>u2' if msg.is_bigendian else '<u2')
        scale = 1e-3
    else:
        raise ImageFormatError(f'depth image encoding {msg.encoding!r} not supported '
                               f'(use {", ".join(DEPTH_ENCODINGS)})')
    rows = _rows(msg, dtype.itemsize, 1)
    values = np.ascontiguousarray(rows).view(dtype).astype(np.float32) * np.float32(scale)
    with np.errstate(invalid='ignore'):
        values[~(np.isfinite(values) & (values > 0))] = np.nan
    return values


def _band_index(names, wavelengths, short, long, nominal_nm):
    lowered = [str(n).strip().lower() for n in names]
    for key in (short, long):
        if key in lowered:
            return lowered.index(key)
    if len(wavelengths):
        distance = np.abs(np.asarray(wavelengths, dtype=np.float64) - nominal_nm)
        best = int(np.argmin(distance))
        if distance[best] <= BAND_TOLERANCE_NM:
            return best
    return None


def cube_to_rgb(msg):
    """``evspec_msgs/MultispectralCube`` → (H, W, 3) uint8 from its R, G, B bands."""
    h, w = int(msg.height), int(msg.width)
    if h == 0 or w == 0:
        raise ImageFormatError(f'empty cube ({w}x{h})')
    names, wavelengths = list(msg.band_names), list(msg.wavelengths_nm)
    bands = max(len(names), len(wavelengths))
    values = np.asarray(msg.reflectance, dtype=np.float32)
    if bands == 0 or values.size != bands * h * w:
        raise ImageFormatError(f'cube has {values.size} values, {bands} bands of {w}x{h} '
                               f'need {bands * h * w}')
    planes = values.reshape(bands, h, w)
    picked = []
    for short, long, nominal in RGB_BANDS:
        index = _band_index(names, wavelengths, short, long, nominal)
        if index is None:
            raise ImageFormatError(f'cube has no {long} band (bands {names}, wavelengths '
                                   f'{wavelengths} nm)')
        picked.append(planes[index])
    return encode_rgb8(np.stack(picked, axis=2))


def _fill(msg, array_2d, header, encoding, channels):
    a = np.ascontiguousarray(array_2d, dtype=np.uint8)
    msg.header = header
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(a.shape[1]) * channels
    data = array.array('B')
    data.frombytes(a.data)
    msg.data = data
    return msg


def labels_to_image(labels, header):
    """(H, W) uint8 labels → ``sensor_msgs/Image`` mono8 with ``header``."""
    from sensor_msgs.msg import Image
    return _fill(Image(), labels, header, 'mono8', 1)


def rgb_to_image(rgb, header):
    """(H, W, 3) uint8 → ``sensor_msgs/Image`` rgb8 with ``header``."""
    from sensor_msgs.msg import Image
    return _fill(Image(), rgb, header, 'rgb8', 3)
