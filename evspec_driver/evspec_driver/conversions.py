"""EventPacket and CameraInfo <-> numpy, nothing else (the only message-aware code here).

Filling a ``uint8[]`` field: assigning ``bytes`` / ``bytearray`` / ``array.array('B')``
is a memcpy; assigning a numpy array walks it element by element (~0.1 s per million
elements here, DESIGN §7). :func:`set_packet_bytes` always takes the fast path, and
:func:`packet_words` views a received packet's words without copying them.
"""

import array

import numpy as np

WORD_DTYPES = {'evt3': np.dtype('<u2'), 'evt2': np.dtype('<u4')}


class PacketFormatError(ValueError):
    """An EventPacket whose encoding, byte order or length cannot be decoded."""


def set_packet_bytes(msg, payload):
    """Fill ``msg.events`` from bytes-like ``payload`` (bytes, bytearray, numpy) quickly.

    A numpy array is passed through its buffer (one memcpy), never element by element.
    """
    if isinstance(payload, np.ndarray):
        payload = np.ascontiguousarray(payload).view(np.uint8).data
    events = array.array('B')
    events.frombytes(payload)
    msg.events = events
    return msg


def packet_words(msg):
    """Return the packet's words as a read-write numpy view of ``msg.events`` (no copy).

    evt3 -> uint16 little-endian words, evt2 -> uint32. Raises :class:`PacketFormatError`
    for an unknown encoding, a big-endian packet, or a byte count that is not a whole
    number of words.
    """
    dtype = WORD_DTYPES.get(msg.encoding)
    if dtype is None:
        raise PacketFormatError(f'unknown encoding {msg.encoding!r}; expected one of '
                                f'{sorted(WORD_DTYPES)}')
    if msg.is_bigendian:
        raise PacketFormatError(f'{msg.encoding} packets are little-endian; '
                                'is_bigendian=true is not a Prophesee stream')
    raw = msg.events
    if len(raw) % dtype.itemsize:
        raise PacketFormatError(f'{len(raw)} bytes is not a whole number of '
                                f'{dtype.itemsize}-byte {msg.encoding} words')
    return np.frombuffer(raw, dtype=dtype) if len(raw) else np.zeros(0, dtype)


def packet_bytes(msg):
    """Return ``msg.events`` as a zero-copy uint8 numpy view."""
    raw = msg.events
    return np.frombuffer(raw, dtype=np.uint8) if len(raw) else np.zeros(0, np.uint8)
