"""evspec_segmentation."""
