<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>medor_bringup</name>
  <version>0.1.0</version>
  <description>Runners of the MEDOR graph: medor-graph (start, watch and stop the sim-in-the-loop graph), medor-eval (the evaluation table), medor-compare (two set-ups on the same test states), medor-record and medor-replay (rosbag2 MCAP bags with rosbags).</description>
  <maintainer email="medor-dev@example.com">MEDOR developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>medor_core</exec_depend>
  <exec_depend>medor_msgs</exec_depend>
  <exec_depend>medor_sim_bridge</exec_depend>
  <exec_depend>medor_perception</exec_depend>
  <exec_depend>medor_dynamics</exec_depend>
  <exec_depend>medor_planner</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- medor-record / medor-replay import the graph's message types by name (bag.message_class) -->
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- rosbags has no rosdep key: pip install -r requirements-libs.in -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
