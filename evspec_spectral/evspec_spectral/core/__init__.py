"""Pure-numpy cores of evspec_spectral (no rclpy, no message packages)."""
