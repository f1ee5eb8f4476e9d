"""driver_bench: speed of the event codecs and of the virtual rig, on one core.

Measures (medians unless named ``_p95``):

- ``evt3_decode_mev_s`` / ``evt3_encode_mev_s``: the codec on the synthetic VGA laser-scan
  stream of :mod:`core.codec_bench` [million events/s]; ``evt3_decode_mev_s_real_sample``
  / ``evt2_decode_mev_s_real_sample`` on the real Prophesee samples in
  ``../shared/data/prophesee`` when present (else null);
- ``rig_frame_ms`` / ``rig_frame_ms_p95``: one simulated VGA portable-rig frame, full
  physics, EVT3 encoded, the scene render cached [ms]; ``rig_sim_ms`` / ``rig_encode_ms``
  its two parts; ``events_per_frame``; ``rig_encode_mev_s`` the encoder on the rig's own
  stream; ``render_ms`` the one-off ray cast; ``static_build_ms`` the one-off per-state
  event template; ``rig_frame_ms_numpy`` the same frame with the numpy fallback;
- ``physics``: the configuration used (biases, projector, ambient, parameters, switches).

The last stdout line is one JSON object.
"""

import argparse
import json
import os
import statistics
import sys
import time


def _percentile(values, q):
    s = sorted(values)
    if not s:
        return None
    k = (len(s) - 1) * q / 100.0
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def bench_rig(scene_name, rig_name, frames, warmup, backend, seed=0):
    """Time ``frames`` rig frames after ``warmup``; returns a dict of medians / p95."""
    from evspec_driver.core import scenes
    from evspec_driver.core.virtual_rig import VirtualRig

    scene = scenes.make_scene(scene_name, seed=seed)
    t0 = time.perf_counter()
    rig = VirtualRig(scene, rig_name, seed=seed, backend=backend)
    setup_ms = 1e3 * (time.perf_counter() - t0)
    render_ms = rig.render.render_ms
    frame_ms, sim_ms, enc_ms, counts, dropped = [], [], [], [], []
    build_ms = 0.0
    for k in range(warmup + frames):
        t = time.perf_counter()
        f = rig.frame()
        dt = 1e3 * (time.perf_counter() - t)
        build_ms += f.stats['static_build_ms']
        if k < warmup:
            continue
        frame_ms.append(dt - f.stats['static_build_ms'])
        sim_ms.append(f.stats['sim_ms'] - f.stats['static_build_ms'])
        enc_ms.append(f.stats['encode_ms'])
        counts.append(f.stats['events'])
        dropped.append(f.stats['readout_dropped'])
    med_events = statistics.median(counts)
    med_enc = statistics.median(enc_ms)
    return {
        'scene': scene_name, 'rig': rig_name, 'backend': backend or 'default',
        'frames': frames, 'rig_frame_ms': statistics.median(frame_ms),
        'rig_frame_ms_p95': _percentile(frame_ms, 95),
        'rig_sim_ms': statistics.median(sim_ms), 'rig_encode_ms': med_enc,
        'rig_encode_mev_s': med_events / med_enc / 1e3 if med_enc > 0 else None,
        'events_per_frame': med_events, 'readout_dropped_per_frame': statistics.median(dropped),
        'lit_pixels': int(rig.describe()['lit_pixels']),
        'render_ms': render_ms, 'static_build_ms': build_ms, 'setup_ms': setup_ms,
        'physics': rig.describe(),
    }


