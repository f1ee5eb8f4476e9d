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


def camera_info_msg(fields, stamp, frame_id=None):
    """Build a ``sensor_msgs/CameraInfo`` from :func:`core.calibration.camera_info_fields`."""
    from sensor_msgs.msg import CameraInfo
    msg = CameraInfo(width=fields['width'], height=fields['height'],
                     distortion_model=fields['distortion_model'], d=list(fields['d']),
                     k=fields['k'], r=fields['r'], p=fields['p'])
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id or fields['frame_id']
    return msg


def rig_state_msg(snapshot, stamp, frame_id):
    """Build an ``evspec_msgs/RigState`` from a :class:`core.event_sources.RigSnapshot`."""
    from evspec_msgs.msg import RigState
    names = sorted(snapshot.biases)
    msg = RigState(effective_time_us=int(snapshot.effective_time_us), bias_names=names,
                   bias_values=[int(snapshot.biases[n]) for n in names],
                   projector_mode=int(snapshot.projector_mode), band_name=snapshot.band_name,
                   wavelength_nm=float(snapshot.wavelength_nm),
                   bandwidth_nm=float(snapshot.bandwidth_nm), power=float(snapshot.power),
                   sweep_id=int(snapshot.sweep_id), sweep_step=int(snapshot.sweep_step),
                   sweep_band_index=int(snapshot.sweep_band_index))
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg
