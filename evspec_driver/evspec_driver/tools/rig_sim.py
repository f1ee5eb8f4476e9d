"""rig_sim: render a scene with the virtual rig to an EVT 3.0 RAW file plus ground truth.

``rig_sim --scene S --rig R --frames N --out DIR`` writes

- ``DIR/events.raw``: Prophesee RAW, ``%`` header (``% evt 3.0``, ``% format
  EVT3;height=H;width=W``, ``% geometry WxH``, ``% plugin_name evspec_virtual_rig``,
  ``% end``) followed by the EVT 3.0 words of every frame (CD events + EXT_TRIGGER edges),
  then the tail of events read out after the last frame;
- ``DIR/ground_truth.npz``: static truth (``depth``, ``label``, ``material_id``,
  ``reflectance``, ``lit``, ``projector_line``, ``projector_sample``, ``cos_incidence``,
  ``projector_distance``), simulated per-pixel quantities of the first frame's state
  (``photocurrent_pa``, ``peak_log``, ``latency_us``, ``scan_time_us``,
  ``expected_time_us``, ``pulse_us``) and per-frame arrays (``frame_start_us``,
  ``frame_end_us``, ``frame_events``, ``frame_on``, ``frame_off``, ``frame_dropped``,
  ``trigger_t_us``);
- ``DIR/ground_truth.json``: scene, rig, seed, frames, biases, schedule, projector, event
  counts, band names, per-frame records and the physics configuration.

With ``--bag DIR`` the same stream also goes into a rosbag2 MCAP bag: ``/events``
(EventPackets of 1 ms, the RAW's words unchanged), ``/rig_state`` (one per bias or
projector change, stamped at its sensor time) and the two camera infos.

The last stdout line is JSON ``{"frames", "events", "out", ...}``.
"""

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

BAND_ALIASES = {'red': 'R', 'green': 'G', 'blue': 'B'}
PROJECTOR_KEYS = ('mode', 'band', 'power', 'pulse_us')


class UsageError(ValueError):
    """A command-line value that cannot be used (reported with the option's name)."""


def _resolve_band(calib, band):
    if band is None or str(band).lower() in ('none', 'white', 'all'):
        return None
    names = calib.band_names
    if band in names:
        return band
    for n in names:
        if n.lower() == str(band).lower():
            return n
    alias = BAND_ALIASES.get(str(band).lower())
    if alias in names:
        return alias
    raise UsageError(f"--band {band!r}: rig '{calib.name}' has bands {', '.join(names)}")


def _parse_assignments(text, option):
    out = {}
    for item in text.split(','):
        if not item.strip():
            continue
        if '=' not in item:
            raise UsageError(f'{option} {text!r}: expected NAME=VALUE[,NAME=VALUE]')
        name, value = item.split('=', 1)
        out[name.strip()] = value.strip()
    return out


def _split_changes(assignments, calib, option):
    from evspec_driver.core import biases as bias_rules
    bias_changes, projector_changes = {}, {}
    for name, value in assignments.items():
        if name in bias_rules.BIAS_SPECS:
            try:
                bias_changes[name] = int(value)
            except ValueError:
                raise UsageError(f'{option}: {name} must be an integer, got {value!r}') from None
        elif name in PROJECTOR_KEYS:
            if name == 'mode':
                projector_changes['mode'] = value.upper()
            elif name == 'band':
                projector_changes['band'] = _resolve_band(calib, value)
            else:
                try:
                    projector_changes[name] = None if value.lower() == 'none' else float(value)
                except ValueError:
                    raise UsageError(f'{option}: {name} must be a number, got {value!r}') \
                        from None
        else:
            raise UsageError(f'{option}: unknown setting {name!r} (a bias name or one of '
                             f'{", ".join(PROJECTOR_KEYS)})')
    return bias_changes, projector_changes