def build_parser():
    """Return the argument parser of driver_bench."""
    p = argparse.ArgumentParser(prog='driver_bench',
                                description='Codec and virtual-rig speed (last line: JSON).')
    p.add_argument('--scene', default='plane', help='scene of the rig benchmark')
    p.add_argument('--extra-scenes', default='canopy,color_chart',
                   help='comma-separated further scenes timed with the default backend')
    p.add_argument('--rig', default='portable', help='calibration of the rig benchmark')
    p.add_argument('--frames', type=int, default=30, help='timed rig frames')
    p.add_argument('--warmup', type=int, default=3, help='untimed first frames')
    p.add_argument('--numpy-frames', type=int, default=5,
                   help='timed frames with the numpy fallback (0 = skip)')
    p.add_argument('--codec-frames', type=int, default=6, help='synthetic codec frames')
    p.add_argument('--repeats', type=int, default=5, help='codec timing repeats')
    p.add_argument('--skip-codec', action='store_true', help='only the rig benchmark')
    return p


def main(argv=None):
    """Console entry point: print human-readable lines, then one JSON object."""
    args = build_parser().parse_args(argv)
    result = {'cpu_count': os.cpu_count()}
    try:
        import numba
        result['numba'] = numba.__version__
    except ImportError:
        result['numba'] = None
    if not args.skip_codec:
        from evspec_driver.core import codec_bench
        codec = codec_bench.benchmark_codecs(frames=args.codec_frames, repeats=args.repeats)
        result.update(codec)
        print(f"codec: EVT3 decode {codec['evt3_decode_mev_s']:.1f} Mev/s, encode "
              f"{codec['evt3_encode_mev_s']:.1f} Mev/s (synthetic)", flush=True)
    else:
        result.update({'evt3_decode_mev_s': None, 'evt3_encode_mev_s': None,
                       'evt3_decode_mev_s_real_sample': None,
                       'evt2_decode_mev_s_real_sample': None})
    main_run = bench_rig(args.scene, args.rig, args.frames, args.warmup, None)
    physics = main_run.pop('physics')
    result.update({k: main_run[k] for k in (
        'rig_frame_ms', 'rig_frame_ms_p95', 'rig_sim_ms', 'rig_encode_ms', 'rig_encode_mev_s',
        'events_per_frame', 'readout_dropped_per_frame', 'lit_pixels', 'render_ms',
        'static_build_ms')})
    result['rig_scene'] = args.scene
    result['rig'] = args.rig
    print(f"rig {args.scene}: {main_run['rig_frame_ms']:.2f} ms/frame median "
          f"(p95 {main_run['rig_frame_ms_p95']:.2f}; sim {main_run['rig_sim_ms']:.2f} + encode "
          f"{main_run['rig_encode_ms']:.2f}), {main_run['events_per_frame']:.0f} events/frame",
          flush=True)
    if args.numpy_frames > 0:
        np_run = bench_rig(args.scene, args.rig, args.numpy_frames, 1, 'numpy')
        result['rig_frame_ms_numpy'] = np_run['rig_frame_ms']
        result['rig_sim_ms_numpy'] = np_run['rig_sim_ms']
        result['rig_encode_ms_numpy'] = np_run['rig_encode_ms']
        print(f"rig {args.scene} numpy fallback: {np_run['rig_frame_ms']:.2f} ms/frame",
              flush=True)
    scenes_out = {}
    for name in [s for s in args.extra_scenes.split(',') if s.strip()]:
        run = bench_rig(name.strip(), args.rig, max(5, args.frames // 3), args.warmup, None)
        run.pop('physics')
        scenes_out[name] = {k: run[k] for k in ('rig_frame_ms', 'rig_frame_ms_p95', 'rig_sim_ms',
                                                'rig_encode_ms', 'events_per_frame',
                                                'readout_dropped_per_frame', 'lit_pixels',
                                                'render_ms')}
        print(f"rig {name}: {run['rig_frame_ms']:.2f} ms/frame, "
              f"{run['events_per_frame']:.0f} events/frame", flush=True)
    result['scenes'] = scenes_out
    result['physics'] = {k: physics[k] for k in ('rig', 'width', 'height', 'ambient_lux',
                                                 'biases', 'projector', 'pixel_params',
                                                 'switches', 'illumination')}
    print(json.dumps(result), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
