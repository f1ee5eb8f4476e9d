"""Per-segment input patches of the classifier.

Every segment gets one fixed-size square patch centred on its *medoid* (the segment pixel
nearest the segment's centroid, so the centre lies on the segment even when the segment is
curved, e.g. along a branch). The patch holds the per-pixel input planes of the modality
(:func:`input_planes`) plus one plane marking the pixels of the segment itself (1 inside,
0 outside), so the network knows which part of the context it is asked about.

Input planes (all float32, working resolution, zero outside the image):

- colour (``rgb``, ``rgbd``): ``r, g, b`` gamma-encoded in [0, 1] and the chromaticity
  ``r / (r + g + b)``, ``g / (r + g + b)`` (1/3 each where the pixel is black; the blue
  share is their complement), which does not depend on the shading (cosθ / d²);
- depth (``depth``, ``rgbd``): validity (1 = depth, 0 = NaN), depth relative to the mean
  valid depth of the segment, ``clip((d − d_seg) · 10 m⁻¹, −1, 1)`` (0 where invalid), and
  ``clip(d / 3 m, 0, 1.5)`` (0 where invalid);
- the segment mask (added by :func:`extract_patches`).

No rclpy, no message packages.
"""

import numpy as np

__all__ = ['MODALITIES', 'PATCH_SIZE', 'plane_count', 'segment_medoids', 'segment_mean',
           'input_planes', 'extract_patches', 'segment_majority_labels']

MODALITIES = ('depth', 'rgb', 'rgbd')
"""Classifier input modalities; ``rgbd`` is the paper's full model."""

PATCH_SIZE = 18
"""Default patch side S [pixels of the working resolution] (the CNN's first, unpadded
convolution makes it 16)."""

RELATIVE_DEPTH_GAIN = 10.0  # [1/m]: 10 cm in front of / behind the segment = ±1
DEPTH_SCALE_M = 3.0         # [m]: absolute depth plane = d / 3 m


def plane_count(modality):
    """Return the number of patch planes of ``modality`` (including the segment mask)."""
    if modality not in MODALITIES:
        raise ValueError(f'unknown modality {modality!r} (known: {", ".join(MODALITIES)})')
    return {'depth': 3, 'rgb': 5, 'rgbd': 8}[modality] + 1


def segment_medoids(segments):
    """Return the medoid of every segment: ``(rows, cols, sizes)``, int64 arrays (n,).

    ``segments``: (h, w) int ids 0..n−1. The medoid is the segment pixel nearest the
    segment's centroid (ties: the first in row-major order).
    """
    seg = np.ascontiguousarray(segments).ravel()
    n = int(seg.max()) + 1 if seg.size else 0
    h, w = segments.shape
    rows, cols = np.divmod(np.arange(seg.size), w)
    sizes = np.bincount(seg, minlength=n)
    cy = np.bincount(seg, rows, minlength=n) / np.maximum(sizes, 1)
    cx = np.bincount(seg, cols, minlength=n) / np.maximum(sizes, 1)
    dist = (rows - cy[seg]) ** 2 + (cols - cx[seg]) ** 2
    # group pixels by segment (stable: row-major inside a group; a radix sort for < 2^16
    # segments), then the first pixel at the group's minimum distance
    key = seg.astype(np.uint16) if n <= 65536 else seg
    order = np.argsort(key, kind='stable')
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    d_sorted = dist[order]
    is_min = d_sorted == np.repeat(np.minimum.reduceat(d_sorted, starts), sizes)
    hits = np.flatnonzero(is_min)
    first = hits[np.concatenate([[True], seg[order[hits[1:]]] != seg[order[hits[:-1]]]])]
    best = order[first]
    return rows[best], cols[best], sizes.astype(np.int64)


