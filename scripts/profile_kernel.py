#!/usr/bin/env python3
"""Profile one numba kernel of the depth pipeline with ``perf``, down to its hot loops.

    python scripts/profile_kernel.py --kernel refine_finish_rows [--scene branch
        --distance-m 1.0] [--call 0] [--seconds 8] [--top 12] [--annotate 2]

Why a script: numba's machine code lives in anonymous JIT memory, so ``perf report`` shows
bare addresses ("[JIT] tid …") and llvmlite's build has no perf JIT listener. Here the
kernel's real arguments are captured from one scan of the virtual rig (the pipeline calls
the kernel module's attribute, so a wrapper sees them), then a child process under
``perf record`` compiles every kernel afresh (its own numba cache), writes each compiled
library's object code and the address its entry function was loaded at, and calls the
kernel in a loop. MCJIT loads an object's text section as one block, so a sample's offset
into a function's object is ``ip − address + symbol offset``: the samples are mapped to
functions (inlined helpers count in their caller) and 64-byte blocks of the object's
``objdump`` listing. Prints JSON: the share of each function and the hottest blocks
(``--annotate N``: the N hottest with their instructions and sample counts).

Needs ``perf`` and ``kernel.perf_event_paranoid`` ≤ 2 (user-space sampling of one's own
processes; ``cpu-clock`` is enough, VMs have no PMU); exits 2 with a message otherwise,
3 when ``perf record`` / ``perf script`` fail (their stderr and the child's follow).
No ROS graph is started. Measured with it: evspec_depth/doc/measurements.md, session 25.
"""

import argparse
import collections
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BLOCK_BYTES = 64


def build_parser():
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--kernel', default='refine_finish_rows',
                        help='function of evspec_depth.core._kernels_numba')
    parser.add_argument('--scene', default='plane')
    parser.add_argument('--distance-m', type=float, default=0.6)
    parser.add_argument('--ambient', choices=('low', 'bright'), default='low')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--call', type=int, default=0,
                        help="which of the kernel's calls in the scan to profile (0 = the "
                             'first; the envelope: 1 = its second pass)')
    parser.add_argument('--seconds', type=float, default=8.0,
                        help='time the child spends calling the kernel')
    parser.add_argument('--top', type=int, default=12, help='hot blocks listed')
    parser.add_argument('--annotate', type=int, default=0,
                        help='hot blocks printed with their instructions')
    parser.add_argument('--out', default='out/profile', help='folder for perf.data, objects')
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    return parser


def perf_problem():
    """Why perf cannot sample here (None when it can)."""
    if shutil.which('perf') is None:
        return 'perf is not installed (linux-perf / linux-tools)'
    if shutil.which('objdump') is None:
        return 'objdump is not installed (binutils)'
    try:
        level = int(Path('/proc/sys/kernel/perf_event_paranoid').read_text())
    except (OSError, ValueError):
        return None
    if level > 2 and os.geteuid() != 0:
        return f'kernel.perf_event_paranoid is {level} (needs ≤ 2)'
    return None


def capture_arguments(args):
    """Run one rig scan through the pipeline; return the args of the kernel's call ``--call``."""
    import numpy as np
    from evspec_depth.core.backend import numba_kernels
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    from evspec_depth.tools.depth_eval import build_parser as eval_parser
    from evspec_driver.core.calibration import load_calibration
    from evspec_driver.core.scenes import make_scene
    from evspec_driver.core.virtual_rig import VirtualRig
    defaults = eval_parser().parse_args([])
    calib = load_calibration(defaults.calib)
    estimator = DepthEstimator(calib, DepthConfig(backend='numba'))
    lux = defaults.low_lux if args.ambient == 'low' else defaults.bright_lux
    rig = VirtualRig(make_scene(args.scene, distance_m=args.distance_m, seed=args.seed),
                     calib, seed=args.seed, ambient_lux=lux, encode=False)
    frame = rig.frame()
    kernels = numba_kernels()
    original = getattr(kernels, args.kernel, None)
    if original is None:
        raise SystemExit(f'no kernel {args.kernel!r} in {kernels.__name__}')
    captured = []

    def spy(*call_args):
        if len(captured) <= args.call:
            captured.append(tuple(a.copy() if isinstance(a, np.ndarray) else a
                                  for a in call_args))
        return original(*call_args)

    setattr(kernels, args.kernel, spy)
    try:
        estimator.depth_from_events(frame.events, int(frame.triggers['t'][0]))
    finally:
        setattr(kernels, args.kernel, original)
    if len(captured) <= args.call:
        raise SystemExit(f'{args.kernel} was called {len(captured)} times on this scan, not '
                         f'{args.call + 1} (try another scene)')
    return captured[args.call]


def child(args, out):
    """Compile, write objects + load addresses (``objects.json``), call the kernel."""
    import numba
    from evspec_depth.core import _kernels_numba as kernels
    call_args = pickle.loads((out / 'args.pkl').read_bytes())
    kernel = getattr(kernels, args.kernel)
    kernel(*call_args)
    objects = []
    for name in dir(kernels):
        dispatcher = getattr(kernels, name)
        if not isinstance(dispatcher, numba.core.registry.CPUDispatcher):
            continue
        for i, cres in enumerate(dispatcher.overloads.values()):
            symbol = cres.fndesc.llvm_func_name
            address = cres.library.get_pointer_to_function(symbol)
            if not address:
                continue
            path = out / 'objects' / f'{name}_{i}.o'
            path.write_bytes(cres.library._get_compiled_object())
            objects.append({'function': name, 'symbol': symbol, 'address': address,
                            'object': str(path)})
    (out / 'objects.json').write_text(json.dumps(objects))
    stop = time.perf_counter() + args.seconds
    calls = 0
    while time.perf_counter() < stop:
        kernel(*call_args)
        calls += 1
    (out / 'calls.txt').write_text(str(calls))


