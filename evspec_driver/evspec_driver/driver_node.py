"""driver_node: the camera + projector of the evspec stack.

Status (issue 2): the node starts, declares its full parameter set (backend, calibration,
packet closing thresholds and the Gen3.1 biases with their integer ranges) and publishes a
1 Hz diagnostic saying that no backend is streaming yet. The sim / raw / bag backends, the
``events`` / ``rig_state`` / camera-info topics and the bias services land with issue 4.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from evspec_driver.core.biases import BIAS_SPECS
from evspec_driver.ros_utils import declare_int, declare_str, diagnostic_array, run_node

BACKENDS = ('sim', 'raw', 'bag')


class DriverNode(Node):
    """Event-camera + projector driver (backends: virtual rig, RAW/DAT file, rosbag2)."""

    def __init__(self, **kwargs):
        super().__init__('evspec_driver', **kwargs)
        self.backend = declare_str(self, 'backend', 'sim',
                                   f'event source, one of {"/".join(BACKENDS)}', read_only=True)
        if self.backend not in BACKENDS:
            raise ValueError(f'parameter backend={self.backend!r}: expected one of {BACKENDS}')
        self.calibration = declare_str(
            self, 'calibration', 'portable',
            'rig calibration: shipped name (portable, lab) or YAML path', read_only=True)
        self.frame_id = declare_str(self, 'frame_id', 'evspec_camera_optical_frame',
                                    'frame of the camera (REP 103 optical frame)', read_only=True)
        self.packet_time_us = declare_int(self, 'packet_time_us', 1000, 50, 100000,
                                          'close a packet after this much sensor time [us]')
        self.biases = {
            name: declare_int(self, name, spec.default, spec.min_value, spec.max_value,
                              f'{spec.description} [Gen3.1 units]', read_only=spec.read_only)
            for name, spec in BIAS_SPECS.items()
        }
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info('ready (idle skeleton; see module docstring)')

    def _publish_diagnostics(self):
        self._diagnostics.publish(diagnostic_array(
            self, 'backend', DiagnosticStatus.WARN,
            'no backend streaming yet (sim/raw/bag backends land with issue 4)',
            {'backend': self.backend, 'calibration': self.calibration}))


def main(args=None):
    """Entry point of ``ros2 run evspec_driver driver_node``."""
    return run_node(DriverNode, args)
