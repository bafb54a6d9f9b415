"""Random-shooting pick-and-place planner over predicted mesh rollouts: sampler, rewards, the pure decision loop (PlannerLoop), planner_node."""
