"""Generate the sample recordings of ``bags/`` with the stack's own components.

``python bags/generate_bags.py [--only NAME] [--out DIR]`` (inside ``source env.sh``) writes
each bag as ``DIR/NAME/metadata.yaml`` + ``DIR/NAME/NAME.mcap`` (rosbag2, MCAP storage,
zstd-compressed chunks, message definitions embedded), leaving the bag's README.md alone.
Deterministic: every scene, rig and noise source is seeded; running it twice gives the same
bytes. The last stdout line is JSON: per bag its size, duration and message counts.

What records what (nothing here re-implements the stack):

- the virtual rig (``evspec_driver.core.virtual_rig.VirtualRig``) renders every frame, as
  driver_node's ``sim`` backend does, and the driver's own packetizer
  (``core.packets.EventPacketizer``, 1 ms / 200 000 events, driver_node's defaults) cuts
  its events into EVT 3.0 ``EventPacket`` messages: topic ``/events``, frame
  ``evspec_camera_optical_frame``, ``seq`` +1 per packet from 0;
- every bias or projector change goes to ``/rig_state`` (``core.bags.rig_state_record``)
  with the sensor time from which it applies (``effective_time_us`` = the rig's next frame
  start, what driver_node answers), plus the sweep bookkeeping (sweep id / band / step);
- the spectral sweeps are ``evspec_spectral.core.rig_runner.run_sweep``: the node's
  ``SweepProgram`` (operating point, FLASH per band, one level per step, restore) executed
  on the rig through :class:`RecordingRig`, which records each change and each frame;
- ``/camera_info`` and ``/projector/camera_info`` from the calibration
  (``core.bags.camera_info_record``), and ground truth images recorded once per scene.

Time: sensor time 0 is ROS time :data:`BASE_TIME_NS`. A packet is stamped (header and bag
time) at the end of its last microsecond — when driver_node, in real time, could publish
it — and a rig state at its effective time, so it precedes every event it describes.
"""

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for _package in ('evspec_driver', 'evspec_spectral', 'evspec_segmentation'):
    if str(ROOT / _package) not in sys.path:   # run from a source checkout without install
        sys.path.insert(0, str(ROOT / _package))

BASE_TIME_NS = 1_750_000_000 * 1_000_000_000
"""ROS time of sensor time 0 [ns] (2025-06-15T15:06:40Z): fixed, so the bags are too."""
FRAME_ID = 'evspec_camera_optical_frame'
PACKET_TIME_US = 1000           # driver_node packet_time_us default
MAX_PACKET_EVENTS = 200_000     # driver_node max_packet_events default
MODES = {'OFF': 0, 'SCAN': 1, 'FLASH': 2}


# ------------------------------------------------------------------------------ recorder


