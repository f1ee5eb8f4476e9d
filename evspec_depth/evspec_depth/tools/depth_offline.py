"""depth_offline: depth of every scan of a RAW / DAT file or a bag, without a ROS graph.

``depth_offline --calib C --input FILE --out DIR`` runs the depth_node's scan assembly and
depth (``core.stream``) over the recording and writes per scan

- ``DIR/depth_NNNN.npy``: (H, W) float32 depth [m], NaN = none;
- ``DIR/depth_NNNN.png``: colour-mapped depth (TURBO, near = red; black = none);
- ``DIR/depth_NNNN.ply``: binary PLY of the valid points [m], camera optical frame.

The last stdout line is JSON ``{"scans", "out", "fill_rate_median", "depth_ms_median",
"counters", "readout"}`` (``readout``: ``busy_ms``, ``longest_busy_us``,
``saturated_runs`` of :class:`~evspec_depth.core.readout.ReadoutMonitor` over the whole
recording: a run ≥ 1 ms at the sensor's readout limit delays events), plus
``"vs_ground_truth"`` when the input is a bag with ``/ground_truth/depth`` (the sample
bags): medians over the scans of
:func:`~evspec_depth.core.metrics.pixel_depth_errors` on the lit object pixels (labels > 0
when the bag has labels). Exit 2 on an unreadable input or a calibration that does not fit
it.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from evspec_depth.tools.common import add_depth_options, depth_config, fail, print_json
from evspec_driver.core import memory


def build_parser():
    parser = argparse.ArgumentParser(prog='depth_offline', description=__doc__.split('\n')[0])
    parser.add_argument('--calib', default='portable', help='calibration name or YAML path')
    parser.add_argument('--input', required=True, help='RAW / DAT file or rosbag2 bag')
    parser.add_argument('--out', required=True, help='output folder (created)')
    parser.add_argument('--max-scans', type=int, default=0, help='stop after N scans (0 = all)')
    parser.add_argument('--no-triggers', action='store_true',
                        help='cut scans at blanking gaps, ignore EXT_TRIGGER edges')
    parser.add_argument('--nominal-depth-m', type=float, default=1.0,
                        help='trigger-less start-up: depth of the first lit row [m]')
    parser.add_argument('--no-png', action='store_true', help='skip the PNGs')
    parser.add_argument('--no-ply', action='store_true', help='skip the PLYs')
    parser.add_argument('--event-topic', default=None, help='bag: EventPacket topic')
    add_depth_options(parser)
    return parser


def run(args):
    """Process the recording; returns the JSON payload."""
    from evspec_depth.core import io
    from evspec_depth.core.metrics import pixel_depth_errors
    from evspec_depth.core.readout import ReadoutMonitor
    from evspec_depth.core.recordings import is_bag, iter_recording, recording_geometry
    from evspec_depth.tools.common import bag_ground_truth, truth_mask
    from evspec_depth.core.stream import DepthStream
    from evspec_driver.core.calibration import load_calibration
    calib = load_calibration(args.calib)
    size = recording_geometry(args.input)
    cam = calib.camera
    if size is not None and size != (cam.width, cam.height):
        raise ValueError(f'{args.input} is {size[0]}x{size[1]}, calibration '
                         f'{calib.name!r} is {cam.width}x{cam.height}')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stream = DepthStream(calib, depth_config(args), use_triggers=not args.no_triggers,
                         nominal_depth_m=args.nominal_depth_m)
    g = stream.estimator.geometry
    truth = bag_ground_truth(args.input) if is_bag(args.input) else {}
    truth_pixels = truth_mask(truth) if 'depth' in truth else None
    if truth_pixels is not None and truth_pixels.shape != g.shape:
        truth_pixels = None          # recorded for another sensor size: no scores
    written, fills, times, scores = 0, [], [], []

    def save(items):
        nonlocal written
        for item in items:
            if item.result is None:
                continue
            if args.max_scans and written >= args.max_scans:
                return True
            depth = item.result.depth
            stem = out / f'depth_{written:04d}'
            np.save(f'{stem}.npy', depth)
            if not args.no_png:
                io.write_depth_png(f'{stem}.png', depth)
            if not args.no_ply:
                io.write_ply(f'{stem}.ply', io.depth_points(depth, g.ray_x, g.ray_y))
            lit = item.result.stats['pixels_with_events']
            fills.append(item.result.stats['valid'] / lit if lit else 0.0)
            times.append(item.result.ms['total'])
            if truth_pixels is not None:
                scores.append(pixel_depth_errors(depth, truth['depth'], truth_pixels))
            written += 1
        return bool(args.max_scans and written >= args.max_scans)

    readout = ReadoutMonitor()
    done = False
    for chunk in iter_recording(args.input, cam.width, cam.height, args.event_topic):
        readout.add(chunk.events['t'])
        for t_us, mode, power in chunk.states:
            stream.timeline.add(t_us, mode, power)
        if save(stream.process(chunk.events, chunk.triggers)):
            done = True
            break
    if not done:
        save(stream.flush())
    payload = {'scans': written, 'out': str(out),
               'fill_rate_median': float(np.median(fills)) if fills else None,
               'depth_ms_median': float(np.median(times)) if times else None,
               'counters': stream.assembler.counters,
               'readout': {'busy_ms': readout.busy_us / 1e3,
                           'longest_busy_us': readout.longest_run_us,
                           'saturated_runs': readout.saturated_runs}}
    if scores:
        payload['vs_ground_truth'] = {
            key: (float(np.median(values)) if all(v is not None for v in values) else None)
            for key in scores[0] for values in [[s[key] for s in scores]]}
    return payload


def main(argv=None):
    """Entry point of ``ros2 run evspec_depth depth_offline``."""
    args = build_parser().parse_args(argv)
    memory.retain_freed_memory()        # as the nodes: each scan's buffers reuse the heap
    t0 = time.perf_counter()
    try:
        payload = run(args)
    except (ValueError, OSError) as error:
        return fail('depth_offline', str(error))
    payload['wall_s'] = round(time.perf_counter() - t0, 3)
    print(f'depth_offline: {payload["scans"]} scans -> {payload["out"]}')
    print_json(payload)
    return 0


if __name__ == '__main__':
    sys.exit(main())
