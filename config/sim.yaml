# sim_node parameters (python -m medor_sim_bridge.sim_node --ros-args --params-file config/sim.yaml).
# Defaults and meanings: medor_sim_bridge/sim_session.py (SimConfig) and sim_node.py (_PARAMETERS).
sim_node:
  ros__parameters:
    backend: mujoco              # mujoco (meets the quality bar) | pybullet
    category: Shirt              # Trousers | Shirt | Dress | Skirt | Jumpsuit
    seed: 0
    task: flattening             # flattening | canonicalization
    initial_state_mode: random   # random | drop | flat | folded | test_set
    resolution: 0.018            # sim-mesh edge length, m
    image_width: 200
    image_height: 200
    fov_deg: 45.0
    camera_height: 0.65
    workspace_half_extent: 0.265 # half of the paper's 0.53 m workspace
    max_place_height: 0.3
    test_state_file: ""
    move_steps: 50               # reference code: 50 steps of 0.01 s from pick to place
    settle_steps: 30             # then 30 steps of settling
    idle_publish_hz: 1.0
    camera_frame_id: camera_depth_optical_frame
