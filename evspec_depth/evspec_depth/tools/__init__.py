"""Executables of evspec_depth (``ros2 run evspec_depth <tool>``); each prints one JSON line."""
