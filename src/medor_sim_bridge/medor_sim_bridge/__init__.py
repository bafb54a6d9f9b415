"""Simulated cloth world standing in for the camera and the gripper: procedural garments, cloth simulation, depth rendering, episodes, data collection, sim_node."""
