"""Shipped models on a rendered canopy scene, numpy vs PyTorch, a tiny training run."""

import os
import subprocess
import sys

import numpy as np
import pytest

from evspec_segmentation.core import classifier as cl
from evspec_segmentation.core import cnn
from evspec_segmentation.core import dataset as ds
from evspec_segmentation.core import metrics
from evspec_segmentation.core import patches as pt
from evspec_segmentation.core import training

MAX_MODEL_BYTES = 2 * 1024 * 1024
TORCH_OK, TORCH_WHY = training.torch_available()
needs_torch = pytest.mark.skipif(not TORCH_OK, reason=f'needs PyTorch: {TORCH_WHY}')


@pytest.fixture(scope='module')
def held_out_sample():
    """One of the paper split's held-out scenes through the physical source (no cache)."""
    _, test = ds.paper_split()
    return ds.load_samples([test[0]], ds.PhysicalSource(), cache_dir=None)[0]


@pytest.mark.parametrize('modality', pt.MODALITIES)
def test_shipped_model_is_small_and_loads(modality):
    path = cl.shipped_model_path(modality)
    assert path.is_file(), f'{path} is not shipped (run seg_train and copy it there)'
    assert path.stat().st_size <= MAX_MODEL_BYTES
    model = cnn.load_model(path)
    assert model.modality == modality and model.planes == pt.plane_count(modality)
    assert model.meta['training']['scenes'] >= 21


def test_paper_split_is_21_train_10_test_and_disjoint_from_extras():
    train, test = ds.paper_split()
    assert len(train) == 21 and len(test) == 10
    seeds = {s.seed for s in train} | {s.seed for s in ds.extra_training_specs(50)}
    assert not seeds & {s.seed for s in test}
    assert all(0.8 <= s.distance_m <= 1.2 for s in train + test)
    with pytest.raises(ValueError):
        ds.extra_training_specs(3, first_seed=25)


def test_physical_source_looks_like_the_pipelines_output(held_out_sample):
    s = held_out_sample
    assert s.rgb.dtype == np.uint8 and s.rgb.shape == (480, 640, 3)
    assert s.depth.dtype == np.float32 and s.depth.shape == (480, 640)
    assert set(np.unique(s.label)) == {0, 1, 2}
    foreground = s.label > 0
    valid = np.isfinite(s.depth)
    assert 0.6 < valid[foreground].mean() < 0.98           # shadows, dark pixels, dropouts
    assert not valid[s.label == 0].any()                   # soil at ≥ 3.3 m: beyond 3 m
    err = s.depth[valid & foreground] - np.nanmedian(s.depth[valid & foreground])
    assert np.isfinite(err).all()
    leaf, branch = s.label == 1, s.label == 2
    lit_leaf = leaf & (s.rgb.sum(axis=2) > 0)
    assert np.median(s.rgb[lit_leaf][:, 1]) > np.median(s.rgb[lit_leaf][:, 0])  # green
    lit_branch = branch & (s.rgb.sum(axis=2) > 0)
    assert np.median(s.rgb[lit_branch][:, 0]) > np.median(s.rgb[lit_branch][:, 1])  # bark


def test_shipped_rgbd_model_on_a_held_out_rendered_scene(held_out_sample):
    s = held_out_sample
    clf = cl.SegmentClassifier(cl.shipped_model_path('rgbd'))
    out = clf.predict(s.rgb, s.depth)
    assert out.labels.shape == s.label.shape and out.labels.dtype == np.uint8
    # the fast shared-conv1 path equals explicit patches through the reference forward
    segments, rgb_small, depth_small = clf.segment(s.rgb, s.depth)
    np.testing.assert_array_equal(segments, out.segments)
    explicit = clf.model.probabilities(clf.patches(segments, rgb_small, depth_small))
    np.testing.assert_allclose(out.probabilities, explicit, atol=1e-4)
    scores = metrics.iou_scores(out.labels, s.label)
    # loose floors (the measured figures are in the README): a broken chain fails these
    assert scores['background'] > 0.7 and scores['leaf'] > 0.6 and scores['branch'] > 0.25
    # missing inputs are named
    with pytest.raises(ValueError, match='colour'):
        clf.predict(None, s.depth)
    depth_only = cl.SegmentClassifier(cl.shipped_model_path('depth'))
    assert depth_only.predict(None, s.depth).labels.shape == s.label.shape


