"""Safety check: with the project's settings no DDS packet leaves the loopback interface.

Captures RTPS packets (UDP payload starting with b'RTPS') on every non-loopback interface
with tcpdump while two nodes talk, and fails on any. A capture on ``lo`` at the same time is
the positive control: it must see the nodes' RTPS traffic, proving the capture works.
Skips with the reason when tcpdump or the privilege to capture is missing.
"""

import os
import shutil
import subprocess
import time

import pytest
from rclpy.node import Node
from std_msgs.msg import String

RTPS_FILTER = 'udp and udp[8:4] = 0x52545053'  # 'RTPS' magic at the start of the payload


def _is_up(interface):
    flags = int(open(f'/sys/class/net/{interface}/flags').read(), 16)
    return bool(flags & 0x1)  # IFF_UP


def _start_capture(interface):
    process = subprocess.Popen(['tcpdump', '-n', '-l', '-i', interface, RTPS_FILTER],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 10.0
    banner = ''
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        banner += line
        if 'listening on' in line:
            return process
        if process.poll() is not None:
            break
    process.kill()
    pytest.skip(f'tcpdump cannot capture on {interface}: {banner.strip() or "no banner"}')


def _stop_capture(process):
    process.send_signal(2)
    try:
        output, _ = process.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return [line for line in output.splitlines() if line.strip()]


def test_no_dds_packet_leaves_loopback(ros):
    if shutil.which('tcpdump') is None:
        pytest.skip('tcpdump is not installed (make setup installs it as root)')
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    interfaces = [name for name in sorted(os.listdir('/sys/class/net'))
                  if name != 'lo' and _is_up(name)]
    if not interfaces:
        pytest.skip('no non-loopback interface is up; nothing to watch')
    captures = {name: _start_capture(name) for name in interfaces + ['lo']}

    talker = ros.add(Node('dds_check_talker', context=ros.context))
    listener = ros.add(Node('dds_check_listener', context=ros.context))
    heard = []
    listener.create_subscription(String, 'chatter', heard.append, 10)
    publisher = talker.create_publisher(String, 'chatter', 10)
    deadline = time.monotonic() + 4.0
    while time.monotonic() < deadline:
        publisher.publish(String(data='hello'))
        ros.spin_for(0.1)

    packets = {name: _stop_capture(process) for name, process in captures.items()}
    assert heard, 'the nodes did not talk, so the check proves nothing'
    assert packets['lo'], 'positive control failed: no RTPS packet seen on lo'
    leaked = {name: lines[:5] for name, lines in packets.items() if name != 'lo' and lines}
    assert not leaked, f'DDS packets left loopback: {leaked}'
