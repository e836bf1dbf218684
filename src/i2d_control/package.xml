<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>i2d_control</name>
  <version>0.1.0</version>
  <description>PID path follower: turns the planner's waypoint Path into speed and yaw-rate commands.</description>
  <maintainer email="dev@imagine-to-drive.invalid">imagine-to-drive developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>i2d_interfaces</exec_depend>
  <exec_depend>i2d_common</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
