"""Task metrics of the paper: coverage, canonical distance and normalized improvement (NI).

Formulas as in MEDOR's SoftGym fork (``paper/reference_code_facts.md``):

- coverage: area of the table covered by the vertices, each seen as a disc of ``radius`` on the
  table plane. SoftGym marks a 100 x 100 grid over the particles' bounding box; that grid's cell
  is too coarse for a 1% error on a small garment, so here the cell is ``radius / cells_per_radius``
  (default 20: a single disc anywhere on the grid within 0.6% of pi r^2, dense squares and discs
  within 0.2% of their analytic areas; see test_metrics.py).
- canonical distance: minimum over a goal set of the mean per-vertex L2 distance (correspondence
  known), optionally after the best rigid alignment in the table plane (2D Kabsch).
- flattening NI = (C_t - C_0) / (C_max - C_0); canonicalization NI = 1 - D_t / D_0.
"""

from __future__ import annotations

import math

import numpy as np

from medor_core.types import InvalidDataError

#: Disc radius of a vertex for the coverage metric and the flattening reward, metres (paper).
COVERAGE_RADIUS_M = 0.01
#: Grid cells per disc radius of the coverage raster.
DEFAULT_CELLS_PER_RADIUS = 20
_VERTEX_CHUNK = 4096


def coverage(positions: np.ndarray, radius: float = COVERAGE_RADIUS_M,
             cells_per_radius: int = DEFAULT_CELLS_PER_RADIUS) -> float:
    """Covered table area in m^2 of (N, 2) or (N, 3) positions (x, y used), each a disc of ``radius``.

    A cell of a raster over the discs' bounding box counts when its centre lies within ``radius``
    of a vertex. numpy vectorised over a per-vertex stencil: no dense N x cells matrix is built.
    """
    points = np.asarray(positions, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise InvalidDataError(f"positions: expected shape (N, 2) or (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise InvalidDataError("positions: contains non-finite values")
    if radius <= 0 or cells_per_radius < 1:
        raise InvalidDataError("radius must be > 0 and cells_per_radius >= 1")
    if len(points) == 0:
        return 0.0
    xy = points[:, :2]
    cell = radius / cells_per_radius
    origin = xy.min(axis=0) - radius - cell
    shape = np.ceil((xy.max(axis=0) + radius + cell - origin) / cell).astype(int) + 1
    covered = np.zeros(shape, dtype=bool)
    reach = cells_per_radius + 1
    offsets = np.stack(np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1),
                                   indexing="ij"), axis=-1).reshape(-1, 2)
    for start in range(0, len(xy), _VERTEX_CHUNK):
        chunk = xy[start:start + _VERTEX_CHUNK]
        base = np.floor((chunk - origin) / cell).astype(int)
        cells = base[:, None, :] + offsets[None, :, :]  # (n, S, 2)
        centres = origin + (cells + 0.5) * cell
        inside = ((centres - chunk[:, None, :]) ** 2).sum(axis=-1) <= radius * radius
        marked = cells[inside]
        covered[marked[:, 0], marked[:, 1]] = True
    return float(covered.sum()) * cell * cell


