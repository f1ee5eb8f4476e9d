"""spectral_report: write the RGB image (and cube figures) of a recorded spectral sweep.

Reads a rosbag2 bag holding ``spectral/rgb`` (sensor_msgs/Image rgb8) and/or
``spectral/cube`` (evspec_msgs/MultispectralCube) — e.g. recorded from spectral_node — and
writes ``OUT/rgb.png`` from the last RGB image (or, without one, from the cube's R, G, B
bands). With ``--chart`` (the scene was the virtual colour chart) it also scores the last
cube: mean CIE 1976 ΔE over the 24 patches (D65, CIE 1931 2°). Last stdout line: JSON.
"""

import argparse
import json
import sys
from pathlib import Path


def _last(reader, topic_suffix, msgtype):
    from evspec_driver.core.bags import deserialize
    found = None
    for topic, kind, _, cdr in reader.messages():
        if kind == msgtype and topic.endswith(topic_suffix):
            found = deserialize(cdr, kind)
    return found


def main(argv=None):
    """Entry point of ``ros2 run evspec_spectral spectral_report``."""
    parser = argparse.ArgumentParser(prog='spectral_report',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--rgb-bag', required=True, metavar='BAG',
                        help='bag folder with spectral/rgb and/or spectral/cube')
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder')
    parser.add_argument('--chart', action='store_true',
                        help='the scene is the virtual colour chart: report its ΔE')
    parser.add_argument('--rig', default='portable', help='rig calibration (for --chart)')
    parser.add_argument('--distance', type=float, default=0.6,
                        help='chart distance [m] (for --chart)')
    args = parser.parse_args(argv)

    import warnings

    import numpy as np

    from evspec_driver.core.bags import BagError, BagReader
    warnings.filterwarnings('ignore')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        with BagReader(args.rgb_bag) as reader:
            image = _last(reader, 'spectral/rgb', 'sensor_msgs/msg/Image')
        with BagReader(args.rgb_bag) as reader:
            cube_msg = _last(reader, 'spectral/cube', 'evspec_msgs/msg/MultispectralCube')
    except BagError as error:
        print(f'spectral_report: {error}', file=sys.stderr)
        return 2
    summary = {'bag': args.rgb_bag, 'rgb_png': None, 'cube': None}
    cube = None
    if cube_msg is not None:
        from evspec_spectral.conversions import cube_from_msg
        cube = cube_from_msg(cube_msg)
        summary['cube'] = {'bands': list(cube.band_names), 'height': cube.height,
                           'width': cube.width, 'method': cube.method_name,
                           'sweep_bias': cube.sweep_bias, 'reference': cube.reference,
                           'capture_duration_s': round(cube.capture_duration_s, 3)}
    rgb = None
    if image is not None:
        from evspec_spectral.conversions import rgb_from_image
        rgb = np.array(rgb_from_image(image))
    elif cube is not None:
        from evspec_spectral.core.chart import rgb_band_indices
        from evspec_spectral.core.cube import srgb8
        picks = rgb_band_indices(cube.wavelengths_nm)
        if picks is not None:
            rgb = srgb8(cube, picks)
    if rgb is not None:
        from PIL import Image
        path = out / 'rgb.png'
        Image.fromarray(rgb).save(path)
        summary['rgb_png'] = str(path)
        print(f'wrote {path} ({rgb.shape[1]}x{rgb.shape[0]})')
    if args.chart:
        if cube is None:
            print('spectral_report: --chart needs a spectral/cube in the bag', file=sys.stderr)
            return 2
        from evspec_spectral.core.chart import chart_delta_e_from_cube
        scores = chart_delta_e_from_cube(cube.reflectance, cube.wavelengths_nm, args.rig,
                                         args.distance, bandwidths_nm=cube.bandwidths_nm,
                                         band_names=cube.band_names)
        summary['chart_delta_e'] = {'as_published': round(scores['raw'], 2),
                                    'wb_refit': round(scores['wb'], 2),
                                    'curve_refit': round(scores['curve'], 2)}
        print(f'chart ΔE (CIE 1976, D65, 2°): {summary["chart_delta_e"]}')
    if rgb is None and cube is None:
        print(f'spectral_report: {args.rgb_bag}: no spectral/rgb or spectral/cube message',
              file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
