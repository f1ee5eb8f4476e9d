"""Scores of a label map against ground truth: confusion matrix, IoU per class and means.

Two means are reported, because the paper does not say what its "mean" averages:

- ``mean`` = (leaf + branch) / 2, background excluded. This is the paper's: its RGB row
  (0.681 + 0.200) / 2 = 0.441 and RGBD row (0.706 + 0.288) / 2 = 0.497 match exactly (a
  three-class mean would match both only if the background IoU happened to equal them to
  three decimals); its depth row (0.534 + 0.045) / 2 = 0.290 ≠ 0.365 does not fit either
  reading without a background IoU of 0.516, so that row is taken as inconsistent.
- ``mean_with_background`` = (background + leaf + branch) / 3, the usual mIoU.

No rclpy, no message packages.
"""

import numpy as np

__all__ = ['confusion_matrix', 'iou_from_confusion', 'iou_scores']

CLASS_NAMES = ('background', 'leaf', 'branch')


def confusion_matrix(predicted, truth, classes=3):
    """(classes, classes) int64 counts; row = truth, column = prediction."""
    p = np.asarray(predicted).ravel().astype(np.int64)
    t = np.asarray(truth).ravel().astype(np.int64)
    if p.shape != t.shape:
        raise ValueError(f'prediction has {p.size} pixels, truth {t.size}')
    return np.bincount(t * classes + p, minlength=classes * classes).reshape(classes, classes)


def iou_from_confusion(matrix):
    """Return IoU per class from a confusion matrix: dict + both means (module docstring)."""
    m = np.asarray(matrix, dtype=np.float64)
    tp = np.diag(m)
    union = m.sum(axis=0) + m.sum(axis=1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    out = {name: float(v) for name, v in zip(CLASS_NAMES, iou)}
    out['mean'] = float(np.nanmean(iou[1:]))
    out['mean_with_background'] = float(np.nanmean(iou))
    return out


def iou_scores(predicted, truth):
    """Score one label map: IoU per class and means (see :func:`iou_from_confusion`)."""
    return iou_from_confusion(confusion_matrix(predicted, truth))
