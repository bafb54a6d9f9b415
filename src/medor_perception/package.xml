<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>medor_perception</name>
  <version>0.1.0</version>
  <description>Garment mesh reconstruction from one depth image (GarmentNets-style) with test-time fine-tuning, perception_node.</description>
  <maintainer email="medor-dev@example.com">MEDOR developers</maintainer>
  <license>Apache-2.0</license>

  <!-- a skeleton so far: its module imports nothing (tools/check_packaging.py checks it) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
