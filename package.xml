<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>agrl_ros</name>
  <version>0.1.0</version>
  <description>Attribution-Guided Reinforcement Learning (AGRL): PAE-KAN decision node with LRP-KAN attribution and attribution-sensitivity exploration for autonomous driving.</description>
  <maintainer email="agrl@example.com">agrl_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- torch (CPU build), highway-env, rosbags and captum have no reliable rosdep keys: they are pinned in
       requirements.txt and installed with pip (scripts/setup). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
