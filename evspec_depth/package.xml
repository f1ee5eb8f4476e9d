<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evspec_depth</name>
  <version>0.1.0</version>
  <description>Depth from event-based structured light: per-pixel scan time maps, line-plane triangulation to REP 118 depth images and PointCloud2, with offline, evaluation and benchmark tools.</description>
  <maintainer email="maintainers@evspec.dev">evspec maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>evspec_msgs</exec_depend>
  <exec_depend>evspec_driver</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-open3d-pip</exec_depend>
  <!-- optional accelerator: without it the numpy paths run (same results, slower) -->
  <exec_depend>python3-numba</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