class DriverRecorder:
    """Write what driver_node would publish into a bag: packets, rig states, camera infos.

    ``writer``: an open :class:`evspec_driver.core.bags.BagWriter`; ``calib``: the rig's
    :class:`~evspec_driver.core.calibration.Calibration`.
    """

    def __init__(self, writer, calib):
        from evspec_driver.core.bags import QosProfile, typestore
        from evspec_driver.core.packets import EventPacketizer
        self.writer = writer
        self.calib = calib
        self.width, self.height = int(calib.camera.width), int(calib.camera.height)
        self.packetizer = EventPacketizer(PACKET_TIME_US, MAX_PACKET_EVENTS, self.width,
                                          self.height)
        self.seq = 0
        self.events = 0
        self.triggers = 0
        self.last_state = None
        store = typestore()
        self._packet = store.types['evspec_msgs/msg/EventPacket']
        self._header = store.types['std_msgs/msg/Header']
        self._time = store.types['builtin_interfaces/msg/Time']
        # the QoS driver_node offered when these were generated (events_qos(100), keep last
        # 16 for rig_state — now 1000, ros_utils.RIG_STATE_DEPTH —, latched_qos(1))
        writer.add_topic('/events', 'evspec_msgs/msg/EventPacket',
                         QosProfile('best_effort', 'volatile', 'keep_last', 100))
        writer.add_topic('/rig_state', 'evspec_msgs/msg/RigState',
                         QosProfile('reliable', 'transient_local', 'keep_last', 16))
        for topic in ('/camera_info', '/projector/camera_info'):
            writer.add_topic(topic, 'sensor_msgs/msg/CameraInfo',
                             QosProfile('reliable', 'transient_local', 'keep_last', 1))

    @staticmethod
    def ros_time_ns(sensor_us):
        """ROS time [ns] of sensor time ``sensor_us`` [µs]."""
        return BASE_TIME_NS + int(sensor_us) * 1000

    def camera_infos(self):
        """Record both camera infos once, at sensor time 0 (driver_node does at start-up)."""
        from evspec_driver.core.bags import camera_info_record
        from evspec_driver.core.calibration import camera_info_fields
        stamp = self.ros_time_ns(0)
        self.writer.write_message('/camera_info', stamp, camera_info_record(
            camera_info_fields(self.calib, 'camera'), stamp, FRAME_ID))
        self.writer.write_message('/projector/camera_info', stamp, camera_info_record(
            camera_info_fields(self.calib, 'projector'), stamp))

    def state(self, snapshot):
        """Record one RigState, stamped at its effective sensor time."""
        from evspec_driver.core.bags import rig_state_record
        stamp = self.ros_time_ns(snapshot.effective_time_us)
        self.writer.write_message('/rig_state', stamp, rig_state_record(snapshot, stamp,
                                                                        FRAME_ID))
        self.last_state = snapshot

    def frame(self, frame):
        """Packetize one :class:`~evspec_driver.core.virtual_rig.RigFrame` (decoded events)."""
        self._write(self.packetizer.feed(frame.events, frame.triggers))

    def finish(self, rig=None):
        """Read out ``rig``'s tail (events after its last frame) and close the last packet."""
        if rig is not None:
            tail = rig.flush(encode=False)
            if tail is not None:
                self._write(self.packetizer.feed(tail.events, tail.triggers))
        self._write(self.packetizer.flush())

    def _write(self, chunks):
        for chunk in chunks:
            stamp = self.ros_time_ns(chunk.last_time_us + 1)
            sec, nanosec = divmod(stamp, 1_000_000_000)
            msg = self._packet(
                header=self._header(stamp=self._time(sec=sec, nanosec=nanosec),
                                    frame_id=FRAME_ID),
                height=self.height, width=self.width, seq=self.seq, time_base=0,
                encoding='evt3', is_bigendian=False,
                events=np.frombuffer(chunk.payload, np.uint8))
            self.writer.write_message('/events', stamp, msg)
            self.seq += 1
            self.events += chunk.event_count
            self.triggers += chunk.trigger_count


@dataclass
class _SweepContext:
    sweep_id: int
    goal: object
    stepped: bool = False
    restoring: bool = False


