# Default parameters of segmentation_node (see README.md for units and ranges)
evspec_segmentation:
  ros__parameters:
    model: ''               # empty = the shipped RGBD model (models/rgbd.npz)
    sync_tolerance_s: 0.5   # [s] largest stamp difference of a paired RGB and depth image
    depth_weight: -1.0      # [1/m] depth against colour in the graph segmentation; -1 = the model's
    overlay_alpha: 0.5      # share of the label colour in segmentation/overlay
    queue_size: 2           # [frames] waiting for the classifier (drop-oldest, counted)
    max_pending: 8          # [frames] unpaired frames kept per stream
    stream_timeout_s: 2.0   # [s] silence that marks a stream as stopped in /diagnostics
    use_cube: true          # also take colour from spectral/cube (R, G, B bands)
