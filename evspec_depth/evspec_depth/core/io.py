"""Depth outputs on disk: ``.npy`` depth, colour-mapped PNG, PLY point cloud (no ROS)."""

from pathlib import Path

import numpy as np


def depth_colormap(depth, min_m=None, max_m=None):
    """Colour-map a depth image (H, W) [m] → (H, W, 3) uint8 BGR (TURBO; NaN → black).

    The range defaults to the 1st–99th percentile of the valid depths.
    """
    import cv2
    depth = np.asarray(depth, np.float32)
    valid = np.isfinite(depth)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo = float(np.percentile(depth[valid], 1)) if min_m is None else float(min_m)
    hi = float(np.percentile(depth[valid], 99)) if max_m is None else float(max_m)
    hi = max(hi, lo + 1e-6)
    scaled = np.clip((depth - lo) / (hi - lo), 0, 1)
    grey = np.where(valid, 255 - np.round(scaled * 255), 0).astype(np.uint8)
    colour = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    out[valid] = colour[valid]
    return out


def write_depth_png(path, depth, min_m=None, max_m=None):
    """Write the colour-mapped depth as a PNG; returns the path."""
    import cv2
    path = Path(path)
    if not cv2.imwrite(str(path), depth_colormap(depth, min_m, max_m)):
        raise OSError(f'{path}: cannot write PNG')
    return path


def depth_points(depth, ray_x, ray_y):
    """Return the valid points (N, 3) float32 [m] of a depth image (rays at z = 1)."""
    depth = np.asarray(depth, np.float32)
    valid = np.isfinite(depth)
    z = depth[valid]
    return np.stack([z * ray_x[valid], z * ray_y[valid], z], axis=1).astype(np.float32)


def write_ply(path, points, colours=None):
    """Write points (N, 3) [m] (+ (N, 3) uint8 RGB colours) as a binary little-endian PLY."""
    path = Path(path)
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    props = ['property float x', 'property float y', 'property float z']
    if colours is not None:
        fields += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
        props += ['property uchar red', 'property uchar green', 'property uchar blue']
    records = np.empty(points.shape[0], np.dtype(fields))
    records['x'], records['y'], records['z'] = points[:, 0], points[:, 1], points[:, 2]
    if colours is not None:
        colours = np.asarray(colours, np.uint8).reshape(-1, 3)
        records['red'], records['green'], records['blue'] = colours.T
    header = '\n'.join(['ply', 'format binary_little_endian 1.0',
                        f'element vertex {points.shape[0]}', *props, 'end_header']) + '\n'
    with path.open('wb') as f:
        f.write(header.encode('ascii'))
        f.write(records.tobytes())
    return path


def read_ply(path):
    """Read a PLY written by :func:`write_ply` → points (N, 3) float32."""
    data = Path(path).read_bytes()
    end = data.index(b'end_header\n') + len(b'end_header\n')
    header = data[:end].decode('ascii').splitlines()
    count = int(next(line.split()[2] for line in header if line.startswith('element vertex')))
    names = [line.split()[2] for line in header if line.startswith('property')]
    kinds = [line.split()[1] for line in header if line.startswith('property')]
    dtype = np.dtype([(n, '<f4' if k == 'float' else 'u1') for n, k in zip(names, kinds)])
    records = np.frombuffer(data, dtype=dtype, count=count, offset=end)
    return np.stack([records['x'], records['y'], records['z']], axis=1)
