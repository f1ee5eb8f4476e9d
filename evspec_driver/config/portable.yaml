# evspec rig calibration: "portable" rig (nominal values, not a measured calibration).
#
# Event camera (Prophesee Gen3.1 class, 640x480, 60 deg horizontal FOV) + laser raster
# projector (Sony MP-CL1A class: RGB lasers, resonant MEMS mirror, 720 lines x 1920 samples,
# 60 Hz). Units: metres, microseconds, nanometres. Pixel coordinates follow OpenCV: the
# centre of pixel (0, 0) is at (0, 0). Key-by-key reference: evspec_driver/docs/rig_model.md
name: portable

camera:
  frame_id: evspec_camera_optical_frame
  width: 640                  # [px]
  height: 480                 # [px]
  fx: 554.256258              # [px] = 320 / tan(30 deg): 60 deg HFOV
  fy: 554.256258              # [px] square pixels (46.8 deg VFOV)
  cx: 319.5                   # [px]
  cy: 239.5                   # [px]
  distortion_model: plumb_bob
  distortion: [-0.05, 0.01, 0.0, 0.0, 0.0]   # k1 k2 p1 p2 k3 (mild barrel)

# The projector is an inverse camera: projector pixel (u, v) emits along the ray a camera
# with these intrinsics would see it on. slow_axis 'y' => line = row v (720), sample =
# column u (1920). Samples are finer than lines (fx > fy): 66 deg x 60 deg frame.
projector:
  frame_id: evspec_projector_optical_frame
  width: 1920                 # [samples] along a line (fast axis)
  height: 720                 # [lines] (slow axis)
  fx: 1478.270365             # [px] = 960 / tan(33 deg)
  fy: 623.538291              # [px] = 360 / tan(30 deg)
  cx: 959.5
  cy: 359.5
  distortion_model: plumb_bob
  distortion: [0.0, 0.0, 0.0, 0.0, 0.0]

# Direction: T_cam_from_proj, i.e.  X_cam = R * X_proj + T.
# T = projector optical centre in the camera optical frame [m]; columns of R = projector
# axes in camera axes. Here: projector 10 cm ABOVE the camera (camera y points down, so
# T_y = -0.10; the baseline lies along the projector's slow axis), pitched down by
# atan(0.10 / 0.60) = 9.46 deg so that both optical axes cross at 0.6 m.
extrinsics:
  direction: T_cam_from_proj
  R: [[1.0, 0.0, 0.0],
      [0.0, 0.986393924, 0.164398987],
      [0.0, -0.164398987, 0.986393924]]
  T: [0.0, -0.10, 0.0]        # [m]

scan:
  frame_period_us: 16667      # [us] 60 Hz vsync (= EXT_TRIGGER period)
  active_scan_us: 13000       # [us] lines 0..719; the rest is vertical blanking
  scan_start_us: 0.0          # [us] trigger -> start of line 0
  lines: 720                  # = projector.height (slow axis y)
  samples_per_line: 1920      # = projector.width
  slow_axis: y                # lines are projector rows; line 0 at the top
  fast_axis_law: sinusoidal_bidirectional   # resonant mirror: even lines +u, odd lines -u
  fast_axis_usable_fraction: 0.8            # central 80 % of each half period is drawn
  # line_period_us (derived) = active_scan_us / lines = 18.06 us
  time_map:
    # latency_us(I) = latency_offset_us + sum_i latency_coeffs[i] * I^-(i+1),
    # I = photocurrent relative to the 99 % panel at 1 m, normal incidence, full power.
    # Shipped values are a prior; a calibration fit overwrites them.
    latency_offset_us: 5.0
    latency_coeffs: [2.0]
    line_time_offsets_us: []  # empty, or one offset [us] per line added to its start

illumination:
  kind: laser_scan            # FLASH = one uniform full frame (each point lit for tens of ns)
  source_spectrum: laser      # the band line itself is the source spectrum
  source_temperature_k: null
  chopper_hz: null
  chopper_duty: 0.5

# Relative optical powers (dimensionless, R = 1). bandwidth_nm = FWHM of a Gaussian line.
bands:
  - {name: R, wavelength_nm: 638.0, bandwidth_nm: 2.0, power: 1.0}
  - {name: G, wavelength_nm: 520.0, bandwidth_nm: 2.0, power: 0.7}
  - {name: B, wavelength_nm: 450.0, bandwidth_nm: 2.0, power: 0.8}

projector_modes: ["OFF", "SCAN", "FLASH"]   # quoted: YAML 1.1 reads a bare OFF as false
