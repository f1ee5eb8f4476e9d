"""Keep freed heap memory in the process instead of handing it back to the kernel.

Every scan builds fresh megabyte buffers: the depth Image (1.2 MB at VGA), the
PointCloud2 (3.7 MB), their serialised copies, the per-scan maps. glibc serves blocks
above its mmap threshold (128 kB, raised dynamically) with fresh ``mmap`` s and trims the
heap top above its trim threshold, so each scan touches new pages, and each first touch
is a page fault: ≈ 5 µs apiece on these VMs (nested paging). Building one organised
PointCloud2 took 8.9 ms, 1 768 of its faults included, against 0.66 ms with the memory
kept (evspec_depth/doc/measurements.md, "Page faults"). :func:`retain_freed_memory` raises both
thresholds once per process, so freed blocks are reused by the next scan: the process's
resident size stays at its peak (+ ≈ 60 MB for depth_node and the bench's driver) in
exchange.

Process-wide and glibc-only: the nodes' ``main`` (``ros_utils.run_node``) and the
benchmark / offline tools call it; library users may too. Elsewhere it does nothing, and
so it does with ``EVSPEC_DEFAULT_MALLOC=1`` in the environment (to measure the
difference: ``depth_bench --default-malloc`` sets it for itself and its driver process).

:func:`freeze_startup_objects` is the garbage collector's counterpart: a node's start-up
(rclpy, numpy, numba's compiled kernels, the calibration) leaves ≈ 200 k objects that
every full collection walks — 56–135 ms pauses in the middle of a scan, a few times a
minute (``depth_bench --scene canopy``: p95 87 ms against a 26 ms median). Frozen once the
node is built, they are never walked again; later collections see only new objects
(≤ 0.2 ms).
"""

import ctypes
import ctypes.util
import gc
import os

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
"""Blocks below this come from the heap (glibc's largest allowed dynamic threshold)."""
TRIM_THRESHOLD_BYTES = 256 << 20
"""Free memory kept at the heap top before it is returned to the kernel."""

DEFAULT_MALLOC_ENV = 'EVSPEC_DEFAULT_MALLOC'
_applied = None


def retain_freed_memory():
    """Raise glibc's mmap and trim thresholds for this process; return whether it did.

    Idempotent; False (and nothing changed) where the C library has no ``mallopt`` or
    refuses the values, or with ``EVSPEC_DEFAULT_MALLOC=1``.
    """
    global _applied
    if os.environ.get(DEFAULT_MALLOC_ENV) == '1':
        return False
    if _applied is None:
        _applied = _set_thresholds()
    return _applied


def _set_thresholds():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
        bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))


def freeze_startup_objects():
    """Collect once, then move every object alive to the collector's permanent generation.

    Call it when start-up is over (the node built, its kernels loaded): the cyclic
    collector then never walks those objects again, so no full collection stalls a scan
    for the ~100 ms it takes to walk them. Objects created later are collected as usual;
    the frozen ones stay (they live as long as the process anyway). Returns how many
    objects are frozen (``gc.get_freeze_count()``).
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
