<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>medor_sim_bridge</name>
  <version>0.1.0</version>
  <description>Simulated cloth world standing in for the camera and the gripper: procedural garments, cloth simulation, depth rendering, episodes, data collection, sim_node.</description>
  <maintainer email="medor-dev@example.com">MEDOR developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>medor_core</exec_depend>
  <exec_depend>medor_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- open3d, pybullet and mujoco have no rosdep keys for Ubuntu noble: pip install -r requirements-libs.in -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
