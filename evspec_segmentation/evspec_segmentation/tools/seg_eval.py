"""seg_eval: IoU of the depth-only, RGB-only and RGBD classifiers on held-out scenes.

``seg_eval`` renders the paper split's 10 held-out canopy scenes (seeds 21–30, never used
in training) through the input source (``--source``, as in ``seg_train``), labels every
pixel with each model (shipped ones by default, or ``--models DIR``) and scores them against
the renderer's ground truth over *all* pixels (unlit and shadowed ones included).

IoU per class from the confusion matrix summed over the scenes. ``mean`` = (leaf +
branch) / 2, background excluded — the paper's mean (see
:mod:`evspec_segmentation.core.metrics`); ``mean_with_background`` = the three-class mean.
``oracle``: the same segmentation with every segment given its majority ground-truth
label — the ceiling a perfect segment classifier would reach.

Latency: per-frame time of the whole chain (segmentation + patches + CNN + label map) on
a VGA frame with numpy's BLAS limited to one thread (``OPENBLAS_NUM_THREADS=1`` etc. set
before numpy loads), median over ``--latency-frames`` frames of the test scenes; the RGBD
model's is ``latency_ms``.

Last stdout line: JSON ``{depth|rgb|rgbd: {background, leaf, branch, mean,
mean_with_background, oracle: {...}, latency_ms, latency_p95_ms, stages_ms}, latency_ms,
source, source_note, scenes, load_average, paper: {...}}`` (the 1/5/15-min load average at
the end: latency on a shared machine depends on it). Exit code 2 on bad usage or a broken model.
"""

import argparse
import json
import os
import sys
import time

MODALITIES = ('depth', 'rgb', 'rgbd')
PAPER = {'depth': {'leaf': 0.534, 'branch': 0.045, 'mean': 0.365},
         'rgb': {'leaf': 0.681, 'branch': 0.200, 'mean': 0.441},
         'rgbd': {'leaf': 0.706, 'branch': 0.288, 'mean': 0.497}}
ONE_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def build_parser():
    """Return the argument parser of seg_eval."""
    p = argparse.ArgumentParser(
        prog='seg_eval', description='IoU (background, leaf, branch, mean) of the depth, rgb '
        'and rgbd segment classifiers on the 10 held-out canopy scenes, and per-frame '
        'latency on one core. Last stdout line: JSON.')
    p.add_argument('--models', default=None,
                   help='folder with depth.npz / rgb.npz / rgbd.npz (default: the shipped ones)')
    p.add_argument('--modalities', default=','.join(MODALITIES),
                   help='comma-separated subset of depth,rgb,rgbd')
    p.add_argument('--source', default='auto', choices=('auto', 'pipeline', 'physical'),
                   help='where colour and depth come from (default auto)')
    p.add_argument('--scenes', type=int, default=10,
                   help='how many of the 10 held-out scenes to score (quick runs)')
    p.add_argument('--latency-frames', type=int, default=10,
                   help='frames timed per model (0 = skip timing)')
    p.add_argument('--cache', default=None,
                   help='rendered-scene cache folder (default ~/.cache/evspec_segmentation)')
    p.add_argument('--no-cache', action='store_true', help='render every scene afresh')
    p.add_argument('--all-threads', action='store_true',
                   help='do not limit numpy to one thread (latency then is not one core)')
    return p


