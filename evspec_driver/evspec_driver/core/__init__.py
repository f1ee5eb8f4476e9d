"""Pure-numpy cores of evspec_driver (no rclpy, no message packages)."""