def build_parser():
    """Return the argument parser of rig_sim."""
    from evspec_driver.core import scenes
    p = argparse.ArgumentParser(
        prog='rig_sim', description='Render a scene with the evspec virtual rig to DIR/events.raw '
        '(EVT 3.0) + DIR/ground_truth.npz/.json. Last stdout line: JSON.')
    p.add_argument('--scene', required=True, choices=scenes.SCENE_NAMES, help='scene name')
    p.add_argument('--rig', default='portable', help='calibration name or YAML path')
    p.add_argument('--frames', type=int, default=10, help='frames to simulate (>= 1)')
    p.add_argument('--out', required=True, help='output folder (created)')
    p.add_argument('--seed', type=int, default=0, help='seed of scene and noise')
    p.add_argument('--distance-m', type=float, default=None, help='scene distance [m]')
    p.add_argument('--mode', default=None, type=str.upper, choices=('SCAN', 'FLASH', 'OFF'),
                   help='projector mode (default SCAN on a laser rig, FLASH on a flood rig)')
    p.add_argument('--band', default=None,
                   help='band name (R/G/B or red/green/blue, NIR650 ...); default all (white)')
    p.add_argument('--power', type=float, default=1.0, help='relative projector power 0-1')
    p.add_argument('--pulse-us', type=float, default=None,
                   help='flash pulse length override [us]')
    p.add_argument('--ambient-lux', type=float, default=None,
                   help='ambient illuminance [lx] (default: 300 laser rig, 1 lab)')
    p.add_argument('--bias', action='append', default=[], metavar='NAME=VALUE',
                   help='initial bias, e.g. bias_diff_on=450 (repeatable)')
    p.add_argument('--at', action='append', default=[], metavar='FRAME:NAME=VALUE[,...]',
                   help='from the start of FRAME on, set biases and/or projector fields '
                   '(mode, band, power, pulse_us), e.g. 5:bias_diff_on=500,mode=FLASH,band=R')
    p.add_argument('--start-us', type=int, default=0, help='sensor time of frame 0 [us]')
    p.add_argument('--roi', default=None, metavar='X0,Y0,W,H', help='simulate only this window')
    p.add_argument('--ideal', action='store_true',
                   help="Matsuda's ideal pixel (no bandwidth, noise, latency, readout limit)")
    p.add_argument('--switch', action='append', default=[], metavar='NAME=0|1',
                   help='turn one physics effect on/off (see docs/physics.md)')
    p.add_argument('--backend', default=None, choices=('numpy', 'numba'),
                   help='per-frame kernels and codec backend (default numba if importable)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--bag', default=None, metavar='DIR',
                   help='also write a rosbag2 MCAP bag (events, rig_state, camera infos)')
    return p


def _switches(args):
    from evspec_driver.core import pixel as px
    sw = px.PhysicsSwitches.ideal() if args.ideal else px.PhysicsSwitches()
    names = set(sw.as_dict())
    for item in args.switch:
        name, _, value = item.partition('=')
        if name not in names or value not in ('0', '1', 'true', 'false', 'on', 'off'):
            raise UsageError(f'--switch {item!r}: expected NAME=0|1 with NAME in '
                             f'{", ".join(sorted(names))}')
        sw = replace(sw, **{name: value in ('1', 'true', 'on')})
    return sw


def _schedule(args, calib):
    out = []
    for item in args.at:
        frame, sep, rest = item.partition(':')
        try:
            frame = int(frame)
        except ValueError:
            frame = -1
        if not sep or frame < 0:
            raise UsageError(f'--at {item!r}: expected FRAME:NAME=VALUE[,...] with FRAME >= 0')
        b, p = _split_changes(_parse_assignments(rest, '--at'), calib, '--at')
        out.append((frame, b, p))
    return sorted(out, key=lambda c: c[0])


