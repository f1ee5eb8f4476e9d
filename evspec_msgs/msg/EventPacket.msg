# A packet of raw event-camera words, exactly as the sensor emitted them.
#
# Field for field the same as event_camera_msgs/EventPacket of the ROS event-camera
# ecosystem (metavision_driver, libcaer_driver), so its decoders, viewers and bag tools
# apply unchanged. Produced by evspec_driver/driver_node (virtual rig, RAW/DAT replay,
# bag replay, or a real camera); consumed by evspec_depth/depth_node and
# evspec_spectral/spectral_node, which decode the words themselves.
#
# Time: header.stamp is the ROS time [s, ns] at which the driver closed the packet
# (node clock, so use_sim_time works on replay). Sensor time [us] lives inside the
# words: decode them and extend the 24-bit EVT 3.0 clock past its rollover.

std_msgs/Header header   # stamp: ROS time the packet was closed; frame_id: camera optical frame

uint32 height            # sensor height [pixels]
uint32 width             # sensor width [pixels]
uint64 seq               # packet sequence number, +1 per packet; a gap means packets were lost
uint64 time_base         # for "evt3"/"evt2": undefined (0); sensor time must be decoded from the words

# Encoding of the bytes in `events`:
string ENCODING_EVT3 = "evt3"   # Prophesee EVT 3.0: little-endian 16-bit words (canonical)
string ENCODING_EVT2 = "evt2"   # Prophesee EVT 2.0: little-endian 32-bit words (accepted)
string encoding

bool is_bigendian        # byte order of the words; false for evt3/evt2 as Prophesee emits them
uint8[] events           # the raw words; length is a multiple of 2 (evt3) or 4 (evt2) bytes
