"""raw_to_bag / bag_to_raw: Prophesee RAW or DAT files <-> rosbag2 bags of EventPackets.

``raw_to_bag IN OUT``: one EVT 3.0 EventPacket per ``--packet-us`` of sensor time (EVT 3.0
words passed through unchanged, EVT 2.0 / DAT transcoded); header stamps and bag times are
the packet's first sensor time (+ ``--stamp-offset`` seconds). ``bag_to_raw IN OUT``: the
packets of one event topic back into an EVT 3.0 RAW file. Last stdout line: JSON summary.
Errors (missing / corrupt input, existing output, a bag without events): exit code 2 and one
line on stderr naming the file and the problem.
"""

import argparse
import json
import sys
import time


def _fail(tool, error):
    print(f'{tool}: {error}', file=sys.stderr)
    return 2


def raw_to_bag(input_path, output_path, packet_us=1000, topic='/events',
               frame_id='evspec_camera_optical_frame', stamp_offset_s=0.0, states=(),
               camera_infos=()):
    """Convert; return a summary dict. Raises CodecError / BagError / OSError.

    ``states``: RigSnapshots to record on ``/rig_state`` (stamped at their effective sensor
    time); ``camera_infos``: ``(topic, camera_info_fields)`` pairs recorded once, latched.
    """
    import numpy as np

    from evspec_driver.core.bags import (BagWriter, QosProfile, camera_info_record,
                                         rig_state_record, typestore)
    from evspec_driver.core.event_sources import RecordingSource

    source = RecordingSource(input_path, packet_time_us=packet_us)
    store = typestore()
    packet_type = store.types['evspec_msgs/msg/EventPacket']
    header_type = store.types['std_msgs/msg/Header']
    time_type = store.types['builtin_interfaces/msg/Time']
    packets = events = 0
    offset_ns = int(stamp_offset_s * 1e9)
    with BagWriter(output_path) as writer:
        writer.add_topic(topic, 'evspec_msgs/msg/EventPacket',
                         QosProfile('best_effort', 'volatile', 'keep_last', 100))
        latched = QosProfile('reliable', 'transient_local', 'keep_last', 16)
        for info_topic, fields in camera_infos:
            writer.add_topic(info_topic, 'sensor_msgs/msg/CameraInfo', latched)
            writer.write_message(info_topic, offset_ns, camera_info_record(fields, offset_ns))
        pending = sorted(states, key=lambda s: s.effective_time_us)
        if pending:
            writer.add_topic('/rig_state', 'evspec_msgs/msg/RigState', latched)
        for _, chunk in source.items():
            while pending and pending[0].effective_time_us <= max(chunk.last_time_us, 0):
                state = pending.pop(0)
                stamp = offset_ns + state.effective_time_us * 1000
                writer.write_message('/rig_state', stamp,
                                     rig_state_record(state, stamp, frame_id))
            stamp_ns = offset_ns + chunk.first_time_us * 1000
            sec, nanosec = divmod(stamp_ns, 1_000_000_000)
            msg = packet_type(header=header_type(stamp=time_type(sec=sec, nanosec=nanosec),
                                                 frame_id=frame_id),
                              height=source.height or 0, width=source.width or 0, seq=packets,
                              time_base=0, encoding='evt3', is_bigendian=False,
                              events=np.frombuffer(chunk.payload, np.uint8))
            writer.write_message(topic, stamp_ns, msg)
            packets += 1
            events += chunk.event_count
        for state in pending:  # changes after the last event still describe the recording
            stamp = offset_ns + state.effective_time_us * 1000
            writer.write_message('/rig_state', stamp, rig_state_record(state, stamp, frame_id))
    return {'input': str(input_path), 'out': str(output_path), 'format': source.format,
            'packets': packets, 'events': events, 'width': source.width,
            'height': source.height, 'decoder': source.stats.as_dict()}


def bag_to_raw(input_path, output_path, topic=None):
    """Convert; return a summary dict. Raises BagError / OSError."""
    from pathlib import Path

    from evspec_driver.core.event_sources import BagEventSource, BagPacket
    from evspec_driver.core.raw_writer import RawWriter

    if Path(output_path).exists():
        raise FileExistsError(f'{output_path}: already exists')
    source = BagEventSource(input_path, topic)
    packets = events = 0
    with RawWriter(output_path, source.width, source.height, plugin_name='evspec_bag_to_raw',
                   source_bag=Path(input_path).name) as writer:
        for _, item in source.items():
            if isinstance(item, BagPacket):
                writer.write(item.chunk.payload)
                packets += 1
                events += item.chunk.event_count
    source.close()
    return {'input': str(input_path), 'out': str(output_path), 'topic': source.event_topic,
            'packets': packets, 'events': events, 'bad_packets': source.bad_packets,
            'width': source.width, 'height': source.height}


def main_raw_to_bag(argv=None):
    """Entry point of ``ros2 run evspec_driver raw_to_bag``."""
    parser = argparse.ArgumentParser(prog='raw_to_bag', description=__doc__.split('\n\n')[0])
    parser.add_argument('input', help='RAW (EVT 3.0 / 2.0) or DAT file')
    parser.add_argument('out', help='new bag folder')
    parser.add_argument('--packet-us', type=int, default=1000, help='sensor time per packet')
    parser.add_argument('--topic', default='/events')
    parser.add_argument('--frame-id', default='evspec_camera_optical_frame')
    parser.add_argument('--stamp-offset', type=float, default=0.0,
                        help='added to sensor time for header stamps [s]')
    args = parser.parse_args(argv)
    if args.packet_us <= 0:
        parser.error('--packet-us must be > 0')
    started = time.perf_counter()
    try:
        summary = raw_to_bag(args.input, args.out, args.packet_us, args.topic, args.frame_id,
                             args.stamp_offset)
    except (ValueError, OSError) as error:
        return _fail('raw_to_bag', error)
    summary['seconds'] = round(time.perf_counter() - started, 3)
    print(json.dumps(summary))
    return 0


def main_bag_to_raw(argv=None):
    """Entry point of ``ros2 run evspec_driver bag_to_raw``."""
    parser = argparse.ArgumentParser(prog='bag_to_raw', description=__doc__.split('\n\n')[0])
    parser.add_argument('input', help='bag folder')
    parser.add_argument('out', help='RAW file to create')
    parser.add_argument('--topic', default=None, help='EventPacket topic; default the only one')
    args = parser.parse_args(argv)
    try:
        summary = bag_to_raw(args.input, args.out, args.topic)
    except (ValueError, OSError) as error:
        return _fail('bag_to_raw', error)
    print(json.dumps(summary))
    return 0
