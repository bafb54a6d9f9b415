<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>medor_planner</name>
  <version>0.1.0</version>
  <description>Random-shooting pick-and-place planner over predicted mesh rollouts, rewards, evaluation harness, planner_node.</description>
  <maintainer email="medor-dev@example.com">MEDOR developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>medor_core</exec_depend>
  <exec_depend>medor_msgs</exec_depend>
  <exec_depend>medor_dynamics</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <!-- python3-torch is Ubuntu's torch; the venv pins torch 2.13.0 from PyPI: requirements-libs.in -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
