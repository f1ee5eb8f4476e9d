"""RGB-D → per-pixel material labels: graph segmentation, then the CNN per segment.

:class:`SegmentClassifier` runs the whole chain of the paper on one frame:

1. :func:`graph_segmentation.segment_rgbd` over-segments the (downsampled) RGB-D image;
2. :func:`patches.input_planes` computes the per-pixel input planes and
   :func:`patches.segment_medoids` the patch centre of every segment;
3. the numpy :class:`cnn.ShallowCNN` labels every segment's patch (background / leaf /
   branch) — :func:`cnn.forward_shared`, equal to cutting the patches with
   :func:`patches.extract_patches` and running :func:`cnn.forward`, only faster;
4. every pixel takes its segment's label, back at the input resolution.

The modality (depth / rgb / rgbd) is the model's; a model needs only its own inputs.
Labels: uint8 0 background, 1 leaf, 2 branch (:data:`LABEL_NAMES`).

No rclpy, no message packages, no PyTorch.
"""

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evspec_segmentation.core import cnn
from evspec_segmentation.core import graph_segmentation as gs
from evspec_segmentation.core import patches as pt

__all__ = ['LABEL_NAMES', 'OVERLAY_COLOURS', 'SegmentClassifier', 'SegmentationResult',
           'shipped_model_path', 'load_shipped_model', 'label_overlay', 'class_fractions',
           'upsample_labels', 'segment_for', 'patches_for']

LABEL_NAMES = ('background', 'leaf', 'branch')
OVERLAY_COLOURS = np.array([[0, 0, 0], [40, 220, 40], [200, 90, 20]], np.uint8)
"""Overlay colour per label (rgb8): background keeps the image, leaf green, branch brown."""

MODELS_DIR = Path(__file__).resolve().parents[1] / 'models'


def shipped_model_path(modality='rgbd'):
    """Path of the shipped classifier of ``modality`` (``models/<modality>.npz``)."""
    pt.plane_count(modality)
    return MODELS_DIR / f'{modality}.npz'


def load_shipped_model(modality='rgbd'):
    """Load the shipped classifier of ``modality`` (:class:`cnn.ModelError` if broken)."""
    return cnn.load_model(shipped_model_path(modality))


