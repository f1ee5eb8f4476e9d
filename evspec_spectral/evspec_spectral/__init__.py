"""evspec_spectral."""
