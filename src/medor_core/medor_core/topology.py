"""Mesh topology shared by the simulator, the dynamics graph and the metrics: edges of a face list."""

from __future__ import annotations

import numpy as np


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 undirected edges of (F, 3) triangles, each once with the smaller index first, sorted."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(edges, axis=1), axis=0)


def edge_lengths(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) float64 lengths of ``edges`` for (V, 3) ``positions``."""
    positions = np.asarray(positions, dtype=np.float64)
    return np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