def run(args):
    """Simulate and write the outputs; return the summary dict (last stdout line)."""
    from evspec_driver.core import calibration as cal
    from evspec_driver.core import projector as pj
    from evspec_driver.core import scenes
    from evspec_driver.core.virtual_rig import VirtualRig

    if args.frames < 1:
        raise UsageError(f'--frames must be >= 1, got {args.frames}')
    calib = cal.load_calibration(args.rig)
    band = _resolve_band(calib, args.band)
    initial_bias, _ = _split_changes(
        {k: v for item in args.bias for k, v in _parse_assignments(item, '--bias').items()},
        calib, '--bias')
    mode = args.mode or ('SCAN' if 'SCAN' in calib.projector_modes else 'FLASH')
    if mode == 'FLASH' and band is None and calib.illumination.kind == 'flood':
        band = calib.bands[0].name
    state = pj.ProjectorState(mode=mode, band=band, power=args.power, pulse_us=args.pulse_us)
    roi = None
    if args.roi:
        try:
            roi = tuple(int(v) for v in args.roi.split(','))
        except ValueError:
            raise UsageError(f'--roi {args.roi!r}: expected X0,Y0,W,H') from None
    scene = scenes.make_scene(args.scene, distance_m=args.distance_m, seed=args.seed)
    schedule = _schedule(args, calib)

    t0 = time.perf_counter()
    rig = VirtualRig(scene, calib, biases=initial_bias, projector=state, seed=args.seed,
                     switches=_switches(args), ambient_lux=args.ambient_lux,
                     start_time_us=args.start_us, roi=roi, backend=args.backend)
    render_s = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    raw_path = out / 'events.raw'
    truth_first = rig.pixel_truth()

    frames = []
    trig_t = []
    totals = {'events': 0, 'on': 0, 'off': 0, 'background': 0, 'readout_dropped': 0,
              'beyond_horizon': 0, 'triggers': 0}
    progress = None
    if not args.no_progress:
        from tqdm import tqdm
        progress = tqdm(total=args.frames, unit='frame', desc=f'rig_sim {args.scene}',
                        file=sys.stderr)
    pending = list(schedule)
    t_sim = time.perf_counter()
    with _raw_writer(raw_path, rig.width, rig.height) as writer:
        for k in range(args.frames):
            while pending and pending[0][0] <= k:
                _, b, p = pending.pop(0)
                if b:
                    rig.set_biases(b)
                if p:
                    rig.set_projector(**p)
            f = rig.frame()
            writer.write(f.evt3)
            frames.append({'index': f.index, 't_start_us': f.t_start_us,
                           't_end_us': f.t_end_us, 'events': f.stats['events'],
                           'on': f.stats['on'], 'off': f.stats['off'],
                           'background': f.stats['background'],
                           'readout_dropped': f.stats['readout_dropped'],
                           'triggers': f.stats['triggers'], 'biases': f.biases,
                           'projector': f.projector.as_dict()})
            trig_t.extend(int(t) for t in f.triggers['t'])
            for name in totals:
                totals[name] += f.stats[name]
            if progress is not None:
                progress.update(1)
        tail = rig.flush()
        tail_events = 0
        if tail is not None:
            writer.write(tail.evt3)
            tail_events = int(tail.events.size)
            totals['events'] += tail_events
            totals['on'] += tail.stats['on']
            totals['off'] += tail.stats['off']
    if progress is not None:
        progress.close()
    sim_s = time.perf_counter() - t_sim

    gt = rig.ground_truth()
    arrays = {k: np.asarray(v) for k, v in gt.items() if k != 'band_names'}
    arrays.update({k: v for k, v in truth_first.items()})
    arrays['frame_start_us'] = np.array([f['t_start_us'] for f in frames], np.int64)
    arrays['frame_end_us'] = np.array([f['t_end_us'] for f in frames], np.int64)
    arrays['frame_events'] = np.array([f['events'] for f in frames], np.int64)
    arrays['frame_on'] = np.array([f['on'] for f in frames], np.int64)
    arrays['frame_off'] = np.array([f['off'] for f in frames], np.int64)
    arrays['frame_dropped'] = np.array([f['readout_dropped'] for f in frames], np.int64)
    arrays['trigger_t_us'] = np.array(trig_t, np.int64)
    np.savez_compressed(out / 'ground_truth.npz', **arrays)

    desc = rig.describe()
    meta = {
        'scene': args.scene, 'scene_params': desc['scene_params'], 'rig': calib.name,
        'rig_source': calib.source, 'seed': args.seed, 'frames': args.frames,
        'width': rig.width, 'height': rig.height, 'roi': desc['roi'],
        'start_time_us': args.start_us, 'ambient_lux': rig.ambient_lux,
        'biases': frames[0]['biases'], 'projector': frames[0]['projector'],
        'schedule': [{'frame': fr, 'biases': b, 'projector': p} for fr, b, p in schedule],
        'band_names': list(calib.band_names), 'event_counts': totals,
        'tail_events': tail_events, 'lit_pixels': desc['lit_pixels'],
        'events_per_lit_pixel_per_frame': (totals['events'] / max(desc['lit_pixels'], 1)
                                           / args.frames),
        'bytes': raw_path.stat().st_size, 'frames_detail': frames,
        'pixel_params': desc['pixel_params'], 'switches': desc['switches'],
        'illumination': desc['illumination'],
        'files': {'events': 'events.raw', 'ground_truth': 'ground_truth.npz'},
        'render_s': render_s, 'simulate_s': sim_s,
    }
    with open(out / 'ground_truth.json', 'w') as fh:
        json.dump(meta, fh, indent=1)
    bag = _write_bag(args, calib, raw_path, frames) if args.bag else None
    return {'frames': args.frames, 'events': totals['events'], 'out': str(out),
            'bag': bag['out'] if bag else None,
            'raw': str(raw_path), 'triggers': totals['triggers'],
            'readout_dropped': totals['readout_dropped'], 'lit_pixels': desc['lit_pixels'],
            'simulate_s': round(sim_s, 3)}


