"""evspec_driver: the base of the evspec stack.

Event codecs, the rig model and calibration, the virtual rig (scenes, spectra, pixel and
projector physics), RAW/DAT/bag I/O and the driver node. Everything under ``core`` is pure
numpy / Open3D and never imports rclpy or message packages.
"""
