"""Helpers shared by the evspec_depth tools: JSON output, percentiles, config options."""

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
    from evspec_depth.core.time_map import TIME_STATISTICS
    parser.add_argument('--statistic', default='first', choices=TIME_STATISTICS,
                        help='per-pixel scan time from its ON events (default first)')
    parser.add_argument('--no-refine', action='store_true', help='integer lines only')
    parser.add_argument('--no-outlier-filter', action='store_true',
                        help='keep pixels no neighbour agrees with')
    parser.add_argument('--reflectance-max', type=float, default=1.0,
                        help='brightest surface vs a 99 %% panel (latency floor)')
    parser.add_argument('--backend', choices=('numba', 'numpy'), default=None,
                        help='depth kernels (default: numba when installed)')


def depth_config(args, **overrides):
    """Build the DepthConfig of the shared options."""
    from evspec_depth.core.pipeline import DepthConfig
    values = dict(time_statistic=args.statistic, refine=not args.no_refine,
                  outlier_filter=not args.no_outlier_filter,
                  reflectance_max=args.reflectance_max, backend=args.backend)
    values.update(overrides)
    return DepthConfig(**values).validated()


def fail(program, message, code=2):
    """Print ``program: message`` on stderr and return ``code``."""
    print(f'{program}: {message}', file=sys.stderr)
    return code
