"""The virtual rig as a driver event source (pure Python, no ROS).

:class:`SimSource` runs :class:`~.virtual_rig.VirtualRig` in a background thread up to
``frames_ahead`` frames ahead of what has been handed out (a real camera streams as it
sees; a simulator must compute a frame before its first event can leave, so it keeps one
ready), cuts every frame into ``packet_time_us`` EVT 3.0 packets and yields them as
``(pace_us, EventChunk)`` like the replay sources, ``pace_us`` being the packet's last
sensor time since the first frame.

Rig changes (:meth:`apply`) take effect from the first frame not yet simulated; the
returned snapshot carries that sensor time as ``effective_time_us``.
"""

import queue
import threading

from .event_sources import PROJECTOR_FLASH, PROJECTOR_OFF, PROJECTOR_SCAN
from .packets import EventPacketizer

_MODE_NAMES = {PROJECTOR_OFF: 'OFF', PROJECTOR_SCAN: 'SCAN', PROJECTOR_FLASH: 'FLASH'}


class SimSource:
    """Live virtual-rig stream for driver_node (see the module docstring)."""

    def __init__(self, calibration, scene='canopy', distance_m=0.8, seed=0,
                 packet_time_us=1000, max_events=200_000, frames_ahead=2, **rig_options):
        from .virtual_rig import VirtualRig
        self.rig = VirtualRig(scene, calibration, seed=seed, encode=False,
                              scene_params={'distance_m': distance_m, 'seed': seed},
                              **rig_options)
        self.width, self.height = self.rig.width, self.rig.height
        self.packetizer = EventPacketizer(packet_time_us, max_events, self.width, self.height)
        self.frames_simulated = 0
        self.last_sim_ms = 0.0
        self.error = None
        self._lock = threading.Lock()
        self._frames = queue.Queue(maxsize=max(1, int(frames_ahead)))
        self._stop = threading.Event()
        self._thread = None
        self.stats = None  # no decoder: the rig's own counters are in rig.totals

    def apply(self, snapshot):
        """Schedule ``snapshot``'s biases and projector state; return it with its start time.

        Raises ``BiasError`` / ``ProjectorError`` (ValueErrors) for a state the rig refuses.
        """
        from .projector import ProjectorState
        with self._lock:
            start_us = self.rig.time_us
            self.rig.set_biases(dict(snapshot.biases), effective_time_us=start_us)
            mode = _MODE_NAMES[snapshot.projector_mode]
            band = snapshot.band_name or None
            if mode == 'OFF':
                state = ProjectorState('OFF', band=None, power=0.0)
            else:
                state = ProjectorState(mode, band=band, power=float(snapshot.power))
            self.rig.set_projector(state, effective_time_us=start_us)
        return snapshot.with_changes(effective_time_us=int(start_us))

    def _simulate(self):
        try:
            while not self._stop.is_set():
                with self._lock:
                    frame = self.rig.frame()
                self.frames_simulated += 1
                self.last_sim_ms = frame.stats.get('sim_ms', 0.0)
                while not self._stop.is_set():
                    try:
                        self._frames.put(frame, timeout=0.05)
                        break
                    except queue.Full:
                        continue
        except Exception as error:  # surfaced to the consumer by items()
            self.error = error
            self._frames.put(None)

    def items(self):
        """Yield ``(pace_us, EventChunk)`` forever (until :meth:`close`)."""
        if self._thread is None:
            # published only once started: a close() racing this start (the node torn
            # down as its producer thread begins) joins a started thread or none — one
            # that starts after the close sees the stop flag and ends at once
            thread = threading.Thread(target=self._simulate, name='virtual_rig', daemon=True)
            thread.start()
            self._thread = thread
        start_us = None
        while not self._stop.is_set():
            try:
                frame = self._frames.get(timeout=0.1)
            except queue.Empty:
                continue
            if frame is None:
                raise self.error
            if start_us is None:
                start_us = frame.t_start_us
            for chunk in self.packetizer.feed(frame.events, frame.triggers):
                yield chunk.last_time_us - start_us, chunk

    def close(self):
        """Stop the simulation thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