def _raw_writer(path, width, height):
    from evspec_driver.core.raw_writer import RawWriter
    return RawWriter(path, width, height, plugin_name='evspec_virtual_rig')


def _write_bag(args, calib, raw_path, frames):
    """Convert ``events.raw`` into a bag with rig_state per projector/bias change."""
    from evspec_driver.core.calibration import camera_info_fields
    from evspec_driver.core.event_sources import RigSnapshot
    from evspec_driver.tools.raw_to_bag import raw_to_bag
    modes = {'OFF': 0, 'SCAN': 1, 'FLASH': 2}
    states, previous = [], None
    for frame in frames:
        key = (tuple(sorted(frame['biases'].items())), tuple(sorted(
            (k, str(v)) for k, v in frame['projector'].items())))
        if key == previous:
            continue
        previous = key
        projector = frame['projector']
        band = calib.band(projector['band']) if projector.get('band') else None
        on = projector['mode'] != 'OFF'
        states.append(RigSnapshot(
            effective_time_us=frame['t_start_us'], biases=dict(frame['biases']),
            projector_mode=modes[projector['mode']], band_name=band.name if band else '',
            wavelength_nm=band.wavelength_nm if band else 0.0,
            bandwidth_nm=band.bandwidth_nm if band else 0.0,
            power=float(projector['power']) if on else 0.0))
    infos = [('/camera_info', camera_info_fields(calib, 'camera')),
             ('/projector/camera_info', camera_info_fields(calib, 'projector'))]
    return raw_to_bag(raw_path, args.bag, states=states, camera_infos=infos)


def main(argv=None):
    """Console entry point: ``rig_sim --scene S --rig R --frames N --out DIR``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from evspec_driver.core.bags import BagError
    from evspec_driver.core.biases import BiasError
    from evspec_driver.core.calibration import CalibrationError
    from evspec_driver.core.projector import ProjectorError
    try:
        summary = run(args)
    except (UsageError, BiasError, CalibrationError, ProjectorError, BagError) as exc:
        parser.exit(2, f'rig_sim: error: {exc}\n')
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
