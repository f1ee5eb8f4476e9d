"""spectral_node: threshold-sweep multispectral imaging as a ROS 2 action server.

Status (issue 2): the node starts, declares its parameters and publishes a 1 Hz diagnostic
saying it is idle. The ``sweep`` action server (evspec_msgs/SpectralSweep), which drives the
driver's ``set_projector`` / ``set_bias`` services, and the ``spectral/cube`` /
``spectral/rgb`` outputs land with issue 6.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from evspec_driver.ros_utils import (declare_float, declare_int, declare_str,
                                     diagnostic_array, run_node)


class SpectralNode(Node):
    """Orchestrates wavelength and threshold sweeps and publishes multispectral cubes."""

    def __init__(self, **kwargs):
        super().__init__('evspec_spectral', **kwargs)
        self.calibration = declare_str(self, 'calibration', 'portable',
                                       'rig calibration: shipped name or YAML path',
                                       read_only=True)
        self.colour_calibration = declare_str(
            self, 'colour_calibration', '',
            'colour-correction file (white balance + per-channel curve); empty = none',
            read_only=True)
        self.settle_time_us = declare_int(self, 'settle_time_us', 2000, 0, 100000,
                                          'events this soon after a bias change are ignored [us]')
        self.driver_timeout_s = declare_float(self, 'driver_timeout_s', 2.0, 0.05, 60.0,
                                              'a driver service call slower than this aborts '
                                              'the sweep [s]')
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info('ready (idle skeleton; see module docstring)')

    def _publish_diagnostics(self):
        self._diagnostics.publish(diagnostic_array(
            self, 'spectral', DiagnosticStatus.WARN,
            'idle: the sweep action server lands with issue 6',
            {'calibration': self.calibration}))


def main(args=None):
    """Entry point of ``ros2 run evspec_spectral spectral_node``."""
    return run_node(SpectralNode, args, program='spectral_node')
