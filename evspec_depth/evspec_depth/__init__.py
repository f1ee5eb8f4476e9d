"""evspec_depth."""
