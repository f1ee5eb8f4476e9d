"""Command-line tools of evspec_driver (installed as console scripts into lib/evspec_driver).

Each tool prints human-readable lines first and one JSON object as the last line of stdout.
Tools here are pure Python + numpy: no rclpy, no message packages.
"""
