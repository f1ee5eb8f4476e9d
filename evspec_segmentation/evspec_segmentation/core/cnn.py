"""The shallow VGG-like segment classifier, forward pass in plain numpy.

Architecture (the paper's "two convolutional + three fully connected layers"), for input
patches of S × S pixels with C planes, channels last (S = P + 2, P a multiple of 4):

    conv 3×3, C → c1, no padding (S → P), ReLU, max-pool 2×2
    conv 3×3, c1 → c2, padding 1, ReLU, max-pool 2×2
    flatten (c2, P/4, P/4) in PyTorch's (channel, row, column) order
    fc → f1, ReLU;  fc → f2, ReLU;  fc → 3 logits (background, leaf, branch)

Weights use PyTorch's layouts (conv ``(out, in, 3, 3)``, cross-correlation; linear
``(out, in)``), so a ``torch.nn.Module`` state dict exports to the ``.npz`` unchanged
(:func:`save_model`) and the numpy forward reproduces ``torch`` to float32 rounding (a test
checks it). Convolutions are im2col + one matrix product per layer, in batches.

Two equal forward passes:

- :func:`forward` takes explicit patches (N, S, S, C) — the reference, used in training;
- :func:`forward_shared` takes the whole image's planes and the segment map. Because the
  first convolution has no padding, its response to the image planes is the same in every
  patch that contains a pixel; it is computed once for the image and gathered per patch,
  and only the segment-mask plane (different in every patch) is convolved per patch.
  Identical results (a test checks it) at a fraction of the cost.

Model file (``.npz``): arrays ``conv1.weight, conv1.bias, conv2.weight, conv2.bias,
fc1.weight, fc1.bias, fc2.weight, fc2.bias, fc3.weight, fc3.bias`` (float32) and a JSON
string ``meta`` (``format``, ``modality``, ``patch_size`` = S, ``planes`` = C, the
segmentation parameters used in training, training figures). :func:`load_model` checks
all of it and raises :class:`ModelError` naming the file.

No rclpy, no message packages, no PyTorch.
"""

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ['ModelError', 'ShallowCNN', 'LAYERS', 'MODEL_FORMAT', 'conv3x3_same',
           'conv3x3_valid', 'max_pool2', 'forward', 'forward_shared', 'softmax', 'load_model',
           'save_model', 'random_weights', 'flush_tiny']

LAYERS = ('conv1', 'conv2', 'fc1', 'fc2', 'fc3')
MODEL_FORMAT = 'evspec_segmentation.shallow_cnn.v2'
CLASSES = 3


class ModelError(ValueError):
    """A classifier weight file that is missing, unreadable or inconsistent (names the file)."""


def conv3x3_valid(x, weight, bias=None):
    """3×3 cross-correlation without padding (PyTorch ``Conv2d(k=3, padding=0)``).

    ``x``: (N, H, W, C) float32 channels last; ``weight``: (O, C, 3, 3); ``bias``: (O,) or
    None. Returns (N, H − 2, W − 2, O) float32. im2col over the 9 taps, one matrix product.
    """
    n, h, w, c = x.shape
    h, w = h - 2, w - 2
    o = weight.shape[0]
    columns = np.empty((n, h, w, 9, c), np.float32)
    for dy in range(3):
        for dx in range(3):
            columns[:, :, :, 3 * dy + dx] = x[:, dy:dy + h, dx:dx + w]
    kernel = np.ascontiguousarray(weight.transpose(2, 3, 1, 0).reshape(9 * c, o),
                                  dtype=np.float32)
    out = columns.reshape(n * h * w, 9 * c) @ kernel
    if bias is not None:
        out += bias
    return out.reshape(n, h, w, o)


def conv3x3_same(x, weight, bias=None):
    """3×3 cross-correlation with zero padding 1 (PyTorch ``Conv2d(k=3, padding=1)``).

    ``x``: (N, H, W, C) float32 channels last → (N, H, W, O) float32.
    """
    n, h, w, c = x.shape
    padded = np.zeros((n, h + 2, w + 2, c), np.float32)
    padded[:, 1:-1, 1:-1] = x
    return conv3x3_valid(padded, weight, bias)


def max_pool2(x):
    """2×2 max-pool with stride 2 of (N, H, W, C), H and W even → (N, H/2, W/2, C)."""
    return np.maximum(np.maximum(x[:, 0::2, 0::2], x[:, 0::2, 1::2]),
                      np.maximum(x[:, 1::2, 0::2], x[:, 1::2, 1::2]))


def softmax(logits):
    """Row-wise softmax of (N, K) logits → probabilities (N, K) float32."""
    z = logits - logits.max(axis=1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=1, keepdims=True)).astype(np.float32)


