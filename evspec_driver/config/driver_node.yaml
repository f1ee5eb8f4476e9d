# Default parameters of driver_node (Gen3.1 bias defaults from OpenEB)
evspec_driver:
  ros__parameters:
    backend: sim
    calibration: portable
    frame_id: evspec_camera_optical_frame
    packet_time_us: 1000
    bias_diff_on: 384
    bias_diff_off: 221
    bias_fo: 1477
    bias_hpf: 1499
    bias_pr: 1250
    bias_refr: 1500
