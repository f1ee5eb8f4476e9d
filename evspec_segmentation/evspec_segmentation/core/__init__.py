"""Pure-numpy cores of evspec_segmentation (no rclpy, no message packages)."""