def test_all_nan_depth_and_black_colour_give_background(held_out_sample):
    s = held_out_sample
    clf = cl.SegmentClassifier(cl.shipped_model_path('rgbd'))
    out = clf.predict(np.zeros_like(s.rgb), np.full(s.depth.shape, np.nan, np.float32))
    assert np.mean(out.labels == 0) > 0.95


@needs_torch
def test_numpy_inference_equals_torch_on_the_same_weights():
    import torch
    torch.manual_seed(0)
    config = training.TrainConfig(patch_size=18)
    module = training.build_torch_model(pt.plane_count('rgbd'), config).eval()
    x = np.random.default_rng(1).standard_normal((37, 18, 18, 9)).astype(np.float32)
    reference = training.torch_logits(module, x)
    np.testing.assert_allclose(cnn.forward(training.state_to_numpy(module), x), reference,
                               rtol=1e-4, atol=1e-5)


@needs_torch
def test_shipped_weights_give_the_same_logits_in_torch():
    import torch
    model = cl.load_shipped_model('rgbd')
    config = training.TrainConfig(conv1=model.weights['conv1.weight'].shape[0],
                                  conv2=model.weights['conv2.weight'].shape[0],
                                  fc1=model.weights['fc1.weight'].shape[0],
                                  fc2=model.weights['fc2.weight'].shape[0],
                                  patch_size=model.patch_size)
    module = training.build_torch_model(model.planes, config).eval()
    module.load_state_dict({k: torch.from_numpy(v) for k, v in model.weights.items()})
    x = np.random.default_rng(2).random((20, model.patch_size, model.patch_size,
                                         model.planes)).astype(np.float32)
    np.testing.assert_allclose(model.logits(x), training.torch_logits(module, x),
                               rtol=1e-4, atol=1e-4)


@needs_torch
def test_tiny_training_run_learns_and_exports(held_out_sample, tmp_path):
    s = held_out_sample
    crop = ds.Sample(rgb=s.rgb[:240, :320], depth=s.depth[:240, :320],
                     label=s.label[:240, :320], spec=s.spec, source=s.source)
    params = cl.gs.SegmentationParams()
    patches, targets, pixels = training.segment_training_set([crop], 'rgb', params)
    assert patches.shape[1:] == (18, 18, pt.plane_count('rgb')) and len(targets) > 50
    config = training.TrainConfig(modality='rgb', epochs=3, threads=1, learning_rate=5e-3)
    weights, history, module = training.train_classifier(patches, targets, pixels, config)
    assert history[-1]['loss'] < history[0]['loss']
    path = cnn.save_model(tmp_path / 'rgb.npz', weights,
                          {'modality': 'rgb', 'patch_size': 18, 'planes': 6,
                           'segmentation': {}})
    model = cnn.load_model(path)
    x = patches[:64].astype(np.float32)
    np.testing.assert_allclose(model.logits(x), training.torch_logits(module, x),
                               rtol=1e-4, atol=1e-4)


def test_seg_train_without_torch_says_so_and_exits_2(tmp_path):
    """With PyTorch hidden, seg_train refuses clearly (no traceback)."""
    code = ('import sys; sys.modules["torch"] = None; '
            'from evspec_segmentation.tools.seg_train import main; '
            f'sys.exit(main(["--out", "{tmp_path}"]))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60, env=dict(os.environ))
    assert result.returncode == 2
    assert 'PyTorch' in result.stderr and 'Traceback' not in result.stderr
