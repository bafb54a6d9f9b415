"""Simulation quality measures for the benchmark and tests: layer crossings and rest stretch.

A *layer crossing* is a vertex that changes side of a nearby triangle it is not part of (nor
adjacent to) between two consecutive states while its projection lies inside that triangle: the
cloth passed through itself. Checked between every pair of control steps (0.01 s), where a
vertex moves well under a triangle's size.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from medor_core.topology import unique_edges


class CrossingDetector:
    """Counts layer crossings of one mesh between consecutive states."""

    def __init__(self, faces: np.ndarray, num_vertices: int, radius: float):
        self.faces = np.asarray(faces, np.int64)
        self.radius = radius
        edges = unique_edges(self.faces)
        neighbours = [set([v]) for v in range(num_vertices)]
        for a, b in edges:
            neighbours[a].add(b)
            neighbours[b].add(a)
        self._neighbours = neighbours

    def _pairs(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        centroids = positions[self.faces].mean(axis=1)
        tree = cKDTree(centroids)
        vertices, triangles = [], []
        for v, candidates in enumerate(tree.query_ball_point(positions, self.radius)):
            near = self._neighbours[v]
            for t in candidates:
                if not near.intersection(self.faces[t]):
                    vertices.append(v)
                    triangles.append(t)
        return np.array(vertices, np.int64), np.array(triangles, np.int64)

    def _side_and_inside(self, positions, vertices, triangles, margin=0.0):
        a, b, c = (positions[self.faces[triangles, k]] for k in range(3))
        p = positions[vertices]
        normal = np.cross(b - a, c - a)
        side = np.einsum("ij,ij->i", p - a, normal)
        # barycentric coordinates of the projection
        v0, v1, v2 = b - a, c - a, p - a
        d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
        d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
        denominator = np.maximum(d00 * d11 - d01 * d01, 1e-18)
        beta = (d11 * d20 - d01 * d21) / denominator
        gamma = (d00 * d21 - d01 * d20) / denominator
        inside = (beta >= -margin) & (gamma >= -margin) & (beta + gamma <= 1 + margin)
        return np.sign(side), inside

    def crossings(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """Indices of the vertices that crossed a triangle between ``before`` and ``after`` (V, 3)."""
        vertices, triangles = self._pairs(before)
        if len(vertices) == 0:
            return np.zeros(0, np.int64)
        side_before, inside_before = self._side_and_inside(before, vertices, triangles)
        side_after, inside_after = self._side_and_inside(after, vertices, triangles)
        crossed = (side_before * side_after < 0) & inside_before & inside_after
        return np.unique(vertices[crossed])