class RecordingRig:
    """A VirtualRig seen through the driver: every change → RigState, every frame → packets.

    Offers what ``rig_runner.run_sweep`` uses of a rig (``calibration``, ``width``,
    ``height``, ``biases``, ``projector``, ``time_us``, ``frame``, ``set_biases``,
    ``set_projector``). Inside :meth:`sweep` the states carry the sweep's id, band index and
    step (``-1`` while the operating point is set, on band changes and during the restore).
    """

    def __init__(self, rig, recorder):
        self.rig = rig
        self.recorder = recorder
        self._sweep = None
        self.frames = 0

    def __getattr__(self, name):
        return getattr(self.rig, name)

    def frame(self, encode=None):
        """Simulate the next frame and record its packets."""
        frame = self.rig.frame(encode=False)
        self.recorder.frame(frame)
        self.frames += 1
        return frame

    def set_biases(self, changes=None, effective_time_us=None, **kw):
        """Change biases on the rig (from its next frame start) and record the state."""
        changes = dict(changes or {}, **kw)
        result = self.rig.set_biases(changes, effective_time_us)
        self._announce(biases=changes)
        return result

    def set_projector(self, state=None, effective_time_us=None, **kw):
        """Change the projector on the rig (from its next frame start) and record it."""
        result = self.rig.set_projector(state, effective_time_us, **kw)
        self._announce(projector=True)
        return result

    def announce(self):
        """Record the state in force from the next frame start (the driver's first state)."""
        self._announce()

    def sweep(self, sweep_id, goal, **options):
        """Run ``goal`` with ``rig_runner.run_sweep`` on this rig; return its RigSweep."""
        from evspec_spectral.core.rig_runner import run_sweep
        self._sweep = _SweepContext(int(sweep_id), goal)
        try:
            return run_sweep(self, goal, **options)
        finally:
            self._sweep = None

    def _bookkeeping(self, biases, projector):
        context = self._sweep
        if context is None:
            return 0, -1, -1
        goal = context.goal
        state = self.rig.projector
        flashing = state.mode == 'FLASH' and state.band in goal.bands
        if projector and not flashing and context.stepped:
            context.restoring = True
        if biases and set(biases) - {goal.sweep_bias} and context.stepped:
            context.restoring = True        # operating biases going back: the restore
        if context.restoring or not flashing:
            return context.sweep_id, -1, -1
        band_index = goal.bands.index(state.band)
        if biases and goal.sweep_bias in biases and \
                int(biases[goal.sweep_bias]) in goal.levels:
            context.stepped = True
            return context.sweep_id, band_index, goal.levels.index(int(biases[goal.sweep_bias]))
        return context.sweep_id, band_index, -1

    def _announce(self, biases=None, projector=False):
        from evspec_driver.core.event_sources import RigSnapshot
        state = self.rig.projector
        band = self.rig.calibration.band(state.band) if state.band else None
        on = state.mode != 'OFF'
        sweep_id, band_index, step = self._bookkeeping(biases, projector)
        self.recorder.state(RigSnapshot(
            effective_time_us=self.rig.time_us, biases=dict(self.rig.biases),
            projector_mode=MODES[state.mode], band_name=band.name if band and on else '',
            wavelength_nm=float(band.wavelength_nm) if band and on else 0.0,
            bandwidth_nm=float(band.bandwidth_nm) if band and on else 0.0,
            power=float(state.power) if on else 0.0, sweep_id=sweep_id,
            sweep_step=step, sweep_band_index=band_index))


# --------------------------------------------------------------------------- ground truth