def _head(weights, conv1_out):
    """Layers after conv1's linear part: bias, ReLU, pool, conv2, ReLU, pool, 3 fc → logits."""
    x = max_pool2(np.maximum(conv1_out + weights['conv1.bias'], 0.0))
    x = max_pool2(np.maximum(conv3x3_same(x, weights['conv2.weight'],
                                          weights['conv2.bias']), 0.0))
    x = x.transpose(0, 3, 1, 2).reshape(x.shape[0], -1)       # torch flatten order
    x = np.maximum(x @ weights['fc1.weight'].T + weights['fc1.bias'], 0.0)
    x = np.maximum(x @ weights['fc2.weight'].T + weights['fc2.bias'], 0.0)
    return x @ weights['fc3.weight'].T + weights['fc3.bias']


def forward(weights, patches, batch=512):
    """Logits (N, 3) float32 of explicit (N, S, S, C) float32 patches under ``weights``."""
    patches = np.asarray(patches, dtype=np.float32)
    out = np.empty((patches.shape[0], weights['fc3.weight'].shape[0]), np.float32)
    for start in range(0, patches.shape[0], batch):
        x = conv3x3_valid(patches[start:start + batch], weights['conv1.weight'])
        out[start:start + batch] = _head(weights, x)
    return out


def forward_shared(weights, planes, segments, rows, cols, size, batch=512):
    """Logits (N, 3) of the patches :func:`patches.extract_patches` would cut — fast.

    ``planes``: (h, w, C − 1) float32 image planes (the segment mask is the C-th patch
    plane); ``segments``: (h, w) int ids; ``rows``, ``cols``: (N,) patch centres, patch N
    being segment N's; ``size``: S. Equal to ``forward(weights, extract_patches(planes,
    segments, S, (rows, cols)))`` up to float32 rounding.
    """
    h, w, k = planes.shape
    w1 = np.asarray(weights['conv1.weight'], np.float32)
    half, inner = size // 2, size - 2
    pad = half + 1
    canvas = np.zeros((h + 2 * pad, w + 2 * pad, k), np.float32)
    canvas[pad:pad + h, pad:pad + w] = planes
    # conv1 of the image planes (mask weights left out), valid over the padded canvas:
    # response[y, x] = sum over taps of canvas[y + dy, x + dx]
    response = conv3x3_valid(canvas[None], w1[:, :k])[0]
    seg_canvas = np.full((h + 2 * pad, w + 2 * pad), -1, np.int64)
    seg_canvas[pad:pad + h, pad:pad + w] = segments
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    offsets = np.arange(size) - half + pad                    # canvas index of patch pixel
    out = np.empty((rows.size, weights['fc3.weight'].shape[0]), np.float32)
    mask_kernel = w1[:, k:k + 1]
    for start in range(0, rows.size, batch):
        r0, c0 = rows[start:start + batch], cols[start:start + batch]
        ids = np.arange(start, start + r0.size)[:, None, None]
        r = r0[:, None, None] + offsets[None, :, None]
        c = c0[:, None, None] + offsets[None, None, :]
        mask = (seg_canvas[r, c] == ids).astype(np.float32)[..., None]
        # conv1 output pixel (i, j) of a patch = response at the patch's pixel (i, j)
        x = response[r[:, :inner, :1], c[:, :1, :inner]] + conv3x3_valid(mask, mask_kernel)
        out[start:start + batch] = _head(weights, x)
    return out


