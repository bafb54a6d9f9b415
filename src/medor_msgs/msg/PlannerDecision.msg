# One decision of planner_node on /medor/decision: published when it is made (state DECIDED) and
# again when its goal ends (every other state). Recording this topic records what the planner
# chose, on which mesh, how long each stage took and what became of it (ROS 2 Jazzy bags do not
# record actions).

# stamp: the stamp of the mesh the decision was planned on; frame_id: the frame of pick and place.
std_msgs/Header header
# 0, 1, 2, ... counted from the planner's start; goal_id: the action goal's UUID as hex (empty in
# dry run).
uint32 index
string goal_id

geometry_msgs/Point pick
geometry_msgs/Point place
int32 pick_vertex
string method
# Predicted reward of the chosen action and of the no-op (NaN when there is none).
float32 predicted_reward
float32 noop_reward
# Candidates rolled out, the no-op included.
uint32 num_candidates
# Where the planned-on mesh came from (ClothMesh.source).
string mesh_source

# Wall time of each stage, seconds: sampling the candidates, the dynamics rollouts, scoring them,
# and executing the goal (0 until it ended).
float32 sampling_s
float32 rollouts_s
float32 scoring_s
float32 execution_s

uint8 STATE_DECIDED = 0
# dry run: decided, no goal sent
uint8 STATE_NOT_SENT = 1
# the executor rejected the goal (busy, shutting down)
uint8 STATE_REJECTED = 2
uint8 STATE_SUCCEEDED = 3
# the executor aborted it (outcome and reason say why)
uint8 STATE_ABORTED = 4
uint8 STATE_CANCELED = 5
# the planner gave up: no result within goal_timeout_s, or the executor vanished
uint8 STATE_LOST = 6
# the dynamics service refused the decision's rollouts in a way that repeats (a size beyond its
# limits, a model it does not serve): no action was chosen (pick and place zero, rewards NaN) and
# reason says why; the planner plans again once its parameters change or the service restarts
uint8 STATE_REFUSED = 7
# the decision's rollouts failed (an error, a malformed answer, a time-out) max_failures decisions in a
# row: no action was chosen (as REFUSED) and reason gives the last failure; the planner plans again
# once its parameters change or the service restarts
uint8 STATE_FAILED = 8
uint8 state
# PickPlace result outcome (OUTCOME_*), when a result came; reason: the result's or the planner's.
uint8 outcome
string reason
# The result's first_frame_stamp (zero when none).
builtin_interfaces/Time first_frame_stamp
