"""MultispectralCube / Image messages ⇄ numpy, nothing else (the message-aware code).

Float and byte arrays go through ``array.array`` (one memcpy) when filling a message and
``np.frombuffer`` (no copy) when reading one (DESIGN §7).
"""

import array

import numpy as np

from evspec_spectral.core.cube import SpectralCube


def cube_msg(cube, stamp, frame_id):
    """Build an ``evspec_msgs/MultispectralCube`` from a :class:`SpectralCube`."""
    from evspec_msgs.msg import MultispectralCube
    msg = MultispectralCube(height=cube.height, width=cube.width,
                            band_names=list(cube.band_names),
                            wavelengths_nm=[float(w) for w in cube.wavelengths_nm],
                            bandwidths_nm=[float(b) for b in cube.bandwidths_nm],
                            method=int(cube.method), sweep_bias=cube.sweep_bias,
                            capture_duration_s=float(cube.capture_duration_s),
                            reference=cube.reference)
    values = array.array('f')
    values.frombytes(np.ascontiguousarray(cube.reflectance, dtype='<f4').tobytes())
    msg.reflectance = values
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def cube_from_msg(msg):
    """Return a :class:`SpectralCube` viewing a received MultispectralCube's values.

    Raises ValueError when the value count is not bands × height × width.
    """
    bands = len(msg.band_names)
    values = np.frombuffer(msg.reflectance, dtype=np.float32) if len(msg.reflectance) else \
        np.zeros(0, np.float32)
    if values.size != bands * msg.height * msg.width:
        raise ValueError(f'cube holds {values.size} values, expected {bands} x {msg.height} x '
                         f'{msg.width}')
    return SpectralCube(reflectance=values.reshape(bands, msg.height, msg.width),
                        band_names=tuple(msg.band_names),
                        wavelengths_nm=tuple(float(w) for w in msg.wavelengths_nm),
                        bandwidths_nm=tuple(float(b) for b in msg.bandwidths_nm),
                        method=int(msg.method), sweep_bias=str(msg.sweep_bias),
                        capture_duration_s=float(msg.capture_duration_s),
                        reference=str(msg.reference))


def rgb_image_msg(rgb, stamp, frame_id):
    """Build a ``sensor_msgs/Image`` rgb8 from an (H, W, 3) uint8 array."""
    from sensor_msgs.msg import Image
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width = rgb.shape[:2]
    msg = Image(height=height, width=width, encoding='rgb8', is_bigendian=0, step=3 * width)
    data = array.array('B')
    data.frombytes(rgb.tobytes())
    msg.data = data
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def rgb_from_image(msg):
    """(H, W, 3) uint8 view of an rgb8 / bgr8 Image (honours ``step``; bgr8 is reordered)."""
    if msg.encoding not in ('rgb8', 'bgr8'):
        raise ValueError(f'expected an rgb8 or bgr8 image, got {msg.encoding!r}')
    raw = np.frombuffer(msg.data, dtype=np.uint8)
    if raw.size < msg.step * msg.height or msg.step < 3 * msg.width:
        raise ValueError(f'image data ({raw.size} bytes, step {msg.step}) too small for '
                         f'{msg.width}x{msg.height} rgb')
    rgb = raw[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :3 * msg.width]
    rgb = rgb.reshape(msg.height, msg.width, 3)
    return rgb[..., ::-1] if msg.encoding == 'bgr8' else rgb
