"""Graph-based over-segmentation of an RGB-D image (Felzenszwalb & Huttenlocher 2004).

The first stage of the paper's classifier: the RGB-D vector of every pixel is cut into
small, homogeneous segments by the minimum-spanning-tree graph segmentation of
Felzenszwalb & Huttenlocher (scikit-image's implementation, ``skimage.segmentation
.felzenszwalb``: edges between 8-neighbours weighted by the Euclidean distance of the
feature vectors, merged while the edge is lighter than the internal variation of both
components plus ``scale / size``), then each segment is classified as a whole.

Feature vector per pixel: the gamma-encoded colour ``rgb / 255`` (three values in [0, 1])
and ``depth_weight · depth`` [dimensionless; depth_weight in 1/m], so one metre of depth
weighs like ``depth_weight`` full colour swings. Pixels without depth (NaN) take
``fill_depth_m``; a missing modality is simply left out of the vector.

The segmentation runs on a ``downsample``-times smaller image (area averaging for colour,
nearest sample for depth, so no depth is invented across edges). At VGA on one (shared)
core: full size ≈ 300–600 ms, half size (``downsample=2``) ≈ 55–60 ms, a third (the
default, 214 × 160) ≈ 22–35 ms. The default parameters are those of the shipped models.

No rclpy, no message packages.
"""

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ['SegmentationParams', 'SegmentationInputError', 'check_inputs', 'downsample_inputs',
           'rgbd_feature_image', 'felzenszwalb_segments', 'segment_rgbd']


class SegmentationInputError(ValueError):
    """An RGB or depth image that cannot be segmented (shape, dtype, size mismatch)."""


@dataclass(frozen=True)
class SegmentationParams:
    """Parameters of the graph segmentation.

    ``scale``: Felzenszwalb's k (larger = larger segments) [feature units × pixels];
    ``sigma``: Gaussian pre-smoothing [pixels of the downsampled image]; ``min_size``:
    smallest segment [pixels of the downsampled image]; ``depth_weight``: weight of depth
    against colour [1/m]; ``fill_depth_m``: depth given to pixels without depth [m];
    ``downsample``: integer factor of the working resolution (1 = full size).
    """

    scale: float = 50.0
    sigma: float = 0.0
    min_size: int = 5
    depth_weight: float = 2.0
    fill_depth_m: float = 3.0
    downsample: int = 3

    def __post_init__(self):
        checks = (('scale', self.scale > 0), ('sigma', self.sigma >= 0),
                  ('min_size', int(self.min_size) >= 1),
                  ('depth_weight', self.depth_weight >= 0),
                  ('fill_depth_m', np.isfinite(self.fill_depth_m)),
                  ('downsample', int(self.downsample) >= 1 and
                   int(self.downsample) == self.downsample))
        for name, ok in checks:
            if not ok:
                raise ValueError(f'segmentation parameter {name} has an invalid value '
                                 f'{getattr(self, name)!r}')


def check_inputs(rgb, depth):
    """Validate an (RGB, depth) pair; return ``(rgb, depth, (H, W))``.

    ``rgb``: (H, W, 3) uint8 or None (no colour); ``depth``: (H, W) float32 [m] with NaN
    = no depth, or None (no depth). At least one must be given; both must have the same
    size; an empty image is refused. Raises :class:`SegmentationInputError`.
    """
    if rgb is None and depth is None:
        raise SegmentationInputError('neither a colour nor a depth image was given')
    shape = None
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise SegmentationInputError(f'colour image must be (H, W, 3) uint8, got '
                                         f'{rgb.shape} {rgb.dtype}')
        shape = rgb.shape[:2]
    if depth is not None:
        depth = np.asarray(depth)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise SegmentationInputError(f'depth image must be (H, W) float, got '
                                         f'{depth.shape} {depth.dtype}')
        depth = depth.astype(np.float32, copy=False)
        if shape is not None and depth.shape != shape:
            raise SegmentationInputError(f'colour image is {shape[1]}x{shape[0]} but depth '
                                         f'image is {depth.shape[1]}x{depth.shape[0]} '
                                         '(width x height)')
        shape = depth.shape
    if shape[0] == 0 or shape[1] == 0:
        raise SegmentationInputError(f'empty image ({shape[1]}x{shape[0]})')
    return rgb, depth, tuple(shape)


