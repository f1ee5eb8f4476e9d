"""segmentation_node: leaf / branch / background masks from RGB-D.

Status (issue 2): the node starts, declares its parameters and publishes a 1 Hz diagnostic
saying it is idle. Pairing ``spectral/rgb`` with ``depth/image`` and publishing
``segmentation/labels`` / ``segmentation/overlay`` land with issue 7.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from evspec_driver.ros_utils import declare_float, declare_str, diagnostic_array, run_node


class SegmentationNode(Node):
    """Fuses an RGB image and a depth image into a per-pixel material label map."""

    def __init__(self, **kwargs):
        super().__init__('evspec_segmentation', **kwargs)
        self.model = declare_str(self, 'model', '',
                                 'segment classifier weights; empty = the shipped model',
                                 read_only=True)
        self.sync_tolerance_s = declare_float(self, 'sync_tolerance_s', 0.5, 0.0, 60.0,
                                              'largest stamp difference of a paired RGB and '
                                              'depth image [s]')
        self.depth_weight = declare_float(self, 'depth_weight', 1.0, 0.0, 100.0,
                                          'weight of depth against colour in the graph '
                                          'segmentation [1/m]')
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info('ready (idle skeleton; see module docstring)')

    def _publish_diagnostics(self):
        self._diagnostics.publish(diagnostic_array(
            self, 'segmentation', DiagnosticStatus.WARN,
            'idle: RGB-D segmentation lands with issue 7', {}))


def main(args=None):
    """Entry point of ``ros2 run evspec_segmentation segmentation_node``."""
    return run_node(SegmentationNode, args, program='segmentation_node')
