# ros2 bag play bags/masoala_canopy --qos-profile-overrides-path bags/qos_overrides.yaml
# The bags record rig_state with the keep-last-16 history driver_node offered when they
# were made; driver_node now offers 1000 (evspec_driver ros_utils.RIG_STATE_DEPTH) so that
# a subscriber that falls behind during a sweep does not lose bias / projector changes.
/rig_state:
  reliability: reliable
  durability: transient_local
  history: keep_last
  depth: 1000
