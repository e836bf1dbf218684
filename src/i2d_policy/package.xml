<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>i2d_policy</name>
  <version>0.1.0</version>
  <description>Planners: the diffusion policy actor (DPA) and a rule-based lane-keeping/lane-changing baseline planner, with the shared action discretisation.</description>
  <maintainer email="dev@imagine-to-drive.invalid">imagine-to-drive developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>i2d_interfaces</exec_depend>
  <exec_depend>i2d_common</exec_depend>
  <exec_depend>i2d_sim_bridge</exec_depend>
  <exec_depend>i2d_control</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
