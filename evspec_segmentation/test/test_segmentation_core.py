"""Core unit tests: graph segmentation, patches, numpy CNN, metrics, pairing, model files."""

import json

import numpy as np
import pytest

from evspec_segmentation.core import cnn
from evspec_segmentation.core import graph_segmentation as gs
from evspec_segmentation.core import metrics
from evspec_segmentation.core import patches as pt
from evspec_segmentation.core.classifier import (class_fractions, label_overlay,
                                                 upsample_labels)
from evspec_segmentation.core.sync import StampPairer


# ------------------------------------------------------------------ graph segmentation

def _two_halves(h=40, w=60):
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = (200, 40, 40)
    rgb[:, w // 2:] = (40, 200, 40)
    return rgb


def test_felzenszwalb_splits_two_colours_and_ids_are_consecutive():
    features = _two_halves().astype(np.float32) / 255.0
    seg = gs.felzenszwalb_segments(features, scale=10.0, sigma=0.0, min_size=5)
    assert seg.dtype == np.int32 and seg.shape == (40, 60)
    assert set(np.unique(seg)) == {0, 1}
    assert len(np.unique(seg[:, :30])) == 1 and len(np.unique(seg[:, 30:])) == 1
    assert seg[0, 0] != seg[0, -1]


def test_depth_alone_separates_a_step_that_colour_cannot_see():
    rgb = np.full((40, 60, 3), 120, np.uint8)
    depth = np.full((40, 60), 1.0, np.float32)
    depth[20:] = 2.0
    flat = gs.SegmentationParams(scale=10.0, min_size=5, downsample=1, depth_weight=0.0)
    seg, _, _ = gs.segment_rgbd(rgb, depth, flat)
    assert seg.max() == 0                           # no depth weight: one segment
    weighted = gs.SegmentationParams(scale=10.0, min_size=5, downsample=1, depth_weight=2.0)
    seg, _, _ = gs.segment_rgbd(rgb, depth, weighted)
    assert seg.max() == 1 and seg[0, 0] != seg[-1, 0]
    assert len(np.unique(seg[:20])) == 1


def test_nan_depth_is_filled_not_propagated():
    depth = np.full((30, 30), 1.0, np.float32)
    depth[:, 15:] = np.nan
    params = gs.SegmentationParams(scale=10.0, min_size=5, downsample=1, depth_weight=2.0,
                                   fill_depth_m=3.0)
    features = gs.rgbd_feature_image(None, depth, params.depth_weight, params.fill_depth_m)
    assert np.all(np.isfinite(features))
    assert features[0, 20, 0] == pytest.approx(6.0)
    seg, _, _ = gs.segment_rgbd(None, depth, params)
    assert seg[0, 0] != seg[0, 29]


def test_downsample_keeps_nan_and_shapes():
    rgb = np.zeros((5, 7, 3), np.uint8)
    depth = np.arange(35, dtype=np.float32).reshape(5, 7)
    depth[0, 0] = np.nan
    rgb_s, depth_s = gs.downsample_inputs(rgb, depth, 2)
    assert rgb_s.shape == (3, 4, 3) and depth_s.shape == (3, 4)
    assert np.isnan(depth_s[0, 0]) and depth_s[1, 1] == depth[2, 2]


@pytest.mark.parametrize('rgb, depth, text', [
    (None, None, 'neither'),
    (np.zeros((4, 4), np.uint8), None, '(H, W, 3) uint8'),
    (np.zeros((4, 4, 3), np.float32), None, '(H, W, 3) uint8'),
    (None, np.zeros((4, 4), np.uint16), 'float'),
    (np.zeros((4, 6, 3), np.uint8), np.zeros((4, 5), np.float32), '6x4'),
    (np.zeros((0, 6, 3), np.uint8), None, 'empty'),
])
def test_bad_inputs_raise_typed_errors(rgb, depth, text):
    with pytest.raises(gs.SegmentationInputError, match=text.replace('(', r'\(')
                       .replace(')', r'\)')):
        gs.check_inputs(rgb, depth)


def test_segmentation_params_are_validated():
    with pytest.raises(ValueError, match='downsample'):
        gs.SegmentationParams(downsample=0)
    with pytest.raises(ValueError, match='depth_weight'):
        gs.SegmentationParams(depth_weight=-1.0)


# ------------------------------------------------------------------ patches

def test_medoid_lies_on_a_curved_segment():
    seg = np.ones((21, 21), np.int32)
    seg[:3, :] = 0                      # an "L": top bar and left bar form segment 0
    seg[:, :3] = 0
    rows, cols, sizes = pt.segment_medoids(seg)
    assert sizes.tolist() == [int((seg == 0).sum()), int((seg == 1).sum())]
    assert seg[rows[0], cols[0]] == 0   # the centroid (≈ 6, 6) is off the L; the medoid not
    assert seg[rows[1], cols[1]] == 1


def test_extract_patches_places_pixels_and_mask_exactly():
    h, w = 10, 12
    planes = np.arange(h * w, dtype=np.float32).reshape(h, w, 1)
    seg = np.zeros((h, w), np.int32)
    seg[:, 6:] = 1
    patches = pt.extract_patches(planes, seg, size=4, centres=([5, 0], [3, 11]))
    assert patches.shape == (2, 4, 4, 2)
    # patch 0 centred on (5, 3): pixel (i, j) = image (3 + i, 1 + j)
    np.testing.assert_array_equal(patches[0, :, :, 0], planes[3:7, 1:5, 0])
    np.testing.assert_array_equal(patches[0, :, :, 1], 1.0)          # all in segment 0
    # patch 1 centred on (0, 11): rows -2..1, cols 9..12 -> zero padding outside
    expected = np.zeros((4, 4), np.float32)
    expected[2:, :3] = planes[0:2, 9:12, 0]
    np.testing.assert_array_equal(patches[1, :, :, 0], expected)
    mask = np.zeros((4, 4), np.float32)
    mask[2:, :3] = 1.0
    np.testing.assert_array_equal(patches[1, :, :, 1], mask)


def test_input_planes_of_each_modality():
    seg = np.zeros((4, 4), np.int32)
    rgb = np.full((4, 4, 3), 0.5, np.float32)
    rgb[0, 0] = 0.0
    depth = np.full((4, 4), 1.0, np.float32)
    depth[1, 1] = 1.05
    depth[2, 2] = np.nan
    for modality in pt.MODALITIES:
        planes = pt.input_planes(modality, seg, rgb, depth)
        assert planes.shape == (4, 4, pt.plane_count(modality) - 1)
        assert np.all(np.isfinite(planes))
    p = pt.input_planes('rgbd', seg, rgb, depth)
    np.testing.assert_allclose(p[0, 0, 3:5], 1.0 / 3.0)              # black: neutral chroma
    np.testing.assert_allclose(p[1, 1, 3:5], 1.0 / 3.0)
    assert p[2, 2, 5] == 0.0 and p[0, 0, 5] == 1.0                   # validity
    d_mean = (14 * 1.0 + 1.05) / 15
    assert p[1, 1, 6] == pytest.approx((1.05 - d_mean) * 10.0, rel=1e-4)
    assert p[0, 0, 7] == pytest.approx(1.0 / 3.0)
    with pytest.raises(ValueError, match='colour'):
        pt.input_planes('rgb', seg, None, depth)
    with pytest.raises(ValueError, match='unknown modality'):
        pt.plane_count('nir')


def test_segment_majority_labels():
    seg = np.array([[0, 0, 1], [0, 1, 1]], np.int32)
    labels = np.array([[2, 2, 1], [0, 1, 1]], np.uint8)
    majority, purity, counts = pt.segment_majority_labels(seg, labels)
    assert majority.tolist() == [2, 1]
    np.testing.assert_allclose(purity, [2 / 3, 1.0])
    assert counts.tolist() == [3, 3]


# ------------------------------------------------------------------ numpy CNN

def test_conv3x3_matches_a_hand_computed_example():
    x = np.arange(9, dtype=np.float32).reshape(1, 3, 3, 1)          # 0..8, one channel
    weight = np.zeros((1, 1, 3, 3), np.float32)
    weight[0, 0] = [[0, 0, 0], [0, 1, 2], [0, 0, 0]]                 # x + 2 · right neighbour
    out = cnn.conv3x3_same(x, weight, np.array([0.5], np.float32))
    expected = np.array([[0 + 2 * 1, 1 + 2 * 2, 2 + 0],
                         [3 + 2 * 4, 4 + 2 * 5, 5 + 0],
                         [6 + 2 * 7, 7 + 2 * 8, 8 + 0]], np.float32) + 0.5
    np.testing.assert_array_equal(out[0, :, :, 0], expected)
    valid = cnn.conv3x3_valid(x, weight)                             # only the centre fits
    np.testing.assert_array_equal(valid[0, :, :, 0], [[4 + 2 * 5]])
    two = np.concatenate([x, 2 * x], axis=3)                         # channels sum
    w2 = np.concatenate([weight, weight], axis=1)
    np.testing.assert_array_equal(cnn.conv3x3_valid(two, w2)[0, 0, 0, 0], 3 * (4 + 2 * 5))


def test_shared_forward_equals_explicit_patches():
    """The fast path (conv1 once per image) equals cutting patches and running forward()."""
    rng = np.random.default_rng(3)
    h, w = 30, 41
    planes = rng.standard_normal((h, w, 5)).astype(np.float32)
    segments = (np.arange(h)[:, None] // 7 * 6 + np.arange(w)[None, :] // 8).astype(np.int32)
    rows, cols, _ = pt.segment_medoids(segments)
    weights = cnn.random_weights(planes=6, patch_size=10, seed=4)
    explicit = cnn.forward(weights, pt.extract_patches(planes, segments, 10, (rows, cols)))
    shared = cnn.forward_shared(weights, planes, segments, rows, cols, 10, batch=7)
    np.testing.assert_allclose(shared, explicit, rtol=1e-4, atol=1e-4)


def test_max_pool_and_softmax():
    x = np.array([[1, 5, 2, 0], [3, 4, 9, 1]], np.float32).reshape(1, 2, 4, 1)
    np.testing.assert_array_equal(cnn.max_pool2(x)[0, :, :, 0], [[5, 9]])
    p = cnn.softmax(np.array([[0.0, 0.0, np.log(2.0)]], np.float32))
    np.testing.assert_allclose(p, [[0.25, 0.25, 0.5]], rtol=1e-6)


def test_tiny_network_forward_by_hand():
    """6×6 one-plane patch, one filter of each layer: every value can be followed by hand."""
    w = {'conv1.weight': np.zeros((1, 1, 3, 3), np.float32), 'conv1.bias': np.zeros(1),
         'conv2.weight': np.zeros((1, 1, 3, 3), np.float32), 'conv2.bias': np.array([-1.0]),
         'fc1.weight': np.array([[2.0]]), 'fc1.bias': np.array([1.0]),
         'fc2.weight': np.array([[1.0]]), 'fc2.bias': np.array([0.0]),
         'fc3.weight': np.array([[1.0], [0.0], [-1.0]]), 'fc3.bias': np.array([0.0, 3.0, 0.0])}
    w['conv1.weight'][0, 0, 1, 1] = 1.0          # identity
    w['conv2.weight'][0, 0, 1, 1] = 2.0          # doubling
    w = {k: np.asarray(v, np.float32) for k, v in w.items()}
    inner = np.array([[1, -2, 0, 3], [4, 0, 1, 1], [0, 0, 0, 0], [-1, 2, 5, 0]], np.float32)
    x = np.full((6, 6), 7.0, np.float32)         # the border only feeds the unpadded conv1
    x[1:5, 1:5] = inner
    x = x.reshape(1, 6, 6, 1)
    # conv1 (centre tap, no padding) = inner; relu, pool -> [[4, 3], [2, 5]];
    # conv2: 2·v − 1 -> [[7, 5], [3, 9]]; relu, pool -> 9; fc1 -> 19; fc2 -> 19;
    # fc3 -> [19, 3, −19]
    np.testing.assert_allclose(cnn.forward(w, x), [[19.0, 3.0, -19.0]])


def test_model_file_round_trip_and_clear_errors(tmp_path):
    weights = cnn.random_weights(planes=4, patch_size=10)
    meta = {'modality': 'depth', 'patch_size': 10, 'planes': 4, 'segmentation': {}}
    path = cnn.save_model(tmp_path / 'm.npz', weights, meta)
    model = cnn.load_model(path)
    assert model.modality == 'depth' and model.planes == 4
    x = np.random.default_rng(0).standard_normal((5, 10, 10, 4)).astype(np.float32)
    np.testing.assert_array_equal(model.logits(x), cnn.forward(weights, x))
    with pytest.raises(ValueError, match=r'\(N, 10, 10, 4\)'):
        model.logits(x[..., :3])
    corrupt = tmp_path / 'corrupt.npz'
    corrupt.write_bytes(b'PK\x03\x04 this is not a zip archive')
    with pytest.raises(cnn.ModelError, match='corrupt.npz'):
        cnn.load_model(corrupt)
    with pytest.raises(cnn.ModelError, match='not found'):
        cnn.load_model(tmp_path / 'missing.npz')
    bad = dict(weights)
    bad['fc1.weight'] = bad['fc1.weight'][:, :-1]
    meta_json = np.array(json.dumps(dict(meta, format=cnn.MODEL_FORMAT)))
    np.savez(tmp_path / 'shape.npz', meta=meta_json, **bad)
    with pytest.raises(cnn.ModelError, match="shape.npz.*fc1.weight"):
        cnn.load_model(tmp_path / 'shape.npz')
    np.savez(tmp_path / 'nometa.npz', **weights)
    with pytest.raises(cnn.ModelError, match='meta'):
        cnn.load_model(tmp_path / 'nometa.npz')


# ------------------------------------------------------------------ labels, metrics

def test_upsample_overlay_fractions():
    small = np.array([[0, 1], [2, 1]], np.uint8)
    full = upsample_labels(small, (3, 4), 2)
    np.testing.assert_array_equal(full, [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 1, 1]])
    fractions = class_fractions(full)
    assert fractions == pytest.approx({'background': 4 / 12, 'leaf': 6 / 12, 'branch': 2 / 12})
    rgb = np.full((3, 4, 3), 100, np.uint8)
    overlay = label_overlay(rgb, full, alpha=0.5)
    assert overlay[0, 0].tolist() == [100, 100, 100]
    assert overlay[0, 3].tolist() == [70, 160, 70]


def test_iou_and_both_means():
    truth = np.array([0, 0, 1, 1, 2, 2])
    pred = np.array([0, 1, 1, 1, 2, 0])
    s = metrics.iou_scores(pred, truth)
    assert s['background'] == pytest.approx(1 / 3)
    assert s['leaf'] == pytest.approx(2 / 3)
    assert s['branch'] == pytest.approx(1 / 2)
    assert s['mean'] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert s['mean_with_background'] == pytest.approx((1 / 3 + 2 / 3 + 1 / 2) / 3)


# ------------------------------------------------------------------ stamp pairing

def test_pairer_pairs_nearest_within_tolerance_and_counts_drops():
    p = StampPairer(tolerance_s=0.05, max_pending=3)
    assert p.add('colour', 1.00, 'c1') is None
    assert p.add('depth', 1.02, 'd1') == ('c1', 'd1', 1.00, 1.02)
    assert p.add('depth', 2.00, 'd2') is None
    assert p.add('colour', 1.50, 'c_old') is None          # can never pair: dropped
    assert p.counters['unpaired_colour'] == 1
    assert p.add('colour', 2.04, 'c2') == ('c2', 'd2', 2.04, 2.00)
    assert p.counters['paired'] == 2


def test_pairer_bounds_one_stopped_stream():
    p = StampPairer(tolerance_s=0.01, max_pending=4)
    for k in range(20):
        assert p.add('depth', float(k), k) is None          # colour stopped
    assert len(p.pending['depth']) == 4
    assert p.counters['unpaired_depth'] == 16


def test_pairer_resets_on_time_jump_back():
    p = StampPairer(tolerance_s=0.1)
    p.add('colour', 100.0, 'a')
    p.add('colour', 5.0, 'b')                               # bag loop
    assert p.counters['time_resets'] == 1
    assert p.add('depth', 5.0, 'd') == ('b', 'd', 5.0, 5.0)
