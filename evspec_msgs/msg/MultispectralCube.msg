# A multispectral reflectance cube, pixel-aligned with the depth image (same sensor).
#
# Produced by evspec_spectral/spectral_node at the end of a completed sweep (never for a
# cancelled or failed one); consumed by evspec_segmentation/segmentation_node and by users.
# One band-major plane per band: value of pixel (row v, column u) in band b is
# reflectance[(b * height + v) * width + u].

std_msgs/Header header            # stamp: ROS time the sweep finished; frame_id: camera optical frame

uint32 height                     # [pixels]
uint32 width                      # [pixels]

string[] band_names               # one per band, e.g. "red", "green", "blue"
float32[] wavelengths_nm          # centre wavelength per band [nm]
float32[] bandwidths_nm           # FWHM per band [nm]

float32[] reflectance             # band-major [bands x height x width], relative reflectance [0..1+]; NaN = no estimate

# How the cube was estimated (same values as SpectralSweep goal.method)
uint8 METHOD_THRESHOLD = 0        # full threshold sweep: highest firing bias step per pixel
uint8 METHOD_COUNTING = 1         # event-counting baseline (Bajestani & Beltrame, WACV 2023)
uint8 METHOD_ADAPTIVE = 2         # adaptive threshold sweep (fewer flashes)
uint8 method

string sweep_bias                 # which bias was swept, e.g. "bias_diff_on"
float32 capture_duration_s        # wall (sensor) time the capture took [s]
string reference                  # normalisation reference, e.g. "panel_99" or "none"
