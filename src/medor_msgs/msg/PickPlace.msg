# One pick-and-place goal for the gripper (planner -> sim_node or a real gripper driver).
# Points are metres in header.frame_id (normally "world", table plane z = 0, z up).

std_msgs/Header header

# Unique id of this goal; the executor echoes it in ExecutionStatus.
string goal_id

# Where the gripper grasps the cloth (on the cloth surface) and where it releases it.
geometry_msgs/Point pick
geometry_msgs/Point place

# Height in metres above the pick point that the gripper rises before moving (0 = the
# executor's default primitive: straight line from pick to place).
float32 lift_height

# Trajectory discretisation of the primitive: steps while moving, steps of settling after the
# release (0 = executor default: 50 and 30 in simulation, as the reference code).
uint32 num_move_steps
uint32 num_settle_steps

# Index of the planning-mesh vertex that is picked, -1 when not from a mesh.
int32 pick_vertex

# Reward the planner predicted for this action (NaN when none) and the method that chose it
# (e.g. "medor", "oracle", "random").
float32 predicted_reward
string method
