# evspec rig calibration: "lab" rig (nominal values, not a measured calibration).
#
# Same event camera as 'portable'; the scene is flooded by a halogen lamp through six 10 nm
# band-pass filters (650-850 nm) and an optical chopper at 100 Hz. There is no scanning
# projector: projector_modes are OFF / FLASH only. Units: metres, microseconds, nanometres.
# Key-by-key reference: evspec_driver/docs/rig_model.md
name: lab

camera:
  frame_id: evspec_camera_optical_frame
  width: 640
  height: 480
  fx: 554.256258              # [px] 60 deg HFOV
  fy: 554.256258
  cx: 319.5
  cy: 239.5
  distortion_model: plumb_bob
  distortion: [-0.05, 0.01, 0.0, 0.0, 0.0]

# The flood source (lamp + fibre/condenser exit) is modelled as a wide "projector": an
# inverse camera at the source position, 90 deg x 80 deg. It gives the shadows and the
# cos(theta)/d^2 fall-off; its grid only parametrises directions (no raster is drawn).
projector:
  frame_id: evspec_projector_optical_frame
  width: 1920
  height: 720
  fx: 960.0                   # [px] = 960 / tan(45 deg)
  fy: 429.031293              # [px] = 360 / tan(40 deg)
  cx: 959.5
  cy: 359.5
  distortion_model: plumb_bob
  distortion: [0.0, 0.0, 0.0, 0.0, 0.0]

# Direction: T_cam_from_proj (X_cam = R * X_proj + T). Source 10 cm above the camera,
# pitched down 9.46 deg (axes cross at 0.6 m), like the portable projector.
extrinsics:
  direction: T_cam_from_proj
  R: [[1.0, 0.0, 0.0],
      [0.0, 0.986393924, 0.164398987],
      [0.0, -0.164398987, 0.986393924]]
  T: [0.0, -0.10, 0.0]

# Not used to draw anything here (no SCAN mode): kept, and validated, so that one file
# format and one set of geometry helpers serve both rigs.
scan:
  frame_period_us: 16667
  active_scan_us: 13000
  scan_start_us: 0.0
  lines: 720
  samples_per_line: 1920
  slow_axis: y
  fast_axis_law: linear
  fast_axis_usable_fraction: 1.0
  time_map:
    latency_offset_us: 5.0
    latency_coeffs: [2.0]
    line_time_offsets_us: []

illumination:
  kind: flood
  source_spectrum: halogen    # blackbody-like tungsten-halogen lamp
  source_temperature_k: 3000.0
  chopper_hz: 100.0           # [Hz] -> FLASH pulse = chopper_duty / chopper_hz = 5000 us
  chopper_duty: 0.5

# Six 10 nm (FWHM) filters: DESIGN's 650/700/750/800/850 nm plus 675 nm at the chlorophyll
# red absorption peak, so the leaf red edge (680-740 nm) is bracketed. power = relative
# filter peak transmission; the halogen spectrum and the sensor QE are applied separately.
bands:
  - {name: NIR650, wavelength_nm: 650.0, bandwidth_nm: 10.0, power: 1.0}
  - {name: NIR675, wavelength_nm: 675.0, bandwidth_nm: 10.0, power: 1.0}
  - {name: NIR700, wavelength_nm: 700.0, bandwidth_nm: 10.0, power: 1.0}
  - {name: NIR750, wavelength_nm: 750.0, bandwidth_nm: 10.0, power: 1.0}
  - {name: NIR800, wavelength_nm: 800.0, bandwidth_nm: 10.0, power: 1.0}
  - {name: NIR850, wavelength_nm: 850.0, bandwidth_nm: 10.0, power: 1.0}

projector_modes: ["OFF", "FLASH"]   # quoted: YAML 1.1 reads a bare OFF as false
