# planner_node parameters: python -m medor_planner.planner_node --ros-args --params-file <this file>
# (installed as share/medor_planner/config/planner.yaml). Ranges and meanings: planner_node.py PARAMETERS.
planner_node:
  ros__parameters:
    mesh_topic: /medor/mesh      # /sim/cloth_state: oracle perception (ground-truth mesh)
    task: flattening             # flattening | canonicalization
    flattening_reward: discs     # discs (paper) | area (the predicted mesh's projected triangles)
    coverage_radius: 0.01        # discs: m per vertex (paper)
    num_candidates: 500          # paper: 500 + a no-op (may change at run time)
    # per garment category its own dynamics model (dynamics_node's model or extra_models) and
    # candidates, for one task, for flattening its reward, and its shares of outward pulls, fold
    # picks and pulls towards the goal: "CATEGORY=MODEL:CANDIDATES[:REWARD][:outward=P][:folds=P][:goals=P], ...";
    # other categories: dynamics_node's model, num_candidates, flattening_reward, outward_probability,
    # fold_probability and goal_probability. Shirt: on 8 fresh test
    # states (Oracle) mujoco 0.53 against XPBD's 0.21 after 3 actions, +0.32 [+0.14, +0.51] paired;
    # from MEDOR's perceived meshes level, at 5-7x XPBD's rollout time (docs/planning.md, "Shirt
    # plans with mujoco"). Dress, Skirt: ahead after 2 actions but not after 3 ("Paired on fresh
    # states"); Trousers, Jumpsuit: XPBD was ahead. Trousers' pulls towards its flat pose (goals=0.5)
    # were +0.10 [+0.01, +0.19] on 8 fresh states, then -0.05 [-0.15, +0.04] on 16 more
    # (docs/planning.md, "Replicating the goal pulls"). Trousers' cascade (rerank=mujoco/10: XPBD over
    # 500, the mujoco model over XPBD's best 10) was +0.08 [+0.03, +0.15] on 8 fresh states, then
    # -0.07 [-0.19, +0.03] on 16 more (docs/planning.md, "Replicating the cascade"); it stays offered
    flattening_models: "Shirt=mujoco:40:area"
    # canonicalization: every category with XPBD, 500 and the paper's pulls. Pulls towards the goal
    # (goals=0.5) were ahead on their first 8 fresh states for Trousers and Dress but did not hold on
    # 12 more: Trousers -0.08 [-0.24, +0.07], Dress +0.05 [-0.00, +0.10] after 3 (docs/planning.md,
    # "Replicating the goal pulls"), Dress -0.03 [-0.14, +0.08] on 16 more ("Dress goal pulls on 16
    # fresh states"); they stay offered (goal_probability, goals=P)
    canonicalization_models: ""
    seed: 0
    include_noop: true           # the paper adds a no-op; the Random baseline does not
    noop_resamples: 0            # no-op predicted best: sample new candidates this many times first
    pick_strategy: corners       # corners (Harris corners of the silhouette, as the data) | bbox (reference code)
    max_place_distance: 0.2      # m: places U[0.05, this] from their picks (paper; 0.3: docs/planning.md)
    outward_probability: 0.0     # share of places pulled away from the cloth's centre (0: paper; docs/planning.md)
    outward_spread_deg: 45.0     # outward pulls: heading within this of straight away from the centre
    fold_probability: 0.0        # share of picks at fold edges (a layer's free edge), pulled back over the layer
    fold_spread_deg: 45.0        # fold picks: heading within this of straight back over the layer
    goal_probability: 0.0        # share of pulls towards the picked vertex's place in the goal (canonicalization:
                                 # the nearest goal; flattening: the flat pose fitted to where the cloth lies)
    goal_pick_probability: 0.0   # share of those pulls picking a vertex drawn by its distance from its goal place
    rollouts_service: /medor/predict_rollouts   # /sim/predict_rollouts: the simulator itself (a ceiling)
    method: medor                # carried by goals and /medor/decision
    in_process: false            # true: run the rollout engine here instead of calling dynamics_node
    model: xpbd                  # in-process model: xpbd | gnn
    checkpoint: ""
    xpbd_params_file: xpbd_calibrated.yaml  # in-process xpbd: medor-calibrate-xpbd output (as dynamics_node)
    torch_threads: 1
    rollouts_timeout_s: 120.0
    goal_timeout_s: 300.0        # give up on a goal that has heard nothing (response, feedback, result) this long
    retry_delay_s: 1.0
    max_failures: 3              # decisions in a row whose rollouts fail, then a FAILED decision stops planning (0 = never)
    max_actions: 0               # 0 = keep planning
    dry_run: false               # plan and publish /medor/decision without sending goals (replaying a bag)
    max_vertices: 2000
    max_abs_coordinate: 1.0
