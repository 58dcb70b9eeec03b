<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pbf_sim_plant</name>
  <version>0.1.0</version>
  <description>Simulated PBF plant node: runs SCAN job files through the thermal model and publishes coaxial melt-pool frames.</description>
  <maintainer email="pbf-dev@example.org">PBF spatial control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>pbf_interfaces</exec_depend>
  <exec_depend>pbf_core</exec_depend>
  <exec_depend>pbf_tools</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
