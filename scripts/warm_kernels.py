"""Compile the installed nodes' numba kernels into their caches (``make setup`` runs this).

numba keeps each compiled kernel in a ``__pycache__`` beside its source file, so the
installed nodes (``install/``) and the tests (the source tree) each have a cache of their
own. A cold one costs the depth node 70-80 s of compiling at its first start (2 cores here,
more when other nodes compete for them): a first ``ros2 run`` looks hung and a graph that
waits for its diagnostics gives up. Warming the install-space caches once after each build
makes every start take seconds; when nothing changed it only loads the caches (a few s).

Run with the install space on the path (``source env.sh``): ``python -P
scripts/warm_kernels.py``. The driver's and the depth node's kernels compile in two
processes at once. Prints one JSON line: seconds per part.
"""

import json
import os
import subprocess
import sys
import time


def warm_driver():
    """Load the decoders/encoder and the virtual rig's frame kernels driver_node uses."""
    from evspec_driver.core import codec_numba
    from evspec_driver.core.virtual_rig import VirtualRig
    codec_numba.warm_up()
    VirtualRig('plane', 'portable', encode=True).frame()


def warm_depth():
    """Load every kernel depth_node loads in its constructor, with the node's defaults."""
    from evspec_depth.core.pipeline import DepthConfig, DepthEstimator
    from evspec_depth.core.readout import ReadoutMonitor
    from evspec_depth.core.stream import PacketDecoder
    from evspec_depth.depth_node import load_kernels
    from evspec_driver.core.calibration import load_calibration
    calibration = load_calibration('portable')
    PacketDecoder(int(calibration.camera.width), int(calibration.camera.height))
    load_kernels(DepthEstimator(calibration, DepthConfig()), ReadoutMonitor())


PARTS = {'driver': warm_driver, 'depth': warm_depth}


def _timed(part):
    start = time.monotonic()
    PARTS[part]()
    return round(time.monotonic() - start, 1)


def main(argv=None):
    """Warm every part (``--part NAME`` warms one, for the parallel child)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['--part']:
        print(json.dumps({argv[1]: _timed(argv[1])}))
        return 0
    import evspec_depth
    if os.sep + 'install' + os.sep not in evspec_depth.__file__:
        print(f'warm_kernels: evspec_depth imports from {evspec_depth.__file__}, not the '
              'install space; source env.sh and run with python -P', file=sys.stderr)
        return 2
    child = subprocess.Popen([sys.executable, '-P', __file__, '--part', 'depth'],
                             stdout=subprocess.PIPE, text=True)
    seconds = {'driver': _timed('driver')}
    out, _ = child.communicate()
    if child.returncode != 0:
        print('warm_kernels: the depth part failed', file=sys.stderr)
        return child.returncode
    seconds.update(json.loads(out.strip().splitlines()[-1]))
    print(json.dumps({'warm_kernels_s': seconds}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
