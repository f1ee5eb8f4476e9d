"""Command-line tools of evspec_spectral (installed as console scripts)."""
