"""depth_calibrate: fit the latency law (time map) from scans of a plane, write a calibration.

Event latency grows as light drops; the law ``latency(I) = a + Σ c_i I^-(i+1)`` lives in
the calibration's ``scan.time_map`` (``core.calibrate``). Inputs:

- ``--sim``: the virtual rig scans a 99 % panel (``--material``) at ``--distances`` and
  ``--powers`` with the latency law ``--sim-law A C1 [C2 ...]`` (default: the
  calibration's own), so the fit can be checked against the truth;
- ``--input FILE --distance-m D [--power P]`` (repeatable, in pairs): recordings (RAW /
  DAT / bag, with triggers) of a frontal plane at a known distance [m] and its reflectance
  ``--reflectance`` relative to a 99 % panel.

Writes ``--out`` (calibration YAML via ``save_calibration``) and prints the JSON
``{latency_offset_us, latency_coeffs, rmse_us, residual_mad_us, samples, scans, out}``
(+ ``true_offset_us`` / ``true_coeffs`` with ``--sim``) as the last line.
"""

import argparse
import sys

from evspec_depth.tools.common import fail, print_json


def build_parser():
    parser = argparse.ArgumentParser(prog='depth_calibrate',
                                     description=__doc__.split('\n')[0])
    parser.add_argument('--calib', default='portable', help='calibration to start from')
    parser.add_argument('--out', required=True, help='calibration YAML to write')
    parser.add_argument('--sim', action='store_true', help='scan a virtual plane')
    parser.add_argument('--distances', nargs='+', type=float, default=[0.5, 0.8, 1.2])
    parser.add_argument('--powers', nargs='+', type=float, default=[1.0, 0.3, 0.1])
    parser.add_argument('--sim-law', nargs='+', type=float, default=None,
                        help='latency law simulated: offset [us] then coefficients')
    parser.add_argument('--material', default='reference_99')
    parser.add_argument('--roi', nargs=4, type=int, default=None, metavar=('X', 'Y', 'W', 'H'),
                        help='simulate only this part of the sensor (faster)')
    parser.add_argument('--frames', type=int, default=1, help='scans per (distance, power)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--input', action='append', default=[], help='plane recording')
    parser.add_argument('--distance-m', action='append', type=float, default=[],
                        help='plane distance of each --input [m]')
    parser.add_argument('--power', action='append', type=float, default=[],
                        help='projector power of each --input (default 1)')
    parser.add_argument('--reflectance', type=float, default=1.0,
                        help='plane reflectance relative to a 99 %% panel')
    parser.add_argument('--order', type=int, default=1, help='coefficients c_i to fit')
    parser.add_argument('--line-offsets', action='store_true',
                        help='also fit one start-time offset per line')
    return parser


def run(args):
    """Fit and write; returns the JSON payload."""
    from evspec_depth.core import calibrate as cb
    from evspec_driver.core.calibration import load_calibration, save_calibration
    calib = load_calibration(args.calib)
    scans = []
    payload = {}
    if args.sim:
        law = None
        if args.sim_law:
            law = (args.sim_law[0], tuple(args.sim_law[1:]))
            payload.update(true_offset_us=law[0], true_coeffs=list(law[1]))
        else:
            tm = calib.scan.time_map
            payload.update(true_offset_us=tm.latency_offset_us,
                           true_coeffs=list(tm.latency_coeffs))
        scans += cb.simulate_plane_scans(calib, args.distances, args.powers, args.frames,
                                         args.seed, args.material, args.roi, true_law=law)
    if len(args.distance_m) != len(args.input):
        raise ValueError(f'--input given {len(args.input)} times but --distance-m '
                         f'{len(args.distance_m)} times: one distance per input')
    powers = args.power + [1.0] * (len(args.input) - len(args.power))
    for path, d, p in zip(args.input, args.distance_m, powers):
        scans += cb.recording_plane_scans(calib, path, d, p, args.reflectance)
    if not scans:
        raise ValueError('nothing to fit: give --sim or --input FILE --distance-m D')
    samples = [cb.plane_samples(calib, s) for s in scans]
    fit = cb.fit_time_map(samples, order=args.order, fit_line_offsets=args.line_offsets,
                          lines=calib.scan.lines)
    out = save_calibration(cb.apply_time_map(calib, fit.time_map), args.out)
    payload = {**fit.as_dict(), 'scans': len(scans), 'out': str(out), **payload}
    return payload


def main(argv=None):
    """Entry point of ``ros2 run evspec_depth depth_calibrate``."""
    args = build_parser().parse_args(argv)
    try:
        payload = run(args)
    except (ValueError, OSError) as error:
        return fail('depth_calibrate', str(error))
    print(f'depth_calibrate: latency = {payload["latency_offset_us"]:.3f} us + '
          + ' + '.join(f'{c:.3f} us / I^{i + 1}'
                       for i, c in enumerate(payload['latency_coeffs']))
          + f' ({payload["samples"]} pixels) -> {payload["out"]}')
    print_json(payload)
    return 0


if __name__ == '__main__':
    sys.exit(main())
