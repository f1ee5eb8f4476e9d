"""depth_eval: depth accuracy on the lab scenes, event structured light vs StereoSGBM.

For every lab scene (plane, branch, statue, wire_globe, wire_lamp) at 0.5 m and 1 m under
low and bright ambient light the virtual rig (portable, full physics, default noise model
and biases) renders one scan; ``core.pipeline`` turns its events into depth. In the same
run an OpenCV StereoSGBM baseline sees a rendered, rectified grey stereo pair of the same
scene with the same baseline length (``core.stereo_baseline``). Both are scored by
``core.metrics`` on the object (background wall excluded; ``*_full`` keys include it):
RMSE and Chamfer after ICP (Open3D), the same without alignment, fill rate, and the
thin-structure completeness (pixels within 1 cm). Chamfer = mean of the two directed mean
nearest-neighbour distances.

Ambient: ``low`` = 300 lx (the rig's indoor default), ``bright`` = 3000 lx (``--low-lux``,
``--bright-lux``). Writes ``OUT/depth_eval.md`` (tables shaped like the paper's Tables I and
II) and ``OUT/depth_eval.json``; prints the tables, then the JSON as the last line:
``{"scenes": [{name, distance_m, ambient, ambient_lux, rmse_cm, chamfer_cm,
rmse_unaligned_cm, fill_rate, wire_completeness, ..., baseline: {same keys}}], ...}``.
``--seeds``: every cell runs once per seed (default 0–4) — the seed draws the branch's
shape and every noise of the rig (threshold mismatch, jitter, shot noise) — and its row
holds the mean over the seeds of every metric (``per_seed``: each seed's ``rmse_cm``,
``fill_rate``, ``wire_completeness``); the summary compares the means (bright vs low of the
same cell) and also reports the worst single seed. One seed's figures move by up to 0.3 cm
on the branch at 1 m (its low-light RMSE reads 1.07–1.41 cm over seeds 0–4), so a single
seed cannot tell a bright-light loss from the draw.
``--quick``: plane and wire_globe at 0.5 m, low light only, seed 0 (for tests).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from evspec_depth.tools.common import add_depth_options, depth_config, fail, print_json

LAB_SCENES = ('plane', 'branch', 'statue', 'wire_globe', 'wire_lamp')
DISTANCES_M = (0.5, 1.0)
SEEDS = (0, 1, 2, 3, 4)
PER_SEED_KEYS = ('rmse_cm', 'fill_rate', 'wire_completeness')
KEYS = ('rmse_cm', 'chamfer_cm', 'rmse_unaligned_cm', 'chamfer_unaligned_cm',
        'depth_rmse_cm', 'fill_rate', 'wire_completeness')


def build_parser():
    parser = argparse.ArgumentParser(prog='depth_eval', description=__doc__.split('\n')[0])
    parser.add_argument('--calib', default='portable', help='calibration name or YAML path')
    parser.add_argument('--scenes', nargs='+', default=list(LAB_SCENES), choices=LAB_SCENES)
    parser.add_argument('--distances', nargs='+', type=float, default=list(DISTANCES_M))
    parser.add_argument('--ambient', nargs='+', default=['low', 'bright'],
                        choices=('low', 'bright'))
    parser.add_argument('--low-lux', type=float, default=300.0)
    parser.add_argument('--bright-lux', type=float, default=3000.0)
    parser.add_argument('--seeds', nargs='+', type=int, default=list(SEEDS),
                        help='scene + noise seeds; each row is their mean (default 0-4)')
    parser.add_argument('--seed', type=int, default=None,
                        help='one seed only (the same as --seeds SEED)')
    parser.add_argument('--no-baseline', action='store_true', help='skip StereoSGBM')
    parser.add_argument('--quick', action='store_true',
                        help='plane + wire_globe at 0.5 m, low light (tests)')
    parser.add_argument('--out', default='out/depth_eval', help='folder for the tables')
    add_depth_options(parser)
    return parser


def _object_mask(material, wall_id):
    return (material != 0) & (material != wall_id)


def evaluate_scene(estimator, calib, name, distance_m, ambient_lux, seed, baseline=True):
    """Metrics of one configuration: ``(ours, baseline_or_None, info)``."""
    from evspec_depth.core import metrics, stereo_baseline
    from evspec_driver.core import spectra
    from evspec_driver.core.scenes import make_scene
    from evspec_driver.core.virtual_rig import VirtualRig
    wall = spectra.material_id('wall')
    scene = make_scene(name, distance_m=distance_m, seed=seed)
    rig = VirtualRig(scene, calib, seed=seed, ambient_lux=ambient_lux, encode=False)
    frame = rig.frame()
    render = rig.render
    origin = int(frame.triggers['t'][0])
    result = estimator.depth_from_events(frame.events, origin)
    g = estimator.geometry
    objects = _object_mask(render.material_id, wall)
    ours = metrics.evaluate(result.depth, render.depth, render.points, render.normal,
                            g.ray_x, g.ray_y, render.lit & objects, scene.raycaster,
                            thin_mask=metrics.thin_structure_mask(objects))
    full = metrics.evaluate(result.depth, render.depth, render.points, render.normal,
                            g.ray_x, g.ray_y, render.lit, scene.raycaster, align=False)
    ours.update({f'{k}_full': full[k] for k in ('depth_rmse_cm', 'rmse_unaligned_cm',
                                                'fill_rate')})
    ours['depth_ms'] = result.ms['total']
    info = {'events': int(frame.events.size), 'readout_dropped':
            int(frame.stats['readout_dropped'])}
    base = None
    if baseline:
        stereo = stereo_baseline.stereo_baseline(scene, calib, ambient_lux, seed)
        left = stereo.left
        c = estimator.config
        depth = np.where((stereo.depth >= c.min_depth_m) & (stereo.depth <= c.max_depth_m),
                         stereo.depth, np.nan)     # the same valid range as ours
        objects = _object_mask(left.material, wall)
        base = metrics.evaluate(depth, left.depth, left.points, left.normals,
                                stereo.ray_x, stereo.ray_y, stereo.visible_both & objects,
                                scene.raycaster,
                                thin_mask=metrics.thin_structure_mask(objects))
        bfull = metrics.evaluate(depth, left.depth, left.points, left.normals,
                                 stereo.ray_x, stereo.ray_y, stereo.visible_both,
                                 scene.raycaster, align=False)
        base.update({f'{k}_full': bfull[k] for k in ('depth_rmse_cm', 'rmse_unaligned_cm',
                                                     'fill_rate')})
        base['depth_ms'] = stereo.ms
    return ours, base, info


def _mean_metrics(runs):
    """Mean over seeds of each numeric metric (over the seeds that have it; else as is)."""
    out = {}
    for key, first in runs[0].items():
        values = [r.get(key) for r in runs]
        numbers = [v for v in values if _is_number(v)]
        out[key] = float(np.mean(numbers)) if numbers else first
    return out


def _is_number(value):
    return isinstance(value, (int, float, np.integer, np.floating)) and \
        not isinstance(value, bool)


def _fmt(value, digits=2):
    if value is None:
        return '–'
    return f'{value:.{digits}f}'


def markdown_tables(rows):
    """Tables shaped like the paper's Table I (accuracy) and Table II (completeness)."""
    lines = []
    for ambient in dict.fromkeys(r['ambient'] for r in rows):
        sub = [r for r in rows if r['ambient'] == ambient]
        lux = sub[0]['ambient_lux']
        distances = list(dict.fromkeys(r['distance_m'] for r in sub))
        seeds = sub[0].get('seeds', [])
        over = f', mean of {len(seeds)} seeds' if len(seeds) > 1 else ''
        lines.append(f'### Table I — depth accuracy, {ambient} ambient ({lux:g} lx){over}')
        lines.append('')
        head = '| object | method | ' + ' | '.join(
            f'RMSE {d:g} m [cm] | Chamfer {d:g} m [cm] | RMSE unaligned {d:g} m [cm]'
            for d in distances) + ' |'
        lines += [head, '|' + '---|' * (2 + 3 * len(distances))]
        for name in dict.fromkeys(r['name'] for r in sub):
            for method, pick in (('events (ours)', lambda r: r),
                                 ('StereoSGBM', lambda r: r.get('baseline'))):
                cells = []
                for d in distances:
                    r = next((x for x in sub if x['name'] == name and x['distance_m'] == d),
                             None)
                    m = pick(r) if r else None
                    cells += [_fmt(m and m['rmse_cm']), _fmt(m and m['chamfer_cm']),
                              _fmt(m and m['rmse_unaligned_cm'])]
                lines.append(f'| {name} | {method} | ' + ' | '.join(cells) + ' |')
        lines.append('')
        lines.append(f'### Table II — fill rate and thin-structure completeness, {ambient} '
                     f'ambient ({lux:g} lx){over}')
        lines.append('')
        head = '| object | method | ' + ' | '.join(
            f'fill {d:g} m | thin complete {d:g} m' for d in distances) + ' |'
        lines += [head, '|' + '---|' * (2 + 2 * len(distances))]
        for name in dict.fromkeys(r['name'] for r in sub):
            for method, pick in (('events (ours)', lambda r: r),
                                 ('StereoSGBM', lambda r: r.get('baseline'))):
                cells = []
                for d in distances:
                    r = next((x for x in sub if x['name'] == name and x['distance_m'] == d),
                             None)
                    m = pick(r) if r else None
                    cells += [_fmt(m and m['fill_rate'], 3),
                              _fmt(m and m['wire_completeness'], 3)]
                lines.append(f'| {name} | {method} | ' + ' | '.join(cells) + ' |')
        lines.append('')
    return '\n'.join(lines)


