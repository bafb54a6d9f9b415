<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>medor_dynamics</name>
  <version>0.1.0</version>
  <description>Mesh dynamics for cloth: graph building, GNN and XPBD models, batched rollouts, dynamics_node.</description>
  <maintainer email="medor-dev@example.com">MEDOR developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>medor_core</exec_depend>
  <exec_depend>medor_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- python3-torch is Ubuntu's torch; the venv pins torch 2.13.0 from PyPI: requirements-libs.in -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
