"""Typed errors, input-quality counters and backend choice shared by the event codecs.

Policy
------
Bad *structure* (a file that is not a Prophesee recording, a header that names no format or
an unsupported one, encoder input that breaks a documented precondition) raises a subclass of
:class:`CodecError`, which is a ``ValueError``.

Bad *words* inside a well-formed stream (garbage, unknown word types, events outside the
sensor, events before the time base is known, a truncated last word) never raise: the decoder
skips them and counts them in its :class:`DecoderStats`, so one flipped bit in a 2 GB
recording costs one event, not the recording.
"""

import os
from dataclasses import asdict, dataclass

import numpy as np


class CodecError(ValueError):
    """Base class of every error the event codecs raise on bad input."""


class NotAPropheseeFile(CodecError):
    """The bytes do not start like a Prophesee RAW or DAT file (no ``%`` header, empty file)."""


# Spelling kept for callers that used the name.
NotAProphesseeFile = NotAPropheseeFile


class UnsupportedFormat(CodecError):
    """The header names an event format these codecs do not decode (e.g. EVT 2.1), or none."""


class TruncatedInput(CodecError):
    """The input ends inside a structure that cannot be skipped (e.g. inside the header)."""


class UnsortedEventsError(CodecError):
    """Encoder input is not sorted by time (the encoders need non-decreasing ``t``)."""


class EventOutOfRangeError(CodecError):
    """Encoder input holds a value the format cannot represent (coordinate, polarity, id, time)."""


@dataclass
class DecoderStats:
    """Running counters of one decoder; every field is a count since construction / reset.

    Fields
    ------
    words:           input words (EVT) or records (DAT) consumed.
    events:          CD events returned.
    triggers:        external-trigger events returned.
    dropped_words:   well-formed words that could not produce output because the state they
                     need was not known yet: words before the first time base (TIME_HIGH),
                     EVT 3.0 events before the first TIME_LOW / ADDR_Y / VECT_BASE_X, events
                     of a non-CD row (EVT 3.0 type 0x1 rows).
    unknown_types:   words whose type code the format leaves undefined or reserved.
    other_words:     legitimate words that carry no CD/trigger data (OTHERS, CONTINUED, IMU):
                     skipped on purpose.
    out_of_bounds:   events dropped because x >= width or y >= height of the sensor (or beyond
                     the format's address range when the geometry is unknown).
    invalid_events:  records with an impossible field (DAT polarity > 1).
    time_loops:      time-base rollovers detected and added (EVT 3.0: 2**24 us, EVT 2.0: 2**34 us).
    time_backwards:  time-high words that went backwards by less than a rollover (a protocol
                     violation the sensor should never emit; time simply follows them).
    trailing_bytes:  bytes left over at :meth:`finish` that do not make up a whole word/record,
                     i.e. the input was truncated.
    resyncs:         times the caller said packets were lost (``resync``): the words after
                     that wait for the state they need again (counted in dropped_words).
    """

    words: int = 0
    events: int = 0
    triggers: int = 0
    dropped_words: int = 0
    unknown_types: int = 0
    other_words: int = 0
    out_of_bounds: int = 0
    invalid_events: int = 0
    time_loops: int = 0
    time_backwards: int = 0
    trailing_bytes: int = 0
    resyncs: int = 0

    def as_dict(self):
        """Return the counters as a plain ``dict`` (JSON friendly)."""
        return asdict(self)

    def problems(self):
        """Return a short human-readable summary of the non-zero problem counters ('' if clean)."""
        names = ('dropped_words', 'unknown_types', 'out_of_bounds', 'invalid_events',
                 'time_backwards', 'trailing_bytes')
        parts = [f'{name}={getattr(self, name)}' for name in names if getattr(self, name)]
        return ', '.join(parts)


def validate_geometry(width, height):
    """Check an optional sensor size; return ``(width, height)`` as ints or ``None``.

    Raises :class:`CodecError` for a non-positive or non-integer size. ``None`` means
    "unknown" (the decoders then only enforce the format's own address range).
    """
    result = []
    for name, value in (('width', width), ('height', height)):
        if value is None:
            result.append(None)
            continue
        try:
            as_int = int(value)
        except (TypeError, ValueError):
            raise CodecError(f'sensor {name} must be an integer, got {value!r}') from None
        if as_int != value or as_int <= 0:
            raise CodecError(f'sensor {name} must be a positive integer, got {value!r}')
        result.append(as_int)
    return result[0], result[1]


def as_byte_array(data):
    """View ``bytes`` / ``bytearray`` / ``memoryview`` / numpy array as a 1-D uint8 array.

    No copy for contiguous inputs. Raises :class:`CodecError` for anything else.
    """
    if isinstance(data, np.ndarray):
        if data.dtype.hasobject:
            raise CodecError('expected a numeric numpy array of raw words, got dtype object')
        if not data.flags.c_contiguous:
            data = np.ascontiguousarray(data)
        return data.reshape(-1).view(np.uint8)
    if isinstance(data, memoryview) and not data.contiguous:
        data = data.tobytes()
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            return np.frombuffer(data, dtype=np.uint8)
        except (TypeError, ValueError) as error:
            raise CodecError(f'cannot read the input buffer: {error}') from None
    raise CodecError(
        f'expected bytes, bytearray, memoryview or a numpy array, got {type(data).__name__}')


BACKENDS = ('numpy', 'numba')
_numba_kernels = None


def numba_kernels():
    """Return the :mod:`codec_numba` module, or ``None`` when numba is not importable."""
    global _numba_kernels
    if _numba_kernels is None:
        try:
            from . import codec_numba
        except ImportError:
            _numba_kernels = False
        else:
            _numba_kernels = codec_numba
    return _numba_kernels or None


def resolve_backend(backend=None):
    """Pick the codec implementation: 'numpy' or 'numba'.

    ``None`` means ``$EVSPEC_CODEC_BACKEND`` if set, else 'numba' when numba is importable,
    else 'numpy'. Asking for 'numba' without numba raises :class:`CodecError`.
    """
    if backend is None:
        backend = os.environ.get('EVSPEC_CODEC_BACKEND') or None
    if backend is None:
        return 'numba' if numba_kernels() is not None else 'numpy'
    if backend not in BACKENDS:
        raise CodecError(f'unknown codec backend {backend!r}; expected one of {BACKENDS}')
    if backend == 'numba' and numba_kernels() is None:
        raise CodecError("codec backend 'numba' requested but numba is not importable")
    return backend