def _kabsch_2d(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigidly move (N, 3) source in the table plane (rotation about z + xy translation) onto target."""
    src_xy, dst_xy = source[:, :2], target[:, :2]
    src_mean, dst_mean = src_xy.mean(axis=0), dst_xy.mean(axis=0)
    u, _, vt = np.linalg.svd((src_xy - src_mean).T @ (dst_xy - dst_mean))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, d]) @ u.T
    aligned = source.copy()
    aligned[:, :2] = (src_xy - src_mean) @ rotation.T + dst_mean
    return aligned


def canonical_distance(positions: np.ndarray, goal_set: np.ndarray, rigid: bool = False) -> float:
    """min over goals of the mean per-vertex L2 distance, metres.

    positions: (N, 3); goal_set: (G, N, 3) or (N, 3) for a single goal, same vertex order.
    rigid: first align positions to each goal in the table plane (2D Kabsch), the paper's
    "rigid" variant.
    """
    points = np.asarray(positions, dtype=np.float64)
    goals = np.asarray(goal_set, dtype=np.float64)
    if goals.ndim == 2:
        goals = goals[None]
    if points.ndim != 2 or points.shape[1] != 3 or goals.ndim != 3 or goals.shape[1:] != points.shape:
        raise InvalidDataError(f"positions (N, 3) and goal_set (G, N, 3) must match, got {points.shape} "
                               f"and {goals.shape}")
    if goals.shape[0] == 0 or points.shape[0] == 0:
        raise InvalidDataError("goal_set and positions must not be empty")
    if not (np.isfinite(points).all() and np.isfinite(goals).all()):
        raise InvalidDataError("positions and goal_set must be finite")
    distances = []
    for goal in goals:
        moved = _kabsch_2d(points, goal) if rigid else points
        distances.append(np.linalg.norm(moved - goal, axis=1).mean())
    return float(min(distances))


def normalized_improvement_flattening(coverage_t: float, coverage_0: float, coverage_max: float) -> float:
    """NI = (C_t - C_0) / (C_max - C_0): 0 = no progress, 1 = fully flat."""
    if not coverage_max > coverage_0:
        raise InvalidDataError(f"coverage_max ({coverage_max}) must exceed coverage_0 ({coverage_0})")
    return (coverage_t - coverage_0) / (coverage_max - coverage_0)


def normalized_improvement_canonicalization(distance_t: float, distance_0: float) -> float:
    """NI = 1 - D_t / D_0: 0 = no progress, 1 = at the goal."""
    if not (distance_0 > 0 and math.isfinite(distance_0)):
        raise InvalidDataError(f"distance_0 must be positive and finite, got {distance_0}")
    return 1.0 - distance_t / distance_0


def depth_coverage(depth: np.ndarray, intrinsics, table_depth: float, tolerance: float = 0.002) -> float:
    """Table area in m^2 that the cloth hides from a top-down camera: the pixels of the (H, W)
    depth image nearer than the table (``table_depth`` - ``tolerance``), each counted with its
    footprint on the table plane. Independent of the mesh's resolution (unlike the disc raster)."""
    depth = np.asarray(depth, dtype=np.float64)
    cloth = np.isfinite(depth) & (depth < table_depth - tolerance)
    footprint = (table_depth / intrinsics.fx) * (table_depth / intrinsics.fy)
    return float(cloth.sum()) * footprint


#: Raster cell of ``projected_area``, metres: 1 mm, a 0.5% area error on a 10 cm square.
AREA_CELL_M = 0.001


def projected_area(positions: np.ndarray, faces: np.ndarray, cell: float = AREA_CELL_M,
                   half_extent: float | None = None) -> float:
    """Table area in m^2 that the (V, 3) mesh with (F, 3) ``faces`` covers seen straight from above:
    the union of its triangles projected onto the table plane, each area counted once however many
    layers lie over it. Rasterised on cells of ``cell`` metres (a cell counts when its centre lies in
    a projected triangle); with ``half_extent``, only the square |x|, |y| <= half_extent counts.

    Written by hand (edge functions on each triangle's bounding cells, numpy) rather than taken from
    trimesh's ``polygons.projected``, which unions the triangles with shapely, a dependency the
    workspace does not have. About 20 ms for a garment's 500 faces at 1 mm."""
    points = np.asarray(positions, dtype=np.float64)
    triangles = np.asarray(faces, dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3 or triangles.ndim != 2 or triangles.shape[1] != 3:
        raise InvalidDataError(f"positions (V, 3) and faces (F, 3) expected, got {points.shape} and {triangles.shape}")
    if not np.isfinite(points).all():
        raise InvalidDataError("positions: contains non-finite values")
    if len(triangles) == 0:
        return 0.0
    if triangles.min() < 0 or triangles.max() >= len(points):
        raise InvalidDataError(f"faces: indices must lie in [0, {len(points)})")
    corners = points[triangles][:, :, :2]  # (F, 3, 2)
    low, high = corners.reshape(-1, 2).min(axis=0), corners.reshape(-1, 2).max(axis=0)
    if half_extent is not None:
        low, high = np.maximum(low, -half_extent), np.minimum(high, half_extent)
        if (high <= low).any():
            return 0.0
    shape = np.ceil((high - low) / cell).astype(int) + 1
    covered = np.zeros(shape, dtype=bool)
    # cell (i, j) has its centre at low + (i + 0.5, j + 0.5) * cell
    first = np.clip(np.floor((corners.min(axis=1) - low) / cell - 0.5).astype(int), 0, shape - 1)
    last = np.clip(np.ceil((corners.max(axis=1) - low) / cell - 0.5).astype(int), 0, shape - 1)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    twice_area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    for f in np.flatnonzero(np.abs(twice_area) > 1e-15):
        i = np.arange(first[f, 0], last[f, 0] + 1)
        j = np.arange(first[f, 1], last[f, 1] + 1)
        x = low[0] + (i[:, None] + 0.5) * cell
        y = low[1] + (j[None, :] + 0.5) * cell
        sign = np.sign(twice_area[f])
        inside = np.ones((len(i), len(j)), dtype=bool)
        for p, q in ((a[f], b[f]), (b[f], c[f]), (c[f], a[f])):  # the centre on the inner side of each edge
            inside &= sign * ((q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])) >= 0
        covered[first[f, 0]:last[f, 0] + 1, first[f, 1]:last[f, 1] + 1] |= inside
    return float(covered.sum()) * cell * cell
