"""Console tools of evspec_segmentation (seg_train, seg_eval)."""
