"""depth_node: event-based structured light to REP 118 depth images and PointCloud2.

Status (issue 2): the node starts, declares its parameters and publishes a 1 Hz diagnostic
saying it is idle. Subscribing to ``events`` / ``rig_state`` and publishing ``depth/image``,
``depth/points`` and ``depth/camera_info`` land with issue 5.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from evspec_driver.ros_utils import (declare_bool, declare_float, declare_str,
                                     diagnostic_array, run_node)

TIME_MAP_STATISTICS = ('first', 'last', 'mean', 'median')


class DepthNode(Node):
    """Turns projector scans seen as events into depth images and point clouds."""

    def __init__(self, **kwargs):
        super().__init__('evspec_depth', **kwargs)
        self.calibration = declare_str(self, 'calibration', 'portable',
                                       'rig calibration: shipped name or YAML path',
                                       read_only=True)
        self.time_map_statistic = declare_str(
            self, 'time_map_statistic', 'mean',
            f'per-pixel scan time from its ON events: {"/".join(TIME_MAP_STATISTICS)}')
        if self.time_map_statistic not in TIME_MAP_STATISTICS:
            raise ValueError(f'parameter time_map_statistic={self.time_map_statistic!r}: '
                             f'expected one of {TIME_MAP_STATISTICS}')
        self.min_depth_m = declare_float(self, 'min_depth_m', 0.2, 0.05, 10.0,
                                         'nearer points are invalid (NaN) [m]')
        self.max_depth_m = declare_float(self, 'max_depth_m', 3.0, 0.1, 50.0,
                                         'farther points are invalid (NaN) [m]')
        self.organized_cloud = declare_bool(self, 'organized_cloud', True,
                                            'depth/points as H x W (true) or dense (false)')
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info('ready (idle skeleton; see module docstring)')

    def _publish_diagnostics(self):
        self._diagnostics.publish(diagnostic_array(
            self, 'depth', DiagnosticStatus.WARN,
            'idle: depth from events lands with issue 5',
            {'calibration': self.calibration, 'time_map_statistic': self.time_map_statistic}))


def main(args=None):
    """Entry point of ``ros2 run evspec_depth depth_node``."""
    return run_node(DepthNode, args, program='depth_node')
