# Default parameters of depth_node (ros2 run evspec_depth depth_node --ros-args --params-file ...)
# Ranges and units: evspec_depth/README.md (parameters table).
evspec_depth:
  ros__parameters:
    calibration: portable
    frame_id: ''
    time_statistic: first
    min_depth_m: 0.2
    max_depth_m: 3.0
    refine: true
    refine_half_window: 5
    outlier_filter: true
    min_support: 1
    surface_support_lines: 1.0
    per_pixel_latency: true
    layer_split: true
    layer_surfaces: true
    envelope: true
    envelope_radius_px: 3
    latency_block_px: 16
    reflectance_max: 1.0
    latency_tolerance_us: 4.0
    pixel_floor: true
    pixel_floor_tolerance_us: 2.0
    use_triggers: true
    scan_tail_us: 600.0
    gap_us: 1500.0
    nominal_depth_m: 1.0
    queue_size: 2
    organized_cloud: true
    publish_points: true
    decode_while_arriving: true     # false: decode every row at the scan's close
    skip_when_behind: true          # false on bag replay: process every scan
    drop_incomplete_scans: false    # true: never publish a scan that lost packets
    events_history: 100             # packets kept while busy; 500+ on bag replay
    event_camera_topic: event_camera/events
    readout_limit_mev_s: 50.0       # the sensor's readout: 1 ms at it = saturated (diagnostics)
    backend: ''