def upsample_labels(small, shape, factor):
    """Nearest upsampling: ``full[y, x] = small[y // factor, x // factor]`` → (H, W)."""
    rows = np.minimum(np.arange(shape[0]) // factor, small.shape[0] - 1)
    cols = np.minimum(np.arange(shape[1]) // factor, small.shape[1] - 1)
    return small[rows[:, None], cols[None, :]]


def class_fractions(labels):
    """Fraction of pixels per class: dict background / leaf / branch (0 for an empty map)."""
    counts = np.bincount(np.asarray(labels).ravel(), minlength=3)[:3]
    total = max(int(np.asarray(labels).size), 1)
    return {name: float(c) / total for name, c in zip(LABEL_NAMES, counts)}


def label_overlay(rgb, labels, alpha=0.5):
    """Blend the label colours over an image: (H, W, 3) uint8.

    ``rgb``: (H, W, 3) uint8 or None (then a black image); background pixels keep the
    image, leaf / branch pixels mix ``alpha`` of their colour in.
    """
    labels = np.asarray(labels)
    base = np.zeros(labels.shape + (3,), np.uint8) if rgb is None else np.asarray(rgb)
    colour = OVERLAY_COLOURS[np.minimum(labels, 2)]
    mixed = (1.0 - alpha) * base.astype(np.float32) + alpha * colour.astype(np.float32)
    out = np.where((labels > 0)[..., None], np.round(mixed), base.astype(np.float32))
    return out.astype(np.uint8)


def segment_for(modality, rgb, depth, params):
    """Graph segmentation with the inputs ``modality`` uses → (segments, rgb_s, depth_s)."""
    return gs.segment_rgbd(rgb if modality in ('rgb', 'rgbd') else None,
                           depth if modality in ('depth', 'rgbd') else None, params)


def patches_for(modality, segments, rgb_small, depth_small, patch_size):
    """Patches (n, P, P, C) float32 of every segment for a ``modality`` classifier."""
    planes = pt.input_planes(modality, segments, rgb_small, depth_small)
    return pt.extract_patches(planes, segments, patch_size)


@dataclass
class SegmentationResult:
    """One frame's result.

    ``labels``: (H, W) uint8; ``segments``: (h, w) int32 ids at the working resolution;
    ``segment_labels``: (n,) uint8; ``probabilities``: (n, 3) float32; ``timings_ms``:
    dict of stage times [ms].
    """

    labels: np.ndarray
    segments: np.ndarray
    segment_labels: np.ndarray
    probabilities: np.ndarray
    timings_ms: dict


class SegmentClassifier:
    """The full per-frame chain (module docstring) for one :class:`cnn.ShallowCNN`.

    ``model``: a loaded model or a path; ``depth_weight``: override of the model's
    segmentation depth weight [1/m] (None = the model's).
    """

    def __init__(self, model, depth_weight=None):
        self.model = model if isinstance(model, cnn.ShallowCNN) else cnn.load_model(model)
        params = dict(self.model.meta.get('segmentation', {}))
        self.params = gs.SegmentationParams(**params)
        if depth_weight is not None:
            self.params = replace(self.params, depth_weight=float(depth_weight))

    @property
    def modality(self):
        return self.model.modality

    @property
    def needs_rgb(self):
        return self.modality in ('rgb', 'rgbd')

    @property
    def needs_depth(self):
        return self.modality in ('depth', 'rgbd')

    def segment(self, rgb, depth):
        """Graph segmentation with this model's inputs: (segments, rgb_small, depth_small)."""
        return segment_for(self.modality, rgb, depth, self.params)

    def patches(self, segments, rgb_small, depth_small):
        """Cut one explicit (S, S, C) float32 patch per segment → (n, S, S, C) (for checks)."""
        return patches_for(self.modality, segments, rgb_small, depth_small,
                           self.model.patch_size)

    def predict(self, rgb=None, depth=None):
        """Label one frame → :class:`SegmentationResult`.

        ``rgb``: (H, W, 3) uint8, ``depth``: (H, W) float32 [m] (NaN = none); the inputs
        the model's modality needs are required (:class:`gs.SegmentationInputError`
        otherwise, also for a size mismatch or an empty image).
        """
        if self.needs_rgb and rgb is None:
            raise gs.SegmentationInputError(f'the {self.modality} model needs a colour image')
        if self.needs_depth and depth is None:
            raise gs.SegmentationInputError(f'the {self.modality} model needs a depth image')
        rgb, depth, shape = gs.check_inputs(rgb, depth)
        t0 = time.perf_counter()
        segments, rgb_small, depth_small = self.segment(rgb, depth)
        t1 = time.perf_counter()
        planes = pt.input_planes(self.modality, segments, rgb_small, depth_small)
        rows, cols, _ = pt.segment_medoids(segments)
        t2 = time.perf_counter()
        probabilities = self.model.segment_probabilities(planes, segments, rows, cols)
        segment_labels = probabilities.argmax(axis=1).astype(np.uint8)
        t3 = time.perf_counter()
        labels = upsample_labels(segment_labels[segments], shape, self.params.downsample)
        t4 = time.perf_counter()
        timings = {'segmentation': 1e3 * (t1 - t0), 'planes': 1e3 * (t2 - t1),
                   'cnn': 1e3 * (t3 - t2), 'labels': 1e3 * (t4 - t3),
                   'total': 1e3 * (t4 - t0), 'segments': int(segment_labels.size)}
        return SegmentationResult(labels=np.ascontiguousarray(labels, np.uint8),
                                  segments=segments, segment_labels=segment_labels,
                                  probabilities=probabilities, timings_ms=timings)
