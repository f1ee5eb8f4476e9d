"""seg_train: train the depth-only, RGB-only and RGBD segment classifiers.

``seg_train --out DIR`` renders the paper's 21 training canopy scenes (seeds 0–20; the 10
test seeds 21–30 are never used) plus ``--extra-scenes`` seeded ones (seeds 1000…) with the
virtual rig, takes their colour and depth from the input source (``--source``: the real
pipelines when available, else the physical fallback; see
:mod:`evspec_segmentation.core.dataset`), segments them exactly as at run time, trains one
shallow CNN per modality with PyTorch (CPU, ``--threads``) and writes
``DIR/<modality>.npz`` for the numpy runtime. Copy them into
``evspec_segmentation/evspec_segmentation/models/`` to ship them.

Last stdout line: JSON ``{source, source_note, train_scenes, models: {modality: {path,
bytes, parameters, segments, final_loss, weighted_accuracy, seconds}}, seconds}``.
Exit codes: 0 ok, 2 bad usage / no PyTorch / pipeline requested but unavailable.
"""

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

MODALITIES = ('depth', 'rgb', 'rgbd')


def _default_segmentation():
    from evspec_segmentation.core.graph_segmentation import SegmentationParams
    # depth alone has one feature channel: a smaller k cuts it as finely as colour + depth
    return {'depth': SegmentationParams(scale=20.0)}


def build_parser():
    """Return the argument parser of seg_train."""
    p = argparse.ArgumentParser(
        prog='seg_train', description='Train the evspec segment classifiers (depth, rgb, '
        'rgbd) on virtual-rig canopy scenes; writes DIR/<modality>.npz. Last stdout line: '
        'JSON.')
    p.add_argument('--out', required=True, help='output folder for the .npz models (created)')
    p.add_argument('--source', default='auto', choices=('auto', 'pipeline', 'physical'),
                   help='where colour and depth come from (default auto: the pipelines if '
                   'available, else the physical fallback)')
    p.add_argument('--modalities', default=','.join(MODALITIES),
                   help='comma-separated subset of depth,rgb,rgbd')
    p.add_argument('--extra-scenes', type=int, default=40,
                   help='seeded training scenes beyond the paper\'s 21 (seeds 1000...)')
    p.add_argument('--paper-scenes', type=int, default=21,
                   help='how many of the 21 paper training scenes to use (for quick runs)')
    p.add_argument('--epochs', type=int, default=12, help='training epochs')
    p.add_argument('--batch-size', type=int, default=256, help='patches per step')
    p.add_argument('--learning-rate', type=float, default=3e-3, help='Adam learning rate')
    p.add_argument('--class-balance', type=float, default=0.5,
                   help='exponent of the per-class loss weight (0 = none, 1 = full)')
    p.add_argument('--threads', type=int, default=2, help='PyTorch CPU threads')
    p.add_argument('--seed', type=int, default=0, help='training seed')
    p.add_argument('--cache', default=None,
                   help='rendered-scene cache folder (default ~/.cache/evspec_segmentation)')
    p.add_argument('--no-cache', action='store_true', help='render every scene afresh')
    p.add_argument('--crop', type=int, default=0,
                   help='train on the top-left CROP x CROP*4/3 pixels only (tests; 0 = full)')
    g = p.add_argument_group('graph segmentation (stored in each model)')
    g.add_argument('--scale', type=float, default=None, help='Felzenszwalb scale k')
    g.add_argument('--sigma', type=float, default=None, help='pre-smoothing [px]')
    g.add_argument('--min-size', type=int, default=None, help='smallest segment [px]')
    g.add_argument('--depth-weight', type=float, default=None, help='depth weight [1/m]')
    g.add_argument('--downsample', type=int, default=None, help='working-resolution factor')
    g.add_argument('--patch-size', type=int, default=None,
                   help='patch side [px of the working resolution, 2 + a multiple of 4]')
    return p


def _crop(samples, rows):
    if rows <= 0:
        return samples
    cols = rows * 4 // 3
    for s in samples:
        s.rgb, s.depth, s.label = (s.rgb[:rows, :cols].copy(), s.depth[:rows, :cols].copy(),
                                   s.label[:rows, :cols].copy())
    return samples


