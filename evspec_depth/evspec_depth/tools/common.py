"""Helpers shared by the evspec_depth tools: JSON, percentiles, options, bag ground truth."""

import json
import sys

import numpy as np


class UsageError(ValueError):
    """A command-line value that cannot be used (reported with the option's name)."""


def print_json(payload):
    """Print ``payload`` as the one JSON object on the last stdout line."""
    print(json.dumps(payload, default=_jsonable, sort_keys=False), flush=True)


def _jsonable(value):
    if isinstance(value, (np.floating,)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    raise TypeError(f'not JSON serialisable: {type(value).__name__}')


def percentile(values, q):
    """Linear-interpolated percentile of a list (None if empty)."""
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else None


def add_depth_options(parser):
    """Add the DepthConfig options every tool shares."""
    from evspec_depth.core.pipeline import DepthConfig
    from evspec_depth.core.time_map import TIME_STATISTICS
    parser.add_argument('--statistic', default='first', choices=TIME_STATISTICS,
                        help='per-pixel scan time from its ON events (default first)')
    parser.add_argument('--no-refine', action='store_true', help='integer lines only')
    lateral = DepthConfig.refine_lateral_px
    parser.add_argument('--refine-lateral-px', type=int, default=lateral,
                        help='average the sub-line fit over this many columns either side '
                             f'on the pixel\'s surface (0 = off; default {lateral})')
    lateral_lines = DepthConfig.refine_lateral_lines
    parser.add_argument('--refine-lateral-lines', type=float, default=lateral_lines,
                        help='row neighbours within this many lines are averaged '
                             f'(default {lateral_lines})')
    parser.add_argument('--no-outlier-filter', action='store_true',
                        help='keep pixels no neighbour agrees with')
    parser.add_argument('--no-envelope', action='store_true',
                        help='no lower-envelope re-decode (faster; dark grazing flanks '
                             'stay lines too late)')
    radius = DepthConfig.envelope_radius_px
    parser.add_argument('--envelope-radius-px', type=int, default=radius,
                        help=f'neighbourhood of the lower envelope [px] (default {radius})')
    parser.add_argument('--no-envelope-near', action='store_true',
                        help='no near rule in the envelope (thin objects\' dark pixels only '
                             '1.0-1.2 lines too late stay)')
    parser.add_argument('--no-envelope-surface-gate', action='store_true',
                        help='the envelope\'s latency-law gate from the pixel\'s own '
                             'latency only (dark edge pixels the decode left at a small '
                             'excess stay lines too late)')
    passes = DepthConfig.envelope_passes
    parser.add_argument('--envelope-passes', type=int, default=passes,
                        help=f'Jacobi passes of the lower envelope (default {passes})')
    parser.add_argument('--no-envelope-edge-screen', action='store_true',
                        help='the envelope visits edge pixels only where a neighbour shows '
                             'them 1.2 lines above their surface, as every other pixel')
    parser.add_argument('--no-layer-split', action='store_true',
                        help='one latency per block (faster; thin objects in front of a '
                             'wall get the wall\'s latency)')
    parser.add_argument('--no-layer-surfaces', action='store_true',
                        help='decide each layer block\'s latency alone (the floor rule) '
                             'instead of per connected layer surface')
    parser.add_argument('--no-layer-extend', action='store_true',
                        help='no layer lent to adjacent blocks (1-2 px twigs in blocks '
                             'without a layer of their own keep the wall\'s latency)')
    parser.add_argument('--reflectance-max', type=float, default=1.0,
                        help='brightest surface vs a 99 %% panel (latency floor)')
    parser.add_argument('--no-pixel-floor', action='store_true',
                        help='no per-pixel latency floor after the decode (pixels whose '
                             'time is a pass too late for the field stay a line too far)')
    tolerance = DepthConfig.pixel_floor_tolerance_us
    parser.add_argument('--pixel-floor-tolerance-us', type=float, default=tolerance,
                        help=f'µs below the floor a pixel may fire (default {tolerance})')
    surface = DepthConfig.surface_support_lines
    parser.add_argument('--surface-support-lines', type=float, default=surface,
                        help='outlier filter: neighbours within this many lines of the '
                             f'pixel\'s surface (0 = off; default {surface})')
    parser.add_argument('--backend', choices=('numba', 'numpy'), default=None,
                        help='depth kernels (default: numba when installed)')


def depth_config(args, **overrides):
    """Build the DepthConfig of the shared options."""
    from evspec_depth.core.pipeline import DepthConfig
    values = dict(time_statistic=args.statistic, refine=not args.no_refine,
                  refine_lateral_px=getattr(args, 'refine_lateral_px',
                                            DepthConfig.refine_lateral_px),
                  refine_lateral_lines=getattr(args, 'refine_lateral_lines',
                                               DepthConfig.refine_lateral_lines),
                  outlier_filter=not args.no_outlier_filter,
                  envelope=not getattr(args, 'no_envelope', False),
                  envelope_radius_px=getattr(args, 'envelope_radius_px',
                                             DepthConfig.envelope_radius_px),
                  envelope_near=not getattr(args, 'no_envelope_near', False),
                  envelope_surface_gate=not getattr(args, 'no_envelope_surface_gate', False),
                  envelope_edge_screen=not getattr(args, 'no_envelope_edge_screen', False),
                  envelope_passes=getattr(args, 'envelope_passes', DepthConfig.envelope_passes),
                  layer_split=not getattr(args, 'no_layer_split', False),
                  layer_surfaces=not getattr(args, 'no_layer_surfaces', False),
                  layer_extend=not getattr(args, 'no_layer_extend', False),
                  pixel_floor=not getattr(args, 'no_pixel_floor', False),
                  pixel_floor_tolerance_us=getattr(args, 'pixel_floor_tolerance_us',
                                                   DepthConfig.pixel_floor_tolerance_us),
                  surface_support_lines=getattr(args, 'surface_support_lines',
                                                DepthConfig.surface_support_lines),
                  reflectance_max=args.reflectance_max, backend=args.backend)
    values.update(overrides)
    return DepthConfig(**values).validated()


def fail(program, message, code=2):
    """Print ``program: message`` on stderr and return ``code``."""
    print(f'{program}: {message}', file=sys.stderr)
    return code


GROUND_TRUTH_TOPICS = ('/ground_truth/depth', '/ground_truth/labels', '/ground_truth/lit')


def bag_ground_truth(path):
    """Ground-truth images a bag carries (the sample bags in ``bags/``), or {} if none.

    Returns ``{'depth': (H, W) float32 [m], 'labels': (H, W) uint8 (0 background, 1 leaf,
    2 branch), 'lit': (H, W) bool}`` for the topics present (the first message of each).
    """
    from evspec_depth.conversions import image_to_numpy
    from evspec_driver.core.bags import BagReader, deserialize
    truth = {}
    with BagReader(path) as reader:
        names = [t.name for t in reader.topics()
                 if t.name in GROUND_TRUTH_TOPICS and t.msgtype == 'sensor_msgs/msg/Image']
        if not names:
            return truth            # (an empty topic list would read every topic)
        for topic, msgtype, _, cdr in reader.messages(topics=names):
            key = topic.rsplit('/', 1)[-1]
            if key not in truth:
                truth[key] = np.array(image_to_numpy(deserialize(cdr, msgtype)))
    if 'lit' in truth:
        truth['lit'] = truth['lit'] > 0
    return truth


def truth_mask(truth):
    """Pixels that should have depth: lit, with finite truth, on an object when labelled."""
    depth = truth['depth']
    mask = np.isfinite(depth) & truth.get('lit', True)
    if 'labels' in truth:
        mask &= truth['labels'] > 0
    return mask
