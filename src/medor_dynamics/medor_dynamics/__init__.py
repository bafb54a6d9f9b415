"""Mesh dynamics for cloth: graph building, GNN and XPBD models, batched rollouts, dynamics_node."""
