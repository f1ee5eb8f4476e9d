"""Choice between the numba kernels and the numpy paths of the depth pipeline."""

import os

BACKENDS = ('numpy', 'numba')
_KERNELS = None


class BackendError(ValueError):
    """An unknown backend name, or 'numba' asked for without numba installed."""


def numba_kernels():
    """Return the compiled kernel module, or ``None`` when numba is not importable."""
    global _KERNELS
    if _KERNELS is None:
        try:
            from . import _kernels_numba
        except ImportError:
            _KERNELS = False
        else:
            _KERNELS = _kernels_numba
    return _KERNELS or None


def resolve_backend(backend=None):
    """Return 'numba' or 'numpy'.

    ``None``: ``$EVSPEC_DEPTH_BACKEND`` if set, else numba when importable, else numpy.
    """
    if backend is None:
        backend = os.environ.get('EVSPEC_DEPTH_BACKEND') or None
    if backend is None:
        return 'numba' if numba_kernels() is not None else 'numpy'
    if backend not in BACKENDS:
        raise BackendError(f'unknown depth backend {backend!r}; expected one of {BACKENDS}')
    if backend == 'numba' and numba_kernels() is None:
        raise BackendError("depth backend 'numba' requested but numba is not importable")
    return backend