def _rounded(d):
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def main(argv=None):
    """Console entry point: a table, then one JSON object."""
    args = build_parser().parse_args(argv)
    if not args.all_threads:
        for name in ONE_THREAD_VARIABLES:
            os.environ[name] = '1'
    import numpy as np

    from evspec_segmentation.core import classifier as cl
    from evspec_segmentation.core import cnn
    from evspec_segmentation.core import dataset as ds
    from evspec_segmentation.core import metrics
    from evspec_segmentation.core import patches as pt
    modalities = [m.strip() for m in args.modalities.split(',') if m.strip()]
    if not modalities or any(m not in MODALITIES for m in modalities):
        print(f'seg_eval: --modalities {args.modalities!r}: choose from '
              f'{",".join(MODALITIES)}', file=sys.stderr)
        return 2
    if not 1 <= args.scenes <= 10 or args.latency_frames < 0:
        print('seg_eval: --scenes must be 1..10 and --latency-frames >= 0', file=sys.stderr)
        return 2
    classifiers = {}
    for m in modalities:
        path = (os.path.join(args.models, f'{m}.npz') if args.models
                else cl.shipped_model_path(m))
        try:
            classifiers[m] = cl.SegmentClassifier(path)
        except cnn.ModelError as error:
            print(f'seg_eval: {error}', file=sys.stderr)
            return 2
        if classifiers[m].modality != m:
            print(f"seg_eval: model file '{path}' is a {classifiers[m].modality} model, "
                  f'not {m}', file=sys.stderr)
            return 2
    try:
        source, note = ds.make_source(args.source)
    except ds.PipelineUnavailable as error:
        print(f'seg_eval: {error}', file=sys.stderr)
        return 2
    print(f'input source: {note}', flush=True)
    _, test_specs = ds.paper_split()
    test_specs = test_specs[:args.scenes]
    cache = None if args.no_cache else (args.cache or ds.DEFAULT_CACHE)
    samples = ds.load_samples(test_specs, source, cache, lambda i, n, spec, cached: print(
        f'scene {i + 1}/{n} {spec.name} ({"cached" if cached else "rendered"})', flush=True))

    result = {'source': source.name, 'source_note': note,
              'scenes': [s.spec.name for s in samples],
              'mean_definition': 'mean = (leaf + branch) / 2 (the paper\'s); '
                                 'mean_with_background = (background + leaf + branch) / 3',
              'pixels': 'all pixels of every scene, unlit ones included',
              'threads': 'one (BLAS limited to 1 thread)' if not args.all_threads else 'all',
              'paper': PAPER}
    for m, clf in classifiers.items():
        confusion = np.zeros((3, 3), np.int64)
        oracle = np.zeros((3, 3), np.int64)
        segments_per_frame = []
        for s in samples:
            out = clf.predict(s.rgb, s.depth)
            confusion += metrics.confusion_matrix(out.labels, s.label)
            full = cl.upsample_labels(out.segments, s.label.shape, clf.params.downsample)
            majority, _, _ = pt.segment_majority_labels(full, s.label)
            oracle += metrics.confusion_matrix(majority[full], s.label)
            segments_per_frame.append(out.segment_labels.size)
        scores = metrics.iou_from_confusion(confusion)
        scores['oracle'] = _rounded(metrics.iou_from_confusion(oracle))
        scores['segments_per_frame'] = float(np.mean(segments_per_frame))
        if args.latency_frames:
            times, stages = [], []
            clf.predict(samples[0].rgb, samples[0].depth)        # warm-up
            for k in range(args.latency_frames):
                s = samples[k % len(samples)]
                t0 = time.perf_counter()
                out = clf.predict(s.rgb, s.depth)
                times.append(1e3 * (time.perf_counter() - t0))
                stages.append(out.timings_ms)
            scores['latency_ms'] = float(np.median(times))
            scores['latency_p95_ms'] = float(np.percentile(times, 95))
            scores['stages_ms'] = {k: round(float(np.median([st[k] for st in stages])), 2)
                                   for k in ('segmentation', 'planes', 'cnn', 'labels')}
        result[m] = _rounded(scores)
        line = ' '.join(f'{k} {scores[k]:.3f}' for k in ('background', 'leaf', 'branch',
                                                         'mean', 'mean_with_background'))
        timing = f", {scores['latency_ms']:.1f} ms/frame" if 'latency_ms' in scores else ''
        print(f'{m:5s}: {line} (oracle leaf {scores["oracle"]["leaf"]:.3f} branch '
              f'{scores["oracle"]["branch"]:.3f}){timing}', flush=True)
    frame = samples[0].label.shape
    result['frame'] = f'{frame[1]}x{frame[0]}'
    result['load_average'] = [round(v, 2) for v in os.getloadavg()]
    result['cpu_count'] = os.cpu_count()
    result['latency_ms'] = result.get('rgbd', result[modalities[-1]]).get('latency_ms')
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