def run(args):
    """Run every configuration; returns the JSON payload (and writes the tables)."""
    from evspec_depth.core.pipeline import DepthEstimator
    from evspec_driver.core.calibration import load_calibration
    if args.seed is not None:
        args.seeds = [args.seed]
    if args.quick:
        args.scenes, args.distances, args.ambient = ['plane', 'wire_globe'], [0.5], ['low']
        args.seeds = [0]
    calib = load_calibration(args.calib)
    estimator = DepthEstimator(calib, depth_config(args))
    lux = {'low': args.low_lux, 'bright': args.bright_lux}
    rows = []
    for ambient in args.ambient:
        for name in args.scenes:
            for d in args.distances:
                runs = []
                for seed in args.seeds:
                    t0 = time.perf_counter()
                    ours, base, info = evaluate_scene(estimator, calib, name, d, lux[ambient],
                                                      seed, not args.no_baseline)
                    runs.append((ours, base, info))
                    print(f'{name:10s} {d:.1f} m {ambient:6s} seed {seed}: rmse '
                          f'{_fmt(ours["rmse_cm"], 3)} cm (SGBM '
                          f'{_fmt(base and base["rmse_cm"], 3)}), chamfer '
                          f'{_fmt(ours["chamfer_cm"], 3)}, fill {_fmt(ours["fill_rate"], 3)}, '
                          f'thin {_fmt(ours["wire_completeness"], 3)} '
                          f'[{time.perf_counter() - t0:.1f} s]', flush=True)
                row = {'name': name, 'distance_m': d, 'ambient': ambient,
                       'ambient_lux': lux[ambient], 'seeds': list(args.seeds)}
                row.update(_mean_metrics([r[0] for r in runs]))
                row.update(_mean_metrics([r[2] for r in runs]))
                row['per_seed'] = {k: [r[0][k] for r in runs] for k in PER_SEED_KEYS}
                row['baseline'] = None if args.no_baseline else \
                    _mean_metrics([r[1] for r in runs])
                rows.append(row)
                if len(runs) > 1:
                    print(f'{name:10s} {d:.1f} m {ambient:6s} mean of {len(runs)}: rmse '
                          f'{_fmt(row["rmse_cm"], 3)} cm, fill {_fmt(row["fill_rate"], 3)}, '
                          f'thin {_fmt(row["wire_completeness"], 3)}', flush=True)
    summary = {}
    for ambient in args.ambient:
        sub = [r for r in rows if r['ambient'] == ambient]
        summary[ambient] = {
            'rmse_cm_max': max(r['rmse_cm'] for r in sub),
            'fill_rate_min': min(r['fill_rate'] for r in sub),
            'rmse_cm_max_single_seed': max(max(r['per_seed']['rmse_cm']) for r in sub),
            'fill_rate_min_single_seed': min(min(r['per_seed']['fill_rate']) for r in sub)}
    if 'low' in summary and 'bright' in summary:
        ratios, seed_ratios = [], []
        for r in rows:
            if r['ambient'] != 'bright':
                continue
            low = next(x for x in rows if x['ambient'] == 'low' and x['name'] == r['name']
                       and x['distance_m'] == r['distance_m'])
            ratios.append(r['rmse_cm'] / low['rmse_cm'] - 1.0)
            seed_ratios += [b / a - 1.0 for a, b in zip(low['per_seed']['rmse_cm'],
                                                        r['per_seed']['rmse_cm'])]
        summary['bright_rmse_change_max'] = max(ratios)
        summary['bright_rmse_change_max_single_seed'] = max(seed_ratios)
    tables = markdown_tables(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'depth_eval.md').write_text(tables + '\n')
    payload = {'scenes': rows, 'summary': summary, 'calibration': calib.name,
               'seeds': list(args.seeds), 'config': estimator.config.__dict__,
               'chamfer': 'mean of the two directed mean nearest-neighbour distances',
               'table': str(out / 'depth_eval.md')}
    (out / 'depth_eval.json').write_text(json.dumps(payload, default=_json_default,
                                                    indent=1))
    print(tables)
    return payload


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(type(value).__name__)


def main(argv=None):
    """Entry point of ``ros2 run evspec_depth depth_eval``."""
    args = build_parser().parse_args(argv)
    try:
        payload = run(args)
    except (ValueError, OSError) as error:
        return fail('depth_eval', str(error))
    print_json(payload)
    return 0


if __name__ == '__main__':
    sys.exit(main())
