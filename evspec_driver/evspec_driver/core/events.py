"""Event record types shared by every codec, the virtual rig and the consumers.

Change-detection (CD) events and external-trigger events are kept in two separate
structured arrays, the layout OpenEB / Metavision users know:

- ``EVENT_DTYPE``: ``t`` sensor time [us] as int64 (rollover-extended), ``x``/``y`` pixel
  column/row [pixels] as uint16, ``p`` polarity as uint8 (1 = ON, brighter; 0 = OFF).
- ``TRIGGER_DTYPE``: ``t`` sensor time [us] int64, ``id`` trigger channel uint8,
  ``p`` edge uint8 (1 = rising, 0 = falling).
"""

import numpy as np

EVENT_DTYPE = np.dtype([('t', '<i8'), ('x', '<u2'), ('y', '<u2'), ('p', 'u1')])
TRIGGER_DTYPE = np.dtype([('t', '<i8'), ('id', 'u1'), ('p', 'u1')])


def empty_events(count=0):
    """Return a zeroed CD event array of ``count`` records (dtype ``EVENT_DTYPE``)."""
    return np.zeros(count, dtype=EVENT_DTYPE)


def empty_triggers(count=0):
    """Return a zeroed trigger array of ``count`` records (dtype ``TRIGGER_DTYPE``)."""
    return np.zeros(count, dtype=TRIGGER_DTYPE)
