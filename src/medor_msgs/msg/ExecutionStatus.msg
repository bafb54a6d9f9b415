# State of one pick-and-place goal, reported by the executor on /gripper/status.

std_msgs/Header header

# goal_id of the PickPlace this status is about.
string goal_id

uint8 STATE_ACCEPTED = 0
uint8 STATE_REJECTED = 1
uint8 STATE_EXECUTING = 2
uint8 STATE_SUCCEEDED = 3
uint8 STATE_FAILED = 4
uint8 state

# Human-readable reason (why rejected or failed; empty otherwise).
string reason
