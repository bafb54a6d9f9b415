"""Canonical poses shared by the simulator and the planner: laying a garment down, symmetry goals.

The canonical (as-worn) pose has x across the garment, y front-back, z up. Laid on the table it
faces up with its top towards +y (the top of the image): (x, y, z) -> (-x, z, y), a proper
rotation. Canonical goal sets rotate the pose about its vertical axis by k 360 / order (paper
Table 6) before laying it down.
"""

from __future__ import annotations

import math

import numpy as np

#: Order of rotation symmetry about the vertical axis (paper Table 6; the square test sheet: 4).
SYMMETRY_ORDER = {"Trousers": 2, "Shirt": 1, "Dress": 2, "Skirt": 12, "Jumpsuit": 2, "Sheet": 4}


def lying_pose(rest_positions: np.ndarray, yaw: float = 0.0, height: float = 0.01) -> np.ndarray:
    """(V, 3) float64: the canonical pose rotated by ``yaw`` about its vertical axis, laid front up
    with its top towards +y, centred on the table origin, lowest point ``height`` above the table."""
    p = np.asarray(rest_positions, np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]])
    laid = np.column_stack([-p[:, 0], p[:, 2], p[:, 1]])
    laid[:, :2] -= (laid[:, :2].max(axis=0) + laid[:, :2].min(axis=0)) / 2
    laid[:, 2] += height - laid[:, 2].min()
    return laid


def symmetry_yaws(category: str) -> np.ndarray:
    """(order,) yaw angles of the canonical goal set of ``category``."""
    order = SYMMETRY_ORDER[category]
    return 2 * math.pi * np.arange(order) / order
