"""Mesh topology shared by the simulator, the dynamics graph and the metrics: edges and hinges of a
face list."""

from __future__ import annotations

import numpy as np


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 undirected edges of (F, 3) triangles, each once with the smaller index first, sorted."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(edges, axis=1), axis=0)


def hinges(faces: np.ndarray) -> np.ndarray:
    """(H, 4) int64 [a, b, c, d] for every edge (a, b), a < b, shared by exactly two triangles
    (a, b, c) and (a, b, d), in the order of ``unique_edges`` (which of the two opposite vertices is
    c is fixed by ``faces`` but not otherwise meaningful)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    shared = np.flatnonzero(counts == 2)
    first, second = order[starts[shared]], order[starts[shared] + 1]
    return np.column_stack([edges[first], opposite[first], opposite[second]])


def edge_lengths(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) float64 lengths of ``edges`` for (V, 3) ``positions``."""
    positions = np.asarray(positions, dtype=np.float64)
    return np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