def main(argv=None):
    """Console entry point: progress lines, then one JSON object."""
    args = build_parser().parse_args(argv)
    modalities = [m.strip() for m in args.modalities.split(',') if m.strip()]
    bad = [m for m in modalities if m not in MODALITIES]
    if bad or not modalities:
        print(f'seg_train: --modalities {args.modalities!r}: choose from '
              f'{",".join(MODALITIES)}', file=sys.stderr)
        return 2
    if not 0 <= args.paper_scenes <= 21 or args.extra_scenes < 0:
        print('seg_train: --paper-scenes must be 0..21 and --extra-scenes >= 0',
              file=sys.stderr)
        return 2
    from evspec_segmentation.core import training
    ok, why = training.torch_available()
    if not ok:
        print(f'seg_train: {why}', file=sys.stderr)
        return 2
    from evspec_segmentation.core import cnn
    from evspec_segmentation.core import dataset as ds
    from evspec_segmentation.core import graph_segmentation as gs
    from evspec_segmentation.core import patches as pt
    DEFAULT_SEGMENTATION = _default_segmentation()
    t_start = time.perf_counter()
    try:
        source, note = ds.make_source(args.source)
    except ds.PipelineUnavailable as error:
        print(f'seg_train: {error}', file=sys.stderr)
        return 2
    print(f'input source: {note}', flush=True)
    train_specs, _ = ds.paper_split()
    specs = train_specs[:args.paper_scenes] + ds.extra_training_specs(args.extra_scenes)
    if not specs:
        print('seg_train: no training scenes', file=sys.stderr)
        return 2
    cache = None if args.no_cache else (args.cache or ds.DEFAULT_CACHE)

    def progress(i, n, spec, cached):
        print(f'scene {i + 1}/{n} {spec.name} ({"cached" if cached else "rendered"})',
              flush=True)

    samples = _crop(ds.load_samples(specs, source, cache, progress), args.crop)
    overrides = {k: v for k, v in (('scale', args.scale), ('sigma', args.sigma),
                                   ('min_size', args.min_size),
                                   ('depth_weight', args.depth_weight),
                                   ('downsample', args.downsample)) if v is not None}
    try:
        per_modality = {m: replace(DEFAULT_SEGMENTATION.get(m, gs.SegmentationParams()),
                                   **overrides) for m in modalities}
        config = training.TrainConfig(
            patch_size=args.patch_size or pt.PATCH_SIZE, epochs=args.epochs,
            batch_size=args.batch_size, learning_rate=args.learning_rate,
            class_balance=args.class_balance, seed=args.seed, threads=args.threads)
        if (config.patch_size - 2) % 4 or config.patch_size < 6:
            raise ValueError(f'--patch-size {config.patch_size} is not 2 + a multiple of 4')
    except ValueError as error:
        print(f'seg_train: {error}', file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {'source': source.name, 'source_note': note, 'train_scenes': len(specs),
              'train_seeds': [s.seed for s in specs], 'models': {}}
    for modality in modalities:
        t0 = time.perf_counter()
        params = per_modality[modality]
        patches, targets, pixels = training.segment_training_set(
            samples, modality, params, config.patch_size)
        counts = {name: int((targets == k).sum())
                  for k, name in enumerate(('background', 'leaf', 'branch'))}
        print(f'{modality}: {len(targets)} segments {counts}', flush=True)

        def epoch_line(epoch, record, modality=modality):
            print(f'{modality} epoch {epoch}/{config.epochs}: loss {record["loss"]:.4f}, '
                  f'weighted accuracy {record["weighted_accuracy"]:.4f} '
                  f'({record["seconds"]:.1f} s)', flush=True)

        weights, history, _ = training.train_classifier(
            patches, targets, pixels, replace(config, modality=modality), epoch_line)
        meta = {'modality': modality, 'patch_size': config.patch_size,
                'planes': pt.plane_count(modality), 'segmentation': asdict(params),
                'training': {'source': source.name, 'scenes': len(specs),
                             'segments': int(len(targets)), 'epochs': config.epochs,
                             'seed': config.seed, 'final_loss': history[-1]['loss'],
                             'weighted_accuracy': history[-1]['weighted_accuracy']}}
        path = cnn.save_model(out_dir / f'{modality}.npz', weights, meta)
        model = cnn.load_model(path)
        report['models'][modality] = {
            'path': str(path), 'bytes': os.path.getsize(path),
            'parameters': model.parameter_count(), 'segments': int(len(targets)),
            'segment_classes': counts, 'segmentation': asdict(params),
            'final_loss': history[-1]['loss'],
            'weighted_accuracy': history[-1]['weighted_accuracy'],
            'seconds': time.perf_counter() - t0}
        print(f'{modality}: wrote {path} ({os.path.getsize(path)} bytes)', flush=True)
    report['seconds'] = time.perf_counter() - t_start
    print(json.dumps(report))
    return 0


if __name__ == '__main__':
    sys.exit(main())
