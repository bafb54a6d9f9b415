# planner_node parameters (python -m medor_planner.planner_node --ros-args --params-file config/planner.yaml).
planner_node:
  ros__parameters:
    mesh_topic: /medor/mesh      # /sim/cloth_state: oracle perception (ground-truth mesh)
    task: flattening             # flattening | canonicalization
    num_candidates: 500          # paper: 500 + a no-op
    seed: 0
    in_process: false            # true: run the rollout engine here instead of calling dynamics_node
    model: xpbd                  # in-process model: xpbd | gnn
    checkpoint: ""
    service_timeout_s: 120.0
    gripper_timeout_s: 300.0     # plan again when a goal has had no /gripper/status this long
    camera_height: 0.65
    max_actions: 0               # 0 = keep planning
