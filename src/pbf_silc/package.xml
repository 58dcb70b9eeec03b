<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pbf_silc</name>
  <version>0.1.0</version>
  <description>Spatial iterative learning control node: turns a voxel feature map into the next layer's power table.</description>
  <maintainer email="pbf-dev@example.org">PBF spatial control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>pbf_interfaces</exec_depend>
  <exec_depend>pbf_core</exec_depend>
  <exec_depend>pbf_tools</exec_depend>
  <exec_depend>pbf_scanner_bridge</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