def _expected_shapes(planes, patch_size, c1, c2, f1, f2):
    flat = c2 * ((patch_size - 2) // 4) ** 2
    return {'conv1.weight': (c1, planes, 3, 3), 'conv1.bias': (c1,),
            'conv2.weight': (c2, c1, 3, 3), 'conv2.bias': (c2,),
            'fc1.weight': (f1, flat), 'fc1.bias': (f1,),
            'fc2.weight': (f2, f1), 'fc2.bias': (f2,),
            'fc3.weight': (CLASSES, f2), 'fc3.bias': (CLASSES,)}


@dataclass
class ShallowCNN:
    """A loaded classifier: ``weights`` (dict of float32 arrays) + ``meta`` (dict).

    ``meta`` keys: ``modality`` ('depth' / 'rgb' / 'rgbd'), ``patch_size`` S [px],
    ``planes`` (patch channels incl. the segment mask), ``segmentation`` (parameters of
    :class:`~evspec_segmentation.core.graph_segmentation.SegmentationParams`), plus
    whatever training recorded.
    """

    weights: dict
    meta: dict = field(default_factory=dict)
    source: str = ''

    @property
    def modality(self):
        return self.meta['modality']

    @property
    def patch_size(self):
        return int(self.meta['patch_size'])

    @property
    def planes(self):
        return int(self.meta['planes'])

    def logits(self, patches):
        """Return the (N, 3) logits of N explicit (S, S, C) patches."""
        if patches.ndim != 4 or patches.shape[1:] != (self.patch_size, self.patch_size,
                                                      self.planes):
            raise ValueError(f'patches must be (N, {self.patch_size}, {self.patch_size}, '
                             f'{self.planes}), got {patches.shape}')
        return forward(self.weights, patches)

    def probabilities(self, patches):
        """Return the (N, 3) float32 class probabilities of N explicit (S, S, C) patches."""
        return softmax(self.logits(patches))

    def segment_probabilities(self, planes, segments, rows, cols):
        """Return class probabilities (N, 3) of every segment's patch (:func:`forward_shared`)."""
        if planes.shape[2] != self.planes - 1:
            raise ValueError(f'planes must have {self.planes - 1} channels, got '
                             f'{planes.shape[2]}')
        return softmax(forward_shared(self.weights, planes, segments, rows, cols,
                                      self.patch_size))

    def parameter_count(self):
        """Return the number of weights and biases."""
        return int(sum(a.size for a in self.weights.values()))


def random_weights(planes, patch_size=18, c1=8, c2=16, f1=64, f2=32, seed=0):
    """He-initialised weights of the architecture (dict of float32), for tests and training."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in _expected_shapes(planes, patch_size, c1, c2, f1, f2).items():
        if name.endswith('.bias'):
            out[name] = (0.01 * rng.standard_normal(shape)).astype(np.float32)
        else:
            fan_in = int(np.prod(shape[1:]))
            out[name] = (rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)).astype(np.float32)
    return out


FLUSH_BELOW = 1e-20
"""Weights smaller than this in magnitude are set to 0 on saving and loading: weight decay
leaves dead units with denormal float32 weights, and denormals make every matrix product
touching them several times slower (measured: the RGBD CNN 115 → 45 ms per frame)."""


def flush_tiny(weights):
    """Return ``weights`` (dict) as float32 with |w| < :data:`FLUSH_BELOW` set to 0."""
    out = {}
    for k, v in weights.items():
        a = np.array(v, dtype=np.float32)
        a[np.abs(a) < FLUSH_BELOW] = 0.0
        out[k] = a
    return out


def _check(weights, meta, where):
    for key in ('modality', 'patch_size', 'planes'):
        if key not in meta:
            raise ModelError(f"model file '{where}': meta has no '{key}'")
    missing = [f'{layer}.{part}' for layer in LAYERS for part in ('weight', 'bias')
               if f'{layer}.{part}' not in weights]
    if missing:
        raise ModelError(f"model file '{where}': missing arrays {', '.join(missing)}")
    p = int(meta['patch_size'])
    if p < 6 or (p - 2) % 4:
        raise ModelError(f"model file '{where}': patch_size {p} is not 2 + a multiple of 4")
    c1, c2 = weights['conv1.weight'].shape[0], weights['conv2.weight'].shape[0]
    f1, f2 = weights['fc1.weight'].shape[0], weights['fc2.weight'].shape[0]
    expected = _expected_shapes(int(meta['planes']), p, c1, c2, f1, f2)
    for name, shape in expected.items():
        if tuple(weights[name].shape) != shape:
            raise ModelError(f"model file '{where}': {name} has shape "
                             f'{tuple(weights[name].shape)}, expected {shape}')
        if not np.all(np.isfinite(weights[name])):
            raise ModelError(f"model file '{where}': {name} has non-finite values")


def load_model(path):
    """Load and check a classifier ``.npz`` → :class:`ShallowCNN` (``ModelError`` if bad)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise ModelError(f"model file '{path}': not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise ModelError(f"model file '{path}': not a readable .npz ({error})") from None
    if 'meta' not in arrays:
        raise ModelError(f"model file '{path}': no 'meta' entry (not an evspec model)")
    try:
        meta = json.loads(str(arrays.pop('meta')))
    except ValueError as error:
        raise ModelError(f"model file '{path}': meta is not JSON ({error})") from None
    if meta.get('format') != MODEL_FORMAT:
        raise ModelError(f"model file '{path}': format {meta.get('format')!r}, expected "
                         f'{MODEL_FORMAT!r}')
    weights = flush_tiny(arrays)
    _check(weights, meta, path)
    return ShallowCNN(weights=weights, meta=meta, source=str(path))


def save_model(path, weights, meta):
    """Write ``weights`` (dict name → array, PyTorch layouts) and ``meta`` to ``path`` (.npz)."""
    meta = dict(meta, format=MODEL_FORMAT)
    weights = flush_tiny(weights)
    _check(weights, meta, path)
    np.savez_compressed(path, meta=np.array(json.dumps(meta, sort_keys=True)), **weights)
    return Path(path)
