# Default parameters of spectral_node
evspec_spectral:
  ros__parameters:
    calibration: portable
    colour_calibration: ''
    settle_time_us: 2000
    driver_timeout_s: 2.0