def _symbols(path):
    """``[(offset, size, name)]`` of the text symbols of an object file."""
    listing = subprocess.run(['nm', '-S', '--defined-only', str(path)], check=True,
                             capture_output=True, text=True).stdout
    out = []
    for line in listing.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in 'Tt':
            out.append((int(parts[0], 16), int(parts[1], 16), parts[3]))
    return out


def load_regions(objects):
    """Address ranges ``(start, end, function, object, base)`` of every loaded symbol."""
    regions = []
    for entry in objects:
        symbols = _symbols(entry['object'])
        entry_symbol = [s for s in symbols if s[2] == entry['symbol']]
        if not entry_symbol:
            continue
        base = entry['address'] - entry_symbol[0][0]
        for offset, size, _ in symbols:
            regions.append((base + offset, base + offset + size, entry['function'],
                            entry['object'], base))
    regions.sort()
    return regions


def disassembly(path):
    """``{offset: instruction}`` of an object file (Intel syntax, symbols shortened)."""
    text = subprocess.run(['objdump', '-d', '--no-show-raw-insn', '-M', 'intel', str(path)],
                          check=True, capture_output=True, text=True).stdout
    out = {}
    for line in text.splitlines():
        m = re.match(r'\s+([0-9a-f]+):\s+(.*)', line)
        if m:
            out[int(m.group(1), 16)] = re.sub(r'<[^>]*\+(0x[0-9a-f]+)>', r'<\1>', m.group(2))
    return out


def attribute(ips, regions):
    """Count samples per function and per (object, 64-byte block offset)."""
    import bisect
    starts = [r[0] for r in regions]
    functions = collections.Counter()
    blocks = collections.Counter()
    offsets = collections.Counter()
    for ip in ips:
        i = bisect.bisect_right(starts, ip) - 1
        if i < 0 or ip >= regions[i][1]:
            continue
        _, _, function, obj, base = regions[i]
        functions[function] += 1
        offset = ip - base
        blocks[(function, obj, offset // BLOCK_BYTES * BLOCK_BYTES)] += 1
        offsets[(obj, offset)] += 1
    return functions, blocks, offsets


def report(args, out, ips):
    regions = load_regions(json.loads((out / 'objects.json').read_text()))
    functions, blocks, offsets = attribute(ips, regions)
    in_numba = sum(functions.values())
    payload = {
        'kernel': args.kernel, 'scene': args.scene, 'distance_m': args.distance_m,
        'ambient': args.ambient, 'seconds': args.seconds,
        'calls': int((out / 'calls.txt').read_text()),
        'samples': len(ips), 'samples_in_numba_code': in_numba,
        'note': 'shares of the samples in numba code; the rest is compiling and Python',
        'functions': [{'function': f, 'share': round(n / max(in_numba, 1), 4)}
                      for f, n in functions.most_common()],
        'hot_blocks': [{'function': f, 'object': Path(o).name, 'offset': hex(b),
                        'share': round(n / max(in_numba, 1), 4)}
                       for (f, o, b), n in blocks.most_common(args.top)]}
    print(json.dumps(payload, indent=1))
    listings = {}
    for (function, obj, block), n in blocks.most_common(args.annotate):
        listing = listings.setdefault(obj, disassembly(obj))
        print(f'\n# {function} {Path(obj).name} block {block:#x}: '
              f'{100 * n / max(in_numba, 1):.1f} % of the samples')
        for offset in sorted(o for o in listing if block <= o < block + BLOCK_BYTES):
            print(f'{offset:8x} {offsets.get((obj, offset), 0):6d}  {listing[offset]}')
    return payload


def main(argv=None):
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if args.child:
        child(args, out)
        return 0
    problem = perf_problem()
    if problem:
        print(f'profile_kernel: {problem}', file=sys.stderr)
        return 2
    if out.exists():
        shutil.rmtree(out)
    (out / 'objects').mkdir(parents=True)
    (out / 'args.pkl').write_bytes(pickle.dumps(capture_arguments(args)))
    with tempfile.TemporaryDirectory(prefix='profile-numba-cache-') as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        command = ['perf', 'record', '-q', '-o', str(out / 'perf.data'), '--',
                   sys.executable, __file__, '--child', '--kernel', args.kernel,
                   '--seconds', str(args.seconds), '--out', str(out)]
        recorded = subprocess.run(command, env=env, stderr=subprocess.PIPE, text=True)
    if recorded.returncode != 0 or not (out / 'calls.txt').exists():
        # perf itself failing (no permission, a kernel it does not know) is not the
        # kernel's fault: say so apart from a crash of the child (its traceback follows)
        print(f'profile_kernel: perf record failed (exit {recorded.returncode}):\n'
              f'{recorded.stderr[-2000:]}', file=sys.stderr)
        return 3
    listing = subprocess.run(['perf', 'script', '-i', str(out / 'perf.data'), '-F', 'ip'],
                             capture_output=True, text=True)
    if listing.returncode != 0:
        print(f'profile_kernel: perf script failed:\n{listing.stderr[-2000:]}',
              file=sys.stderr)
        return 3
    report(args, out, [int(word, 16) for word in listing.stdout.split()])
    return 0


if __name__ == '__main__':
    sys.exit(main())
