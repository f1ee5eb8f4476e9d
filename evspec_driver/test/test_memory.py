"""retain_freed_memory: freed megabyte buffers are reused instead of faulted in again."""

import os
import platform
import subprocess
import sys

import pytest

PROBE = '''
import resource
import numpy as np
from evspec_driver.core.memory import retain_freed_memory
applied = retain_freed_memory()
assert retain_freed_memory() == applied          # idempotent
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
warm = [np.ones(1 << 20, np.float32) for _ in range(2)]
del warm
before = faults()
for _ in range(20):                # two 4 MB buffers per "scan", freed at its end
    a = np.ones(1 << 20, np.float32)
    b = np.ones(1 << 20, np.float32)
    del a, b
print(int(applied), faults() - before)
'''


def _probe(default_malloc):
    env = dict(os.environ)
    env.pop('EVSPEC_DEFAULT_MALLOC', None)
    if default_malloc:
        env['EVSPEC_DEFAULT_MALLOC'] = '1'
    out = subprocess.run([sys.executable, '-c', PROBE], env=env, capture_output=True,
                         text=True, timeout=60, check=True)
    applied, faults = out.stdout.split()
    return applied == '1', int(faults)


@pytest.mark.skipif(platform.system() != 'Linux' or platform.libc_ver()[0] != 'glibc',
                    reason='mallopt thresholds are glibc behaviour')
def test_freed_buffers_are_reused_instead_of_faulted_in_again():
    applied, faults = _probe(default_malloc=False)
    default_applied, default_faults = _probe(default_malloc=True)
    assert applied and not default_applied
    pages = 20 * 2 * (4 << 20) // 4096
    assert default_faults > pages // 4       # glibc's defaults: fresh pages every time
    assert faults < pages // 50              # kept: the same pages again


FREEZE_PROBE = '''
import gc
from evspec_driver.core.memory import freeze_startup_objects
startup = [[i] for i in range(50_000)]               # what a node's start-up leaves
frozen = freeze_startup_objects()
assert frozen >= 50_000 and gc.get_freeze_count() == frozen
tracked_now = len(gc.get_objects())                  # the frozen ones are not walked
class Cycle:
    pass
a, b = Cycle(), Cycle()
a.other, b.other = b, a
del a, b
collected = gc.collect()                             # new garbage is still collected
print(frozen, tracked_now, collected)
'''


def test_freeze_startup_objects_takes_them_out_of_full_collections():
    out = subprocess.run([sys.executable, '-c', FREEZE_PROBE], capture_output=True,
                         text=True, timeout=60, check=True)
    frozen, tracked_now, collected = (int(v) for v in out.stdout.split())
    assert frozen >= 50_000
    assert tracked_now < 50_000      # a full collection walks only what came later
    assert collected >= 2            # the cycle made after the freeze
