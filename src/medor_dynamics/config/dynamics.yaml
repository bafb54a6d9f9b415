# dynamics_node parameters: python -m medor_dynamics.dynamics_node --ros-args --params-file <this file>
# (installed as share/medor_dynamics/config/dynamics.yaml). Ranges and meanings: dynamics_node.py PARAMETERS.
dynamics_node:
  ros__parameters:
    model: xpbd          # xpbd (no weights) | mujoco (simulated candidates, no weights; tens of them) | gnn
    extra_models: mujoco # also served to requests that name one (planner_node's flattening_models),
                         # comma-separated; "": model only
    checkpoint: ""       # model.pt of medor-train-dynamics, for model gnn
    xpbd_params_file: xpbd_calibrated.yaml  # model xpbd: medor-calibrate-xpbd output (a path, or a file
                         # name of share/medor_dynamics/config); "": XpbdParams defaults
    mujoco_max_candidates: 128  # model mujoco: larger requests are refused (0.3-1 s a candidate)
    mujoco_workers: 1    # model mujoco: threads simulating candidates side by side, one core each
    mujoco_bending_stiffness: 1.0  # model mujoco: its cloth's bending springs, N/m, and linear bending, N m:
    mujoco_bending_rigidity: 0.0   # set as sim_node's (medor-eval and medor-graph pass sim_node's own)
    device: cpu          # cpu | cuda
    dtype: float32       # float32 | bfloat16 | float64
    chunk_size: 512
    pull_steps: 10       # reference code: 10 pull + 6 settle model steps of 0.05 s
    settle_steps: 6
    max_actions: 1024    # larger requests are refused at once (the planner sends 501)
    max_vertices: 2000
    max_vertex_rollouts: 600000  # K x N: bounds the time of an accepted request
    max_steps: 50
    max_abs_coordinate: 10.0
    torch_threads: 1
    compile: false       # gnn only: torch.compile at start-up (11-35 s on 2 cores); with dtype bfloat16,
                         # chunk_size 16 and torch_threads 2 the fastest on a 2-core CPU (README)
