"""depth_report: depth images and clouds recorded in a bag → PNG, PLY and accuracy.

``depth_report --bag BAG --out DIR [--scene canopy --distance-m 0.8 --seed 0]`` reads the
recorded ``depth/image`` (sensor_msgs/Image 32FC1) and ``depth/points``
(sensor_msgs/PointCloud2) messages (``evspec_driver.core.bags``: BagReader +
deserialize), and writes for the last image of the bag

- ``DIR/depth.png``: colour-mapped depth (TURBO, black = none);
- ``DIR/cloud.ply``: the last recorded cloud's valid points [m] (binary PLY, + colours when
  the cloud has an ``rgb`` field), or the depth image's points when no cloud was recorded;
- ``DIR/depth_report.json``: the metrics below.

Metrics against the virtual rig's ground truth of ``--scene`` at ``--distance-m`` (same
rig and seed as the recording's driver): on every projector-lit pixel ``rmse_cm``
(per-pixel depth error), ``fill_rate``, plus the median over all recorded images and
``rmse_aligned_cm`` / ``chamfer_cm`` after ICP (``core.metrics``). The last stdout line
is that JSON.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from evspec_depth.tools.common import fail, print_json

IMAGE_TYPE = 'sensor_msgs/msg/Image'
CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'


def build_parser():
    parser = argparse.ArgumentParser(prog='depth_report', description=__doc__.split('\n')[0])
    parser.add_argument('--bag', required=True, help='rosbag2 folder')
    parser.add_argument('--out', required=True, help='output folder')
    parser.add_argument('--scene', default='canopy')
    parser.add_argument('--distance-m', type=float, default=0.8)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--calib', default='portable')
    parser.add_argument('--image-topic', default=None, help='default: the */depth/image topic')
    parser.add_argument('--points-topic', default=None,
                        help='default: the */depth/points topic')
    return parser


def _pick(topics, msgtype, suffix, wanted):
    names = [t.name for t in topics if t.msgtype == msgtype]
    if wanted:
        return wanted if wanted in names else None
    ends = [n for n in names if n.endswith(suffix)]
    return (ends or names or [None])[0]


def read_depth_bag(path, image_topic=None, points_topic=None):
    """Depth images (list of (H, W) float32) and the last cloud (structured) of a bag."""
    from evspec_depth import conversions as conv
    from evspec_driver.core.bags import BagReader, deserialize
    images, cloud = [], None
    with BagReader(path) as reader:
        topics = reader.topics()
        image_topic = _pick(topics, IMAGE_TYPE, 'depth/image', image_topic)
        points_topic = _pick(topics, CLOUD_TYPE, 'depth/points', points_topic)
        if image_topic is None:
            raise ValueError(f'{path}: no sensor_msgs/Image depth topic (topics: '
                             f'{", ".join(t.name for t in topics) or "none"})')
        wanted = [t for t in (image_topic, points_topic) if t]
        for topic, msgtype, _, cdr in reader.messages(topics=wanted):
            msg = deserialize(cdr, msgtype)
            if topic == image_topic and msg.encoding == '32FC1':
                images.append(np.array(conv.image_to_numpy(msg), np.float32))
            elif topic == points_topic:
                cloud = np.array(conv.pointcloud2_to_numpy(msg))
    if not images:
        raise ValueError(f'{path}: topic {image_topic} holds no 32FC1 depth image')
    return images, cloud, image_topic, points_topic


def run(args):
    """Write the report; returns the JSON payload."""
    from evspec_depth.core import io, metrics
    from evspec_depth.core.geometry import build_geometry
    from evspec_driver.core.calibration import load_calibration
    from evspec_driver.core.scenes import make_scene
    images, cloud, image_topic, points_topic = read_depth_bag(args.bag, args.image_topic,
                                                              args.points_topic)
    calib = load_calibration(args.calib)
    g = build_geometry(calib)
    depth = images[-1]
    if depth.shape != g.shape:
        raise ValueError(f'depth images are {depth.shape[1]}x{depth.shape[0]}, calibration '
                         f'{calib.name!r} is {g.width}x{g.height}')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_depth_png(out / 'depth.png', depth)
    if cloud is not None:
        flat = cloud.reshape(-1)
        pts = np.stack([flat['x'], flat['y'], flat['z']], axis=1)
        ok = np.all(np.isfinite(pts), axis=1)
        colours = None
        if 'rgb' in flat.dtype.names:
            packed = flat['rgb'][ok].view(np.uint32)
            colours = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255],
                               axis=1).astype(np.uint8)
        io.write_ply(out / 'cloud.ply', pts[ok], colours)
    else:
        io.write_ply(out / 'cloud.ply', io.depth_points(depth, g.ray_x, g.ray_y))
    scene = make_scene(args.scene, distance_m=args.distance_m, seed=args.seed)
    render = scene.render(calib)
    lit = render.lit & np.isfinite(render.depth)
    per_image = []
    for d in images:
        have = lit & np.isfinite(d)
        err = d[have] - render.depth[have]
        per_image.append((float(100 * np.sqrt(np.mean(err ** 2))) if err.size else None,
                          float(np.count_nonzero(have) / max(np.count_nonzero(lit), 1))))
    last = metrics.evaluate(depth, render.depth, render.points, render.normal, g.ray_x,
                            g.ray_y, lit, scene.raycaster)
    rmses = [r for r, _ in per_image if r is not None]
    payload = {
        'images': len(images), 'image_topic': image_topic, 'points_topic': points_topic,
        'scene': args.scene, 'distance_m': args.distance_m, 'seed': args.seed,
        'rmse_cm': per_image[-1][0], 'fill_rate': per_image[-1][1],
        'rmse_cm_median': float(np.median(rmses)) if rmses else None,
        'fill_rate_median': float(np.median([f for _, f in per_image])),
        'rmse_aligned_cm': last['rmse_cm'], 'chamfer_cm': last['chamfer_cm'],
        'depth_png': str(out / 'depth.png'), 'cloud_ply': str(out / 'cloud.ply'),
        'out': str(out)}
    import json
    (out / 'depth_report.json').write_text(json.dumps(payload, indent=1))
    return payload


def main(argv=None):
    """Entry point of ``ros2 run evspec_depth depth_report``."""
    args = build_parser().parse_args(argv)
    try:
        payload = run(args)
    except (ValueError, OSError) as error:
        return fail('depth_report', str(error))
    print(f'depth_report: {payload["images"]} depth images, rmse {payload["rmse_cm"]} cm, '
          f'fill {payload["fill_rate"]:.3f} -> {payload["out"]}')
    print_json(payload)
    return 0


if __name__ == '__main__':
    sys.exit(main())
