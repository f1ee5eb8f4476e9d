# The state of the camera biases and the projector, and the sensor time from which it holds.
#
# Published by evspec_driver/driver_node on every change (reliable, transient local, keep
# last 16) and recorded in bags, so that a replayed sweep describes itself. Consumers
# (depth_node, spectral_node) associate decoded events with the state whose
# effective_time_us is the latest one not after the event's sensor time.

std_msgs/Header header            # stamp: ROS time of the change; frame_id: camera optical frame

uint64 effective_time_us          # sensor time [us] (decoded camera clock, rollover-extended) from which this state applies

# Biases in force (Prophesee Gen3.1 names and integer values). Parallel arrays.
string[] bias_names               # e.g. "bias_diff", "bias_diff_on", "bias_diff_off", "bias_fo", "bias_hpf", "bias_pr", "bias_refr"
int32[] bias_values               # integer bias values [sensor units], same order as bias_names

# Projector mode
uint8 PROJECTOR_OFF = 0           # projector dark
uint8 PROJECTOR_SCAN = 1          # laser raster scan: one spot at a time, frames start at EXT_TRIGGER words (depth)
uint8 PROJECTOR_FLASH = 2         # flood flash (whole field at once) in one band (spectral sweeps)
uint8 projector_mode

string band_name                  # band in use, e.g. "red", "green", "blue", "nir_750"; empty when OFF
float32 wavelength_nm             # centre wavelength of the band [nm]; 0 when OFF
float32 bandwidth_nm              # full width at half maximum of the band [nm]; 0 when OFF
float32 power                     # relative optical power [0..1] of the band

# Sweep bookkeeping (spectral_node sets these through the driver while a sweep runs)
uint32 sweep_id                   # 0 = no sweep running; otherwise an id unique per sweep goal
int32 sweep_step                  # step index within the current band of the sweep; -1 = none
int32 sweep_band_index            # index of the band within the sweep goal; -1 = none
