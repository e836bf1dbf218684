<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>i2d_bringup</name>
  <version>0.1.0</version>
  <description>Entry scripts that start and wire the stack (launch is not available), the topic tool standing in for the ros2 CLI, Algorithm 1 (train_i2d), and benchmarks.</description>
  <maintainer email="dev@imagine-to-drive.invalid">imagine-to-drive developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>i2d_interfaces</exec_depend>
  <exec_depend>i2d_common</exec_depend>
  <exec_depend>i2d_sim_bridge</exec_depend>
  <exec_depend>i2d_control</exec_depend>
  <exec_depend>i2d_policy</exec_depend>
  <exec_depend>i2d_world_model</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
