"""Training of the segment classifier with PyTorch (CPU), export to the numpy ``.npz``.

Only training needs PyTorch; it is imported inside the functions that use it, so the rest
of the package (and runtime inference) works without it (:func:`torch_available`).

Training data: for every scene the same segmentation and patch cutting as at run time
(:class:`classifier.SegmentClassifier`'s ``segment`` / ``patches``); the target of a segment
is the majority ground-truth label of its pixels at full resolution. Loss: cross-entropy
weighted by ``sqrt(segment pixels)`` (pixel-level IoU is what is scored, but a few huge
background segments must not drown the rest) times a per-class weight
``(pixels of all / pixels of class)^class_balance``. Augmentation: the 8 flips / right-angle
rotations of each patch. Adam, cosine learning-rate decay, fixed seed, ``threads`` CPU
threads.

No rclpy, no message packages.
"""

import time
from dataclasses import dataclass

import numpy as np

from evspec_segmentation.core import patches as pt
from evspec_segmentation.core.classifier import patches_for, segment_for, upsample_labels

__all__ = ['TrainConfig', 'torch_available', 'segment_training_set', 'build_torch_model',
           'train_classifier', 'torch_logits', 'state_to_numpy']


def torch_available():
    """Return ``(True, version)`` if PyTorch imports, else ``(False, reason)``."""
    try:
        import torch
    except ImportError as error:
        return False, f'PyTorch is not installed ({error}); pip install torch==2.13.0'
    return True, torch.__version__


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (see the module docstring); sizes of the architecture too."""

    modality: str = 'rgbd'
    patch_size: int = pt.PATCH_SIZE
    conv1: int = 8
    conv2: int = 16
    fc1: int = 64
    fc2: int = 32
    epochs: int = 12
    batch_size: int = 256
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    class_balance: float = 0.5
    seed: int = 0
    threads: int = 2


def segment_training_set(samples, modality, params, patch_size=pt.PATCH_SIZE):
    """Patches, targets and weights of every segment of ``samples``.

    Returns ``(patches (N, P, P, C) float16, targets (N,) uint8, pixels (N,) int64)``:
    ``pixels`` = the segment's size at full resolution.
    """
    all_patches, all_targets, all_pixels = [], [], []
    for sample in samples:
        segments, rgb_small, depth_small = segment_for(modality, sample.rgb, sample.depth,
                                                       params)
        full = upsample_labels(segments, sample.label.shape, params.downsample)
        targets, _, pixels = pt.segment_majority_labels(full, sample.label)
        all_patches.append(patches_for(modality, segments, rgb_small, depth_small,
                                       patch_size).astype(np.float16))
        all_targets.append(targets)
        all_pixels.append(pixels)
    return (np.concatenate(all_patches), np.concatenate(all_targets),
            np.concatenate(all_pixels))


def build_torch_model(planes, config):
    """Build the architecture of :mod:`cnn` as a ``torch.nn.Module`` (input N, S, S, C)."""
    import torch
    from torch import nn

    class ShallowCNNTorch(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(planes, config.conv1, 3, padding=0)
            self.conv2 = nn.Conv2d(config.conv1, config.conv2, 3, padding=1)
            flat = config.conv2 * ((config.patch_size - 2) // 4) ** 2
            self.fc1 = nn.Linear(flat, config.fc1)
            self.fc2 = nn.Linear(config.fc1, config.fc2)
            self.fc3 = nn.Linear(config.fc2, 3)

        def forward(self, x):
            x = x.permute(0, 3, 1, 2)
            x = torch.max_pool2d(torch.relu(self.conv1(x)), 2)
            x = torch.max_pool2d(torch.relu(self.conv2(x)), 2)
            x = torch.flatten(x, 1)
            x = torch.relu(self.fc1(x))
            x = torch.relu(self.fc2(x))
            return self.fc3(x)

    return ShallowCNNTorch()


def state_to_numpy(module):
    """``state_dict`` of a torch module → dict of float32 numpy arrays (PyTorch layouts)."""
    return {k: v.detach().cpu().numpy().astype(np.float32)
            for k, v in module.state_dict().items()}


def torch_logits(module, patches):
    """Logits (N, 3) float32 of (N, P, P, C) patches from a torch module (no grad)."""
    import torch
    with torch.no_grad():
        return module(torch.from_numpy(np.ascontiguousarray(patches, np.float32))).numpy()


def _augment(torch, x, generator):
    """Random flip / right-angle rotation of a batch (N, P, P, C), one per patch group."""
    k = int(torch.randint(0, 4, (1,), generator=generator))
    x = torch.rot90(x, k, dims=(1, 2))
    if int(torch.randint(0, 2, (1,), generator=generator)):
        x = torch.flip(x, dims=(2,))
    return x


def train_classifier(patches, targets, pixels, config, progress=None):
    """Train on segment patches → ``(weights, history, module)``.

    ``weights``: dict of float32 arrays (PyTorch layouts, ready for ``cnn.save_model``);
    ``history``: one dict per epoch; ``module``: the trained torch module (eval mode).

    ``patches``: (N, P, P, C); ``targets``: (N,) labels 0/1/2; ``pixels``: (N,) segment
    sizes; ``progress(epoch, record)`` is called per epoch.
    """
    import torch
    torch.set_num_threads(max(1, int(config.threads)))
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    x_all = torch.from_numpy(np.ascontiguousarray(patches))
    y_all = torch.from_numpy(targets.astype(np.int64))
    class_pixels = np.bincount(targets, weights=pixels, minlength=3) + 1.0
    class_weight = (class_pixels.sum() / class_pixels) ** config.class_balance
    w = np.sqrt(pixels.astype(np.float64)) * class_weight[targets]
    w_all = torch.from_numpy((w / w.mean()).astype(np.float32))
    model = build_torch_model(patches.shape[3], config)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate,
                                 weight_decay=config.weight_decay)
    steps = config.epochs * max(1, -(-len(targets) // config.batch_size))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=steps)
    history = []
    for epoch in range(config.epochs):
        t0 = time.perf_counter()
        order = torch.randperm(len(targets), generator=generator)
        model.train()
        total, correct, seen = 0.0, 0.0, 0.0
        for start in range(0, len(targets), config.batch_size):
            idx = order[start:start + config.batch_size]
            x = _augment(torch, x_all[idx].float(), generator)
            y, wb = y_all[idx], w_all[idx]
            logits = model(x)
            loss = (torch.nn.functional.cross_entropy(logits, y, reduction='none') * wb).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(idx)
            correct += float(((logits.argmax(1) == y).float() * wb).sum())
            seen += float(wb.sum())
        record = {'epoch': epoch + 1, 'loss': total / len(targets),
                  'weighted_accuracy': correct / max(seen, 1e-9),
                  'seconds': time.perf_counter() - t0}
        history.append(record)
        if progress is not None:
            progress(epoch + 1, record)
    model.eval()
    return state_to_numpy(model), history, model