def _image_record(stamp_ns, array, encoding):
    """Build a rosbags ``sensor_msgs/msg/Image`` of an (H, W[, C]) array (little endian)."""
    from evspec_driver.core.bags import typestore
    store = typestore()
    array = np.ascontiguousarray(array)
    height, width = array.shape[:2]
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    header = store.types['std_msgs/msg/Header'](
        stamp=store.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        frame_id=FRAME_ID)
    return store.types['sensor_msgs/msg/Image'](
        header=header, height=int(height), width=int(width), encoding=encoding,
        is_bigendian=0, step=int(array.nbytes // height),
        data=np.frombuffer(array.astype(array.dtype.newbyteorder('<')).tobytes(), np.uint8))


def srgb8_from_linear(linear):
    """(H, W, 3) linear reflectance → sRGB-encoded uint8 (IEC 61966-2-1), NaN → 0."""
    x = np.clip(np.nan_to_num(np.asarray(linear, np.float64), nan=0.0), 0.0, 1.0)
    encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(encoded * 255.0).astype(np.uint8)


TRUTH_TOPICS = {
    '/ground_truth/depth': 'sensor_msgs/msg/Image',
    '/ground_truth/labels': 'sensor_msgs/msg/Image',
    '/ground_truth/reflectance': 'sensor_msgs/msg/Image',
    '/ground_truth/rgb': 'sensor_msgs/msg/Image',
}


def add_truth_topics(writer, names):
    """Declare ground-truth topics, latched like camera infos (reliable, transient local)."""
    from evspec_driver.core.bags import QosProfile
    for name in names:
        writer.add_topic(name, TRUTH_TOPICS[name],
                         QosProfile('reliable', 'transient_local', 'keep_last', 1))


def write_truth(writer, rig, sensor_us, rgb=False):
    """Record the rig's scene ground truth at ``sensor_us``: depth, labels, reflectance (+rgb).

    depth 32FC1 [m] (NaN = no surface), labels mono8 (0 background / 1 leaf / 2 branch),
    reflectance 32FC<B> (band reflectance in the rig's band order), rgb rgb8 (sRGB of the
    R, G, B band reflectance; portable rig only).
    """
    truth = rig.ground_truth()
    stamp = DriverRecorder.ros_time_ns(sensor_us)
    reflectance = np.asarray(truth['reflectance'], np.float32)
    writer.write_message('/ground_truth/depth', stamp,
                         _image_record(stamp, np.asarray(truth['depth'], np.float32), '32FC1'))
    writer.write_message('/ground_truth/labels', stamp,
                         _image_record(stamp, np.asarray(truth['label'], np.uint8), 'mono8'))
    writer.write_message('/ground_truth/reflectance', stamp,
                         _image_record(stamp, reflectance, f'32FC{reflectance.shape[2]}'))
    if rgb:
        names = list(truth['band_names'])
        linear = np.stack([reflectance[..., names.index(b)] for b in 'RGB'], axis=-1)
        writer.write_message('/ground_truth/rgb', stamp,
                             _image_record(stamp, srgb8_from_linear(linear), 'rgb8'))


# ---------------------------------------------------------------------------------- bags


@dataclass(frozen=True)
class CanopyConfig:
    """The Masoala-style canopy sequence (README: bags/masoala_canopy)."""

    seed: int = 29                  # a held-out (test) scene of the segmentation split
    scans: int = 6                  # SCAN frames before the sweep (0.1 s)
    scans_after: int = 1            # SCAN frames after it (the replay sees the sweep end)
    sweep_bias: str = 'bias_pr'
    start: int = 1800
    stop: int = 975
    steps: int = 30
    flashes_per_step: int = 2
    method: int = 0                 # THRESHOLD
    roi: tuple = None
    # the OFF threshold raised for the whole recording: with the Gen3.1 default (221) a
    # canopy scan's OFF events ran the sensor's readout at its limit for 1.6 ms at a time
    # and delayed the ON events (depth RMSE 2.72 cm); 150 halves the OFF events
    # (evspec_depth README, "Readout saturation")
    bias_diff_off: int = 150        # evspec_driver.core.biases.DENSE_SCENE_BIAS_DIFF_OFF


@dataclass(frozen=True)
class LabConfig:
    """The lab session (README: bags/lab_panels)."""

    seed: int = 1
    distance_m: float = 0.6
    sweep_bias: str = 'bias_pr'
    start: int = 1700
    stop: int = 1150
    steps: int = 40
    flashes_per_step: int = 1
    panel_window_px: int = 16       # square window in the middle of each panel
    grey_window_rows: int = 8       # grey-row windows: three patches wide, this tall
    idle_frames: int = 1            # projector-off frames between sweeps


def canopy_distance(seed):
    """Return the scene distance the segmentation dataset draws for ``seed`` [m]."""
    from evspec_segmentation.core.dataset import paper_split
    for spec in sum(paper_split(), []):
        if spec.seed == seed:
            return spec.distance_m
    raise ValueError(f'seed {seed} is not one of the paper split scenes')


def record_canopy(path, config=CanopyConfig()):
    """Canopy: ``scans`` depth scans, one RGB threshold sweep, ``scans_after`` scans."""
    from evspec_driver.core import calibration as cal
    from evspec_driver.core import projector as pj
    from evspec_driver.core import scenes
    from evspec_driver.core.bags import BagWriter
    from evspec_driver.core.virtual_rig import VirtualRig
    from evspec_spectral.core.sweep import DEFAULT_OPERATING_POINTS, validate_goal

    calib = cal.load_calibration('portable')
    distance = canopy_distance(config.seed)
    scene = scenes.make_scene('canopy', seed=config.seed, distance_m=distance)
    rig = VirtualRig(scene, calib, seed=config.seed, encode=False, roi=config.roi,
                     projector=pj.ProjectorState('SCAN'))
    rig.set_biases({'bias_diff_off': config.bias_diff_off})
    goal = validate_goal((), config.sweep_bias, config.start, config.stop, config.steps,
                         config.flashes_per_step, config.method, calib.band_names,
                         rig.biases, DEFAULT_OPERATING_POINTS[('portable', config.sweep_bias)])
    with BagWriter(path, compression='zstd') as writer:
        recorder = DriverRecorder(writer, calib)
        add_truth_topics(writer, TRUTH_TOPICS)
        recorder.camera_infos()
        write_truth(writer, rig, 0, rgb=True)
        recording = RecordingRig(rig, recorder)
        recording.announce()
        for _ in range(config.scans):
            recording.frame()
        sweep_start_us = rig.time_us
        result = recording.sweep(1, goal, stage='raw')
        sweep_end_us = rig.time_us
        for _ in range(config.scans_after):
            recording.frame()
        recorder.finish(rig)
    return {'scene': 'canopy', 'seed': config.seed, 'distance_m': distance,
            'rig': calib.name, 'label_fractions': rig.render.label_fractions(),
            'sweep': {'bias': goal.sweep_bias, 'start': goal.start, 'stop': goal.stop,
                      'steps': goal.steps, 'flashes_per_step': goal.flashes_per_step,
                      'method': goal.method_name, 'bands': list(goal.bands),
                      'operating_biases': goal.operating_biases,
                      'start_us': sweep_start_us, 'end_us': sweep_end_us,
                      'flashes_used': int(result.cube.flashes)},
            'frames': recording.frames, 'events': recorder.events,
            'triggers': recorder.triggers, 'packets': recorder.seq}


def _centre_window(mask, size):
    ys, xs = np.nonzero(mask)
    cx, cy = int(round(xs.mean())), int(round(ys.mean()))
    return (cx - size // 2, cy - size // 2, int(size), int(size))


def lab_windows(calib, config=LabConfig()):
    """Sensor windows of the lab session: [(name, scene name, (x0, y0, w, h))].

    Two windows over the chart's grey row (patches 19–21 and 22–24, ``grey_window_rows``
    tall) and one ``panel_window_px`` square in the middle of each material panel.
    """
    from evspec_driver.core import scenes, spectra
    chart = scenes.make_scene('color_chart', distance_m=config.distance_m).render(calib)
    panels = scenes.make_scene('material_panels', distance_m=config.distance_m).render(calib)
    windows = []
    for first in (19, 22):
        masks = [chart.material_id == spectra.material_id(f'checker_{i:02d}')
                 for i in range(first, first + 3)]
        ys, xs = np.nonzero(np.logical_or.reduce(masks))
        cy = int(round(ys.mean()))
        rows = config.grey_window_rows
        windows.append((f'greys_{first}_{first + 2}', 'color_chart',
                        (int(xs.min()), cy - rows // 2, int(xs.max()) + 1 - int(xs.min()),
                         rows)))
    for material in scenes.PANEL_MATERIALS:
        windows.append((material, 'material_panels',
                        _centre_window(panels.material_id == spectra.material_id(material),
                                       config.panel_window_px)))
    return windows


def record_lab(path, config=LabConfig()):
    """Lab session: flat field per window, then the chart's grey row, then the panels."""
    from evspec_driver.core import calibration as cal
    from evspec_driver.core import projector as pj
    from evspec_driver.core import scenes
    from evspec_driver.core.bags import BagWriter
    from evspec_driver.core.virtual_rig import VirtualRig
    from evspec_spectral.core.sweep import DEFAULT_OPERATING_POINTS, validate_goal

    calib = cal.load_calibration('lab')
    distance = config.distance_m
    built = {'reference_99': scenes.make_scene('plane', distance_m=distance,
                                               material='reference_99'),
             'color_chart': scenes.make_scene('color_chart', distance_m=distance),
             'material_panels': scenes.make_scene('material_panels', distance_m=distance)}
    windows = lab_windows(calib, config)
    acts = [('reference_99', [(n, roi) for n, _, roi in windows]),
            ('color_chart', [(n, roi) for n, s, roi in windows if s == 'color_chart']),
            ('material_panels', [(n, roi) for n, s, roi in windows if s == 'material_panels'])]
    off = pj.ProjectorState('OFF', power=0.0)
    operating = DEFAULT_OPERATING_POINTS[('lab', config.sweep_bias)]
    sweeps = []
    with BagWriter(path, compression='zstd') as writer:
        recorder = DriverRecorder(writer, calib)
        add_truth_topics(writer, ('/ground_truth/depth', '/ground_truth/labels',
                                  '/ground_truth/reflectance'))
        recorder.camera_infos()
        rig, recording, t_us = None, None, 0
        for scene_name, act_windows in acts:
            for k, (window, roi) in enumerate(act_windows):
                if rig is not None:
                    for _ in range(config.idle_frames):
                        recording.frame()
                    recorder.finish(rig)
                    t_us = rig.time_us
                rig = VirtualRig(built[scene_name], calib, seed=config.seed, encode=False,
                                 roi=roi, projector=off, start_time_us=t_us)
                recording = RecordingRig(rig, recorder)
                if k == 0:
                    write_truth(writer, rig, t_us)        # a new scene in front of the rig
                if recorder.last_state is None:
                    recording.announce()
                goal = validate_goal((), config.sweep_bias, config.start, config.stop,
                                     config.steps, config.flashes_per_step, 0,
                                     calib.band_names, rig.biases, operating)
                start_us = rig.time_us
                result = recording.sweep(len(sweeps) + 1, goal, stage='raw')
                sweeps.append({'sweep_id': len(sweeps) + 1, 'scene': scene_name,
                               'window': window, 'roi': list(roi), 'start_us': start_us,
                               'end_us': rig.time_us, 'flashes_used': int(result.cube.flashes)})
        for _ in range(config.idle_frames):
            recording.frame()
        recorder.finish(rig)
    return {'scenes': list(built), 'rig': calib.name, 'seed': config.seed,
            'distance_m': distance,
            'sweep': {'bias': config.sweep_bias, 'start': config.start, 'stop': config.stop,
                      'steps': config.steps, 'flashes_per_step': config.flashes_per_step,
                      'method': 'threshold', 'bands': list(calib.band_names),
                      'operating_biases': operating},
            'sweeps': sweeps, 'events': recorder.events, 'triggers': recorder.triggers,
            'packets': recorder.seq}


BAGS = {'masoala_canopy': record_canopy, 'lab_panels': record_lab}


# ---------------------------------------------------------------------------------- main


def bag_summary(folder):
    """Size [bytes], duration [s], per-topic counts and the .mcap's SHA-256 of a bag."""
    from evspec_driver.core.bags import BagReader
    folder = Path(folder)
    with BagReader(folder) as reader:
        counts = {t.name: t.count for t in reader.topics()}
        duration_s = (reader.end_time_ns - reader.start_time_ns) / 1e9
    files = [p for p in sorted(folder.iterdir()) if p.name != 'README.md']
    mcap = next(p for p in files if p.suffix == '.mcap')
    return {'bytes': sum(p.stat().st_size for p in files), 'duration_s': round(duration_s, 6),
            'messages': sum(counts.values()), 'counts': counts,
            'sha256': hashlib.sha256(mcap.read_bytes()).hexdigest()}


def generate(name, out, **config):
    """Record bag ``name`` into ``out/name`` (replacing its metadata.yaml and .mcap)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / name
    with tempfile.TemporaryDirectory(dir=out, prefix=f'.{name}.') as tmp:
        staging = Path(tmp) / name
        started = time.perf_counter()
        info = BAGS[name](staging, **config)
        target.mkdir(exist_ok=True)
        for old in target.iterdir():
            if old.name != 'README.md' and old.is_file():
                old.unlink()
        for new in staging.iterdir():
            shutil.move(str(new), str(target / new.name))
    info.update(bag_summary(target))
    info['seconds'] = round(time.perf_counter() - started, 1)
    return info


def main(argv=None):
    """Command line: ``generate_bags.py [--only NAME] [--out DIR]``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', choices=sorted(BAGS), action='append',
                        help='generate only this bag (repeatable); default all')
    parser.add_argument('--out', default=str(HERE), help='folder of the bags (default: '
                        'the folder of this script)')
    args = parser.parse_args(argv)
    summary = {}
    for name in args.only or list(BAGS):
        info = generate(name, args.out)
        print(f'{name}: {info["bytes"] / 1e6:.2f} MB, {info["duration_s"]:.3f} s, '
              f'{info["messages"]} messages, {info["seconds"]} s', flush=True)
        summary[name] = info
    print(json.dumps(summary, sort_keys=True))
    return 0


if __name__ == '__main__':
    sys.exit(main())
