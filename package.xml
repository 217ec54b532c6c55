<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>worldcloner_ros</name>
  <version>0.1.0</version>
  <description>WorldCloner (Balloch et al., AAMAS 2023) for ROS 2: an interval-based symbolic
    rule model learned online, novelty detection from rule violations, and PPO adaptation
    that mixes real and imagined experience.</description>
  <maintainer email="worldcloner@example.com">worldcloner_ros maintainers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