def downsample_inputs(rgb, depth, factor):
    """Shrink colour (area average) and depth (nearest sample, NaN kept) by ``factor``.

    Returns ``(rgb_small, depth_small)``: (h, w, 3) float32 in [0, 1] and (h, w) float32
    [m], with ``h = ceil(H / factor)``; None stays None.
    """
    factor = int(factor)
    rgb_small = depth_small = None
    if rgb is not None:
        colour = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
        if factor > 1:
            h, w = -(-rgb.shape[0] // factor), -(-rgb.shape[1] // factor)
            colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_AREA)
        rgb_small = colour
    if depth is not None:
        depth_small = np.ascontiguousarray(depth[::factor, ::factor], dtype=np.float32)
    return rgb_small, depth_small


def rgbd_feature_image(rgb_small, depth_small, depth_weight, fill_depth_m):
    """Stack the per-pixel feature vector of the segmentation.

    ``rgb_small``: (h, w, 3) float32 [0, 1] or None; ``depth_small``: (h, w) float32 [m]
    (NaN = none) or None. Returns (h, w, k) float32 with k = 3 (colour), 1 (depth) or 4.
    """
    planes = []
    if rgb_small is not None:
        planes.append(rgb_small)
    if depth_small is not None:
        d = np.where(np.isfinite(depth_small), depth_small, np.float32(fill_depth_m))
        planes.append((np.float32(depth_weight) * d)[..., None])
    return np.ascontiguousarray(np.concatenate(planes, axis=2), dtype=np.float32)


def felzenszwalb_segments(features, scale, sigma, min_size):
    """Felzenszwalb–Huttenlocher segmentation of an (h, w, k) float feature image.

    Thin wrapper of ``skimage.segmentation.felzenszwalb`` (Euclidean distance over the k
    channels). Returns (h, w) int32 segment ids, consecutive from 0.
    """
    from skimage.segmentation import felzenszwalb
    features = np.asarray(features, dtype=np.float64 if features.dtype == np.float64
                          else np.float32)
    if features.ndim == 2:
        features = features[..., None]
    with warnings.catch_warnings():
        # skimage warns that a 4-channel image is "not RGB(A)": intended here
        warnings.simplefilter('ignore', RuntimeWarning)
        segments = felzenszwalb(features, scale=float(scale), sigma=float(sigma),
                                min_size=int(min_size), channel_axis=-1)
    segments = segments.astype(np.int32, copy=False)
    if segments.size and np.any(np.bincount(segments.ravel()) == 0):   # skimage relabels
        _, consecutive = np.unique(segments, return_inverse=True)      # already; be sure
        segments = consecutive.reshape(segments.shape).astype(np.int32)
    return segments


def segment_rgbd(rgb, depth, params=SegmentationParams()):
    """Over-segment an RGB-D pair at the working resolution.

    ``rgb``: (H, W, 3) uint8 or None; ``depth``: (H, W) float32 [m], NaN = none, or None.
    Returns ``(segments, rgb_small, depth_small)``: (h, w) int32 ids and the downsampled
    inputs (see :func:`downsample_inputs`).
    """
    rgb, depth, _ = check_inputs(rgb, depth)
    rgb_small, depth_small = downsample_inputs(rgb, depth, params.downsample)
    features = rgbd_feature_image(rgb_small, depth_small, params.depth_weight,
                                  params.fill_depth_m)
    segments = felzenszwalb_segments(features, params.scale, params.sigma, params.min_size)
    return segments, rgb_small, depth_small