def segment_mean(segments, values, valid=None):
    """Mean of ``values`` over every segment (only where ``valid``): (n,) float64, 0 if none."""
    seg = segments.ravel()
    n = int(seg.max()) + 1
    v = values.ravel().astype(np.float64)
    m = np.ones(seg.size, bool) if valid is None else valid.ravel()
    count = np.bincount(seg[m], minlength=n)
    total = np.bincount(seg[m], v[m], minlength=n)
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def input_planes(modality, segments, rgb_small=None, depth_small=None):
    """Per-pixel input planes of ``modality`` (module docstring): (h, w, k) float32.

    ``rgb_small``: (h, w, 3) float32 in [0, 1], required for ``rgb`` / ``rgbd``;
    ``depth_small``: (h, w) float32 [m], NaN = none, required for ``depth`` / ``rgbd``.
    """
    plane_count(modality)
    planes = []
    if modality in ('rgb', 'rgbd'):
        if rgb_small is None:
            raise ValueError(f'modality {modality!r} needs a colour image')
        total = rgb_small.sum(axis=2, keepdims=True)
        chroma = np.where(total > 1e-6, rgb_small[..., :2] / np.maximum(total, 1e-6),
                          np.float32(1.0 / 3.0))
        planes += [rgb_small, chroma.astype(np.float32)]
    if modality in ('depth', 'rgbd'):
        if depth_small is None:
            raise ValueError(f'modality {modality!r} needs a depth image')
        valid = np.isfinite(depth_small)
        d = np.where(valid, depth_small, 0.0).astype(np.float32)
        d_seg = segment_mean(segments, d, valid).astype(np.float32)[segments]
        rel = np.where(valid, np.clip((d - d_seg) * RELATIVE_DEPTH_GAIN, -1.0, 1.0), 0.0)
        absolute = np.where(valid, np.clip(d / DEPTH_SCALE_M, 0.0, 1.5), 0.0)
        planes.append(np.stack([valid.astype(np.float32), rel.astype(np.float32),
                                absolute.astype(np.float32)], axis=2))
    return np.ascontiguousarray(np.concatenate(planes, axis=2), dtype=np.float32)


def extract_patches(planes, segments, size=PATCH_SIZE, centres=None):
    """Cut one (size, size, k + 1) patch per segment around its medoid.

    ``planes``: (h, w, k) float32 from :func:`input_planes`; ``segments``: (h, w) int ids
    0..n−1; ``centres``: optional ``(rows, cols)`` (default: :func:`segment_medoids`).
    Returns (n, size, size, k + 1) float32, channels last; the last channel is the segment
    mask; zero padding outside the image. A patch's pixel (i, j) is image pixel
    ``(row − size // 2 + i, col − size // 2 + j)``.
    """
    size = int(size)
    if size < 1:
        raise ValueError(f'patch size must be >= 1, got {size}')
    h, w, k = planes.shape
    if segments.shape != (h, w):
        raise ValueError(f'segments {segments.shape} and planes {planes.shape[:2]} differ')
    if centres is None:
        rows, cols, _ = segment_medoids(segments)
    else:
        rows, cols = (np.asarray(c, dtype=np.int64) for c in centres)
    half = size // 2
    pad = half + 1
    padded = np.zeros((h + 2 * pad, w + 2 * pad, k + 1), np.float32)
    padded[pad:pad + h, pad:pad + w, :k] = planes
    seg_padded = np.full((h + 2 * pad, w + 2 * pad), -1, np.int64)
    seg_padded[pad:pad + h, pad:pad + w] = segments
    offsets = np.arange(size) - half + pad
    r = rows[:, None, None] + offsets[None, :, None]
    c = cols[:, None, None] + offsets[None, None, :]
    patches = padded[r, c]                                   # (n, size, size, k + 1)
    ids = np.arange(rows.size)[:, None, None]
    patches[..., k] = (seg_padded[r, c] == ids).astype(np.float32)
    return patches


def segment_majority_labels(segments_full, labels, classes=3):
    """Majority ground-truth label and pixel count per segment.

    ``segments_full``: (H, W) int ids 0..n−1 at label resolution; ``labels``: (H, W) uint8.
    Returns ``(majority (n,) uint8, purity (n,) float64, counts (n,) int64)``; purity is the
    majority's share of the segment.
    """
    seg = segments_full.ravel().astype(np.int64)
    n = int(seg.max()) + 1
    table = np.bincount(seg * classes + labels.ravel().astype(np.int64),
                        minlength=n * classes).reshape(n, classes)
    counts = table.sum(axis=1)
    majority = table.argmax(axis=1)
    purity = table[np.arange(n), majority] / np.maximum(counts, 1)
    return majority.astype(np.uint8), purity, counts.astype(np.int64)
