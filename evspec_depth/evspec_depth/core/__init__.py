"""Pure-numpy cores of evspec_depth (no rclpy, no message packages)."""
