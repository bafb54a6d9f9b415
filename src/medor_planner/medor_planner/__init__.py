"""Random-shooting pick-and-place planner over predicted mesh rollouts, rewards, evaluation harness, planner_node."""
