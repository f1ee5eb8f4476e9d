"""spectral_eval: colour chart ΔE, projected-image RMSE and lab material spectra (virtual rig).

One run, three experiments (details in evspec_spectral/README.md):

1. colour chart (portable rig, R/G/B lasers): mean CIE 1976 ΔE*ab over the 24 ColorChecker
   patches (D65, CIE 1931 2°; bands as linear sRGB), raw / white-balanced / curve, for the
   threshold sweep, the adaptive sweep, event counting and the ideal bound, with capture
   time (sensor time of the flashes) and flash count;
2. projected images (scikit-image samples) on a white target: per-channel RMSE (0–255);
3. lab materials (six 650–850 nm bands): normalised spectra vs ground truth.

Human-readable Markdown tables first; the last stdout line is one JSON object
``{chart: {...}, images: {...}, materials: {...}, ...}``. ``--calibration-out DIR`` writes
the fitted colour calibration (YAML) and its flat-field reference (.npz) for spectral_node.
"""

import argparse
import json
import sys
import time
import warnings


def _table(rows, header):
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(str(c) for c in row) + ' |' for row in rows]
    return '\n'.join(lines)


def main(argv=None):
    """Entry point of ``ros2 run evspec_spectral spectral_eval``."""
    parser = argparse.ArgumentParser(prog='spectral_eval',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='small ROIs, fewer steps and images (a smoke run, ~2 min)')
    parser.add_argument('--only', nargs='+', choices=('chart', 'images', 'materials'),
                        default=('chart', 'images', 'materials'), help='experiments to run')
    parser.add_argument('--seed', type=int, default=1, help='virtual rig seed')
    parser.add_argument('--calibration-out', metavar='DIR', default=None,
                        help='write colour_calibration.yaml + reference .npz here')
    args = parser.parse_args(argv)
    warnings.filterwarnings('ignore')

    from dataclasses import replace
    from pathlib import Path

    from evspec_driver.core import scenes
    from evspec_spectral.core import evaluation as ev

    config = ev.EvalConfig.quick() if args.quick else ev.EvalConfig()
    config = replace(config, seed=args.seed)
    log = (lambda text: print(text, flush=True))
    t0 = time.perf_counter()
    result = {'quick': bool(args.quick), 'seed': args.seed,
              'conventions': {'patches': 'ColorChecker Classic 1-24 (N. Ohta spectra)',
                              'illuminant': 'D65', 'observer': 'CIE 1931 2 degree',
                              'delta_e': 'CIE 1976, mean over 24 patches',
                              'estimate': 'R/G/B band reflectance as linear sRGB'}}
    cache = {'color_chart': scenes.make_scene('color_chart', distance_m=0.6),
             'white': scenes.make_scene('plane', distance_m=0.6, material='reference_99')}
    colour_cal = reference = counting_cal = counting_level = None
    if 'chart' in args.only or 'images' in args.only:
        log('## colour chart (portable rig)')
        chart, colour_cal, reference, counting_cal, counting_level = \
            ev.chart_experiment(config, cache, log)
        result['chart'] = chart
        rows = [[name, chart[name]['raw'], chart[name]['wb'], chart[name]['curve'],
                 chart[name]['capture_s'], chart[name]['flashes']]
                for name in ('threshold', 'adaptive', 'threshold_same_flashes', 'counting',
                             'counting_default_biases', 'ideal')]
        print(_table(rows, ['method', 'ΔE raw', 'ΔE wb', 'ΔE curve', 'capture [s]',
                            'flashes']))
        rows = [[bias, v['raw'], v['wb'], v['curve'], v['capture_s']]
                for bias, v in chart['by_sweep_bias'].items()]
        print(_table(rows, ['swept bias', 'ΔE raw', 'ΔE wb', 'ΔE curve', 'capture [s]']))
        if args.calibration_out:
            folder = Path(args.calibration_out)
            folder.mkdir(parents=True, exist_ok=True)
            reference.save(folder / 'portable_reference_bias_pr.npz')
            colour_cal.reference_file = 'portable_reference_bias_pr.npz'
            colour_cal.save(folder / 'colour_calibration.yaml')
            result['calibration_file'] = str(folder / 'colour_calibration.yaml')
            log(f'wrote {folder / "colour_calibration.yaml"}')
    if 'images' in args.only:
        log('## projected images (white target, portable rig)')
        images = ev.image_experiment(config, cache, reference, colour_cal, counting_cal,
                                     counting_level, log)
        result['images'] = images
        rows = []
        for name in config.images:
            for method in ('threshold', 'counting'):
                entry = images[name][method]
                rows.append([name, method] + [entry[s]['mean'] for s in ('raw', 'wb', 'curve')]
                            + [entry['raw']['per_channel'], entry['capture_s']])
        print(_table(rows, ['image', 'method', 'RMSE raw', 'RMSE wb', 'RMSE curve',
                            'raw R/G/B', 'capture [s]']))
    if 'materials' in args.only:
        log('## lab materials (six 650-850 nm bands)')
        materials, summary, _ = ev.materials_experiment(config, log)
        result['materials'] = materials
        result['materials_summary'] = summary
        rows = [[name, v['mae'], v['max_err'], v['raw_mae'], v['spectrum'], v['truth']]
                for name, v in materials.items()]
        print(_table(rows, ['material', 'MAE', 'max err', 'MAE raw', 'recovered', 'truth']))
        print(f'capture per band per tile: {summary["capture_s_per_band_per_tile"]} s; '
              f'leaf red edge: {summary.get("leaf_red_edge")}')
    result['elapsed_s'] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
