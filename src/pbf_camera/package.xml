<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pbf_camera</name>
  <version>0.1.0</version>
  <description>Coaxial melt-pool camera node (Basler pylon, OpenCV device or video, image folder) publishing MeltPoolFrame.</description>
  <maintainer email="pbf-dev@example.org">PBF spatial control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>pbf_interfaces</exec_depend>
  <exec_depend>pbf_core</exec_depend>
  <exec_depend>pbf_tools</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <!-- pypylon (Basler pylon) has no rosdep key: pip install pypylon (ros2_ws/requirements) -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>pbf_voxelizer</test_depend>
  <test_depend>pbf_silc</test_depend>
  <test_depend>pbf_sim_plant</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
