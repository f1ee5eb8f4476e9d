# Default parameters of segmentation_node
evspec_segmentation:
  ros__parameters:
    model: ''
    sync_tolerance_s: 0.5
    depth_weight: 1.0
