"""Event packets → scans → depth: the streaming front end shared by depth_node and the tools.

:class:`PacketDecoder` turns the words of one EventPacket (EVT 3.0 or 2.0) into events
and triggers with one streaming decoder per encoding, checks the geometry against the
calibration and counts what it drops. :class:`DepthStream` feeds a
:class:`~.scans.ScanAssembler` and runs the :class:`~.pipeline.DepthEstimator` on every
completed scan; trigger-less scans get their origin from :func:`.origin.refine_origin`
once, and are phase locked from then on. No ROS: tokens (packet headers) are opaque.
"""

from dataclasses import dataclass

import numpy as np

from evspec_driver.core.events import EVENT_DTYPE, TRIGGER_DTYPE

from .origin import refine_origin
from .pipeline import DepthEstimator
from .scans import RigTimeline, ScanAssembler

ENCODINGS = ('evt3', 'evt2')


class PacketError(ValueError):
    """A packet the stream cannot use (encoding, geometry); the message says why."""


class PacketDecoder:
    """Streaming decoder of EventPacket payloads for a sensor of ``width`` × ``height``.

    Raises :class:`PacketError` for an unknown encoding or a packet whose width/height
    differ from the calibration's; events outside the sensor are dropped by the decoder and
    counted in :meth:`counters`.
    """

    def __init__(self, width, height, backend=None):
        from evspec_driver.core.stream_decoder import warm_up_kernels
        self.width = int(width)
        self.height = int(height)
        self.backend = backend
        self._decoders = {}
        self._carried = {}
        warm_up_kernels(backend)   # the decoders are made on the first packet: load now

    def _decoder(self, encoding):
        dec = self._decoders.get(encoding)
        if dec is None:
            if encoding == 'evt3':
                from evspec_driver.core.evt3 import Evt3Decoder
                dec = Evt3Decoder(width=self.width, height=self.height, backend=self.backend)
            elif encoding == 'evt2':
                from evspec_driver.core.evt2 import Evt2Decoder
                dec = Evt2Decoder(width=self.width, height=self.height, backend=self.backend)
            else:
                raise PacketError(f'unknown encoding {encoding!r}; expected one of '
                                  f'{", ".join(ENCODINGS)}')
            self._decoders[encoding] = dec
        return dec

    def decode(self, payload, encoding='evt3', width=None, height=None):
        """Decode one packet's bytes → ``(events EVENT_DTYPE, triggers TRIGGER_DTYPE)``."""
        if encoding not in ENCODINGS:
            raise PacketError(f'unknown encoding {encoding!r}; expected one of '
                              f'{", ".join(ENCODINGS)}')
        if width and height and (int(width), int(height)) != (self.width, self.height):
            raise PacketError(f'packet is {width}x{height}, the calibration '
                              f'{self.width}x{self.height}')
        events, triggers = self._decoder(encoding).decode(payload)
        return events, triggers

    def resync(self):
        """Packets were lost before the next one: every decoder waits for its state again.

        (:meth:`StreamDecoder.resync <evspec_driver.core.stream_decoder.StreamDecoder.
        resync>`: a lost TIME_HIGH would put the next ≤ 4 ms of events 4 096 µs early.)
        """
        for dec in self._decoders.values():
            dec.resync()

    def reset(self):
        """Forget the decoders' time base (after a jump back in time); counters are kept."""
        self._carried = self.counters()
        for dec in self._decoders.values():
            dec.reset()

    def last_time_us(self):
        """Latest sensor time any decoder has seen (TIME_HIGH words included), or None."""
        times = [d.last_time_us for d in self._decoders.values()
                 if getattr(d, 'last_time_us', None) is not None]
        return max(times) if times else None

    def counters(self):
        """Sum the decoder counters over the encodings (dropped words, out of bounds...)."""
        out = dict(self._carried)
        for dec in self._decoders.values():
            for key, value in dec.stats.as_dict().items():
                if isinstance(value, (int, np.integer)):
                    out[key] = out.get(key, 0) + int(value)
        return out


@dataclass
class ScanDepth:
    """A completed scan and its depth (``result`` None for a scan without events)."""

    scan: object
    result: object


class DepthStream:
    """Decoded events in, depth per scan out (see the module docstring).

    ``calib`` / ``config``: for the :class:`DepthEstimator`; the assembler options are
    those of :class:`ScanAssembler`. ``nominal_depth_m``: used only for a trigger-less
    stream that never saw a trigger. ``incremental``: build the time map of trigger /
    phase-locked scans packet by packet as they arrive (numba ``first`` only; the same
    depth), so that only the rest of the pipeline runs when a scan closes.
    """

    def __init__(self, calib, config=None, use_triggers=True, tail_us=1000.0, gap_us=1500.0,
                 nominal_depth_m=1.0, estimator=None, incremental=True):
        self.estimator = estimator or DepthEstimator(calib, config)
        g = self.estimator.geometry
        self.timeline = RigTimeline()
        self.assembler = ScanAssembler(g.frame_period_us, g.active_scan_us, g.scan_start_us,
                                       tail_us=tail_us, use_triggers=use_triggers,
                                       gap_us=gap_us, timeline=self.timeline,
                                       accumulator=self._open_time_map if incremental
                                       else None)
        self.nominal_depth_m = float(nominal_depth_m)

    def _open_time_map(self, origin_us):
        return self.estimator.open_time_map(origin_us)

    def push(self, events, triggers=None, token=None):
        """Add events; return ``(scans, reset)`` — completed scans, not yet processed."""
        if triggers is None:
            triggers = np.zeros(0, TRIGGER_DTYPE)
        return self.assembler.push(events, triggers, token)

    def release_pending(self):
        """Completed scans a newly arrived rig state settled as SCAN (see ``ScanAssembler``)."""
        return self.assembler.release_pending()

    def depth(self, scan, power=None):
        """Depth of one completed :class:`~.scans.Scan` (None for an empty scan).

        ``power``: projector power of the scan (default: the timeline's at its origin).
        """
        if not scan.event_count:
            return None
        origin = scan.origin_us
        if scan.origin_source == 'gap':
            estimate = refine_origin(self.estimator, scan.events, origin, self.nominal_depth_m)
            origin = estimate.origin_us
            scan.origin_us = origin
            self.assembler.lock_phase(origin)
        if power is None:
            power = self.timeline.power_at(origin)
        if self.estimator.accepts_partial(scan.partial, origin):
            # the time map was built packet by packet while the scan arrived
            return self.estimator.depth_from_partial(scan.partial, power=power)
        return self.estimator.depth_from_events(scan.events, origin, power=power)

    def process(self, events, triggers=None, token=None):
        """:meth:`push` then :meth:`depth` on every completed scan → list of ScanDepth."""
        scans, _ = self.push(events, triggers, token)
        return [ScanDepth(s, self.depth(s)) for s in scans]

    def flush(self):
        """Close and process what is open (end of a recording)."""
        return [ScanDepth(s, self.depth(s)) for s in self.assembler.flush()]


def empty_events():
    """Return an empty ``EVENT_DTYPE`` array."""
    return np.zeros(0, EVENT_DTYPE)
