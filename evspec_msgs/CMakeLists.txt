cmake_minimum_required(VERSION 3.8)
project(evspec_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/EventPacket.msg"
  "msg/RigState.msg"
  "msg/MultispectralCube.msg"
  "srv/SetBias.srv"
  "srv/GetBiases.srv"
  "srv/SetProjector.srv"
  "action/SpectralSweep.action"
  DEPENDENCIES std_msgs builtin_interfaces action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
