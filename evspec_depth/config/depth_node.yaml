# Default parameters of depth_node (ros2 run evspec_depth depth_node --ros-args --params-file ...)
evspec_depth:
  ros__parameters:
    calibration: portable
    time_map_statistic: mean
    min_depth_m: 0.2
    max_depth_m: 3.0
    organized_cloud: true
