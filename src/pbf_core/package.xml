<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pbf_core</name>
  <version>0.1.0</version>
  <description>
    Pure-Python maths of layer-to-layer spatial control for laser powder bed fusion: thermal
    model, layer-domain model, Q/P operators, controllability, scan planning, job files,
    melt-pool features, SILC law and plant simulation. No rclpy.
  </description>
  <maintainer email="pbf-dev@example.org">PBF spatial control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-shapely</exec_depend>
  <exec_depend>python3-defusedxml</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
