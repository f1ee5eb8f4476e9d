<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evspec_segmentation</name>
  <version>0.1.0</version>
  <description>RGB-D leaf / branch / background segmentation: graph segmentation of the RGB-D vector and a shallow CNN per segment, with training and evaluation tools.</description>
  <maintainer email="maintainers@evspec.dev">evspec maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>evspec_msgs</exec_depend>
  <exec_depend>evspec_driver</exec_depend>
  <exec_depend>evspec_depth</exec_depend>
  <exec_depend>evspec_spectral</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-skimage</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- PyTorch (CPU) is needed only by seg_train and the training tests (pip install
       torch==2.13.0); runtime inference is numpy. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
