# Default parameters of spectral_node (meaning, units and ranges: README.md, "Parameters")
evspec_spectral:
  ros__parameters:
    mode: live                      # live | replay
    calibration: portable           # rig calibration (shipped name or YAML path)
    colour_calibration: ''          # YAML from spectral_eval --calibration-out; '' = none
    reference_file: ''              # flat field .npz; '' = the one the colour calibration names
    cube_stage: curve               # raw | curve
    settle_time_us: 0               # a real Gen3.1 wants ~1000-2000
    driver_timeout_s: 2.0
    step_timeout_s: 3.0
    projector_power: 1.0
    use_operating_point: true
    operating_biases: ''            # e.g. "bias_fo=1800, bias_diff_on=1800"; '' = automatic
    flash_timing: trigger           # trigger | period
    adaptive_coarse_fraction: 1.0
    adaptive_min_reflectance: 0.02
    adaptive_batch: 1
    replay_sweep_bias: ''           # '' = infer from the recorded rig_state
    replay_idle_s: 1.0
    rgb_exposure: 1.0
    frame_id: evspec_camera_optical_frame
    event_camera_topic: event_camera/events   # event_camera_msgs/EventPacket (metavision_driver), when installed; '' = off
    events_history: 500                       # packets kept while busy [1-10000]; 2000 on a loaded bag replay
