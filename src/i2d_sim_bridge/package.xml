<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>i2d_sim_bridge</name>
  <version>0.1.0</version>
  <description>Simulator bridge over highway-env: a ROS-free driving environment with a front pinhole camera and the paper reward, the sim_bridge node, and the rosbag2 bag_recorder.</description>
  <maintainer email="dev@imagine-to-drive.invalid">imagine-to-drive developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>i2d_interfaces</exec_depend>
  <exec_depend>i2d_common</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
