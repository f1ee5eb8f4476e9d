"""Command-line tools of evspec_driver (each prints one JSON object as its last line)."""
