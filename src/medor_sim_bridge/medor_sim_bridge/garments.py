"""Procedural garments: the stand-in for CLOTH3D (DESIGN.md section 5).

Each category is a parametric sewing pattern: a 2D outline (u across, v up, metres) whose edges are
either *sewn* (side seams, inseams, shoulders, sleeve seams) or an *opening* (waist, hems, neck,
cuffs, armholes, legs). The outline is triangulated once (boundary samples + hexagonal interior
lattice, scipy Delaunay) and used for both layers: front and back share the vertices on sewn edges
and have their own everywhere else, so the result is one open two-layer surface, sewn at its seams
and open where real garments are.

The canonical pose (as worn, before dropping) inflates the layers: a vertex at distance d from the
nearest seam sits at y = +-sqrt(d (2R - d)) (capped at R = depth / 2), a round tube near the
seams. World axes of the pose: x across the garment, y front-back, z up, bottom at z = 0, centred
in x and y. Canonical coordinates normalise the pose into a fixed per-category box to [0, 1]^3.

Proportions are random per seed around the paper's rescaled CLOTH3D statistics (Table 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath
from scipy.spatial import Delaunay, cKDTree

from medor_core.types import CATEGORIES, CLOTH_KINDS, SHEET, InvalidDataError

#: Sim-mesh edge length, metres: 190-550 vertices (mean ~350), a pick-and-place in a few seconds.
DEFAULT_RESOLUTION_M = 0.018
#: Side of the square test sheet (``make_garment("Sheet", ...)``), metres.
SHEET_SIDE_M = 0.2
#: Vertex-clustering voxel of the planning (dynamics) mesh, metres (paper).
PLANNING_VOXEL_M = 0.025

# Paper Table 4: mean and std of the rescaled garments' X (across), Y (front-back), Z (up), metres.
PAPER_SIZE_STATS = {
    "Trousers": ((0.29, 0.03), (0.12, 0.02), (0.27, 0.08)),
    "Shirt": ((0.32, 0.10), (0.11, 0.02), (0.19, 0.04)),
    "Dress": ((0.24, 0.07), (0.15, 0.05), (0.31, 0.06)),
    "Skirt": ((0.20, 0.05), (0.15, 0.05), (0.18, 0.05)),
    "Jumpsuit": ((0.19, 0.08), (0.09, 0.02), (0.31, 0.06)),
}
# Paper Table 4: mean downsampled vertex counts, for comparison in --stats.
PAPER_DOWNSAMPLED_VERTICES = {"Trousers": 278, "Shirt": 214, "Dress": 291, "Skirt": 190, "Jumpsuit": 215}
# Draws are clipped to mean +- this many standard deviations (and to the bounds below).
_CLIP_SIGMAS = 2.0
_SIZE_BOUNDS = {  # (min, max) per axis, so that every instance fits the 0.53 m workspace flat
    "Trousers": ((0.20, 0.36), (0.08, 0.16), (0.15, 0.40)),
    "Shirt": ((0.18, 0.50), (0.07, 0.15), (0.12, 0.27)),
    "Dress": ((0.14, 0.36), (0.07, 0.24), (0.20, 0.42)),
    "Skirt": ((0.12, 0.30), (0.07, 0.24), (0.10, 0.28)),
    "Jumpsuit": ((0.12, 0.32), (0.06, 0.13), (0.20, 0.42)),
}

SEWN = ""  # edge label of a seam; any other label names an opening


@dataclass(frozen=True)
class Opening:
    """One opening of a garment: its name and the (L,) vertex indices of its boundary loop."""

    name: str
    vertices: np.ndarray


@dataclass(frozen=True, eq=False)
class Garment:
    """A two-layer garment mesh in its canonical pose.

    rest_positions: (V, 3) float32, metres, canonical pose (x across, y front-back, z up, z >= 0).
    faces: (F, 3) int64, counter-clockwise seen from outside.
    canonical_coords: (V, 3) float32 in [0, 1]^3, rest_positions normalised into the category box.
    layer: (V,) int8, +1 front, -1 back, 0 on a seam (shared by both layers).
    pattern_uv: (V, 2) float32, the vertex's position in the flat sewing pattern, metres.
    """

    category: str
    seed: int
    rest_positions: np.ndarray
    faces: np.ndarray
    canonical_coords: np.ndarray
    layer: np.ndarray
    pattern_uv: np.ndarray
    openings: tuple[Opening, ...]
    resolution: float

    @property
    def num_vertices(self) -> int:
        return int(self.rest_positions.shape[0])

    def extents(self) -> np.ndarray:
        """(3,) float64 size of the canonical pose along x, y, z, metres."""
        return np.ptp(self.rest_positions.astype(np.float64), axis=0)


@dataclass(frozen=True, eq=False)
class PlanningMesh:
    """The downsampled mesh the dynamics model and the planner work on.

    rest_positions: (M, 3) float32, metres; faces: (G, 3) int64;
    registration: (M,) int64, for each planning vertex the nearest sim-mesh vertex in the rest pose
    (no two share one), so that planning positions at any time are ``sim_positions[registration]`` (paper).
    """

    rest_positions: np.ndarray
    faces: np.ndarray
    registration: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.rest_positions.shape[0])


# --- outlines ------------------------------------------------------------------------------------

def _draw(rng: np.random.Generator, mean: float, std: float, bounds: tuple[float, float]) -> float:
    low = max(bounds[0], mean - _CLIP_SIGMAS * std)
    high = min(bounds[1], mean + _CLIP_SIGMAS * std)
    return float(np.clip(rng.normal(mean, std), low, high))


def _sizes(category: str, rng: np.random.Generator) -> tuple[float, float, float]:
    stats, bounds = PAPER_SIZE_STATS[category], _SIZE_BOUNDS[category]
    return tuple(_draw(rng, mean, std, bound) for (mean, std), bound in zip(stats, bounds))


def _mirror(right: list[tuple[tuple[float, float], str]], tail: tuple = ()) -> list[tuple[tuple[float, float], str]]:
    """Close a right-half outline with its mirror image.

    ``right`` lists (point, label of the edge to the next point) counter-clockwise from the bottom
    to the top centre (u = 0). Points on the centre line are not duplicated. When the first point
    is off-centre (a gap between legs), ``tail`` gives the points from its mirror back to it.
    """
    points = [p for p, _ in right]
    labels = [label for _, label in right]
    left = []
    for i in range(len(points) - 2, -1, -1):
        if points[i][0] == 0.0:
            continue
        # mirror(p_i) -> mirror(p_{i-1}) is the mirror of the edge p_{i-1} -> p_i
        label = _swap_side(labels[i - 1]) if i >= 1 else SEWN
        left.append(((-points[i][0], points[i][1]), label))
    return list(right) + left + list(tail)


def _swap_side(label: str) -> str:
    return "left_" + label[len("right_"):] if label.startswith("right_") else label


def _outline(category: str, rng: np.random.Generator) -> tuple[list[tuple[tuple[float, float], str]], float]:
    """Closed counter-clockwise outline [(point, label of the edge to the next point)] and depth Y."""
    width, depth, length = _sizes(category, rng)
    u = rng.uniform
    if category == "Trousers":
        half_hem, half_waist = width / 2, width / 2 * u(0.72, 0.82)
        half_gap = max(0.012, half_hem * u(0.10, 0.22))
        crotch = length * u(0.62, 0.72)
        outline = [((half_gap, 0.0), "right_leg"), ((half_hem, 0.0), SEWN), ((half_waist, length), "waist"),
                   ((-half_waist, length), SEWN), ((-half_hem, 0.0), "left_leg"), ((-half_gap, 0.0), SEWN),
                   ((0.0, crotch), SEWN)]
        return outline, depth
    if category == "Skirt":
        half_hem, half_waist = width / 2, width / 2 * u(0.60, 0.85)
        return [((-half_hem, 0.0), "hem"), ((half_hem, 0.0), SEWN), ((half_waist, length), "waist"),
                ((-half_waist, length), SEWN)], depth
    if category == "Shirt":
        half_body = min(width / 2 - 0.015, length * u(0.40, 0.48))
        sleeve_end = width / 2
        sleeve_root = min(0.45 * length, 2 * half_body * u(0.32, 0.40))
        cuff = sleeve_root * u(0.6, 0.9) if sleeve_end - half_body > 0.02 else sleeve_root
        half_neck, neck_drop = half_body * u(0.30, 0.40), length * u(0.06, 0.12)
        right = [((0.0, 0.0), "hem"), ((half_body, 0.0), SEWN), ((half_body, length - sleeve_root), SEWN),
                 ((sleeve_end, length - cuff), "right_cuff"), ((sleeve_end, length), SEWN),
                 ((half_neck, length), "neck"), ((0.0, length - neck_drop), "neck")]
        return _mirror(right), depth
    # Dress and Jumpsuit share a sleeveless bodice
    half_top = width / 2 * (u(0.55, 0.70) if category == "Dress" else u(0.85, 0.95))
    armpit = length * (u(0.70, 0.76) if category == "Dress" else u(0.78, 0.84))
    half_shoulder_out = half_top * u(0.70, 0.85)
    half_shoulder_in = half_shoulder_out - max(0.02, half_top * u(0.25, 0.35))
    neck_drop = length * u(0.08, 0.14)
    arm_mid = ((half_top + half_shoulder_out) / 2 - half_top * 0.12, (armpit + length) / 2)
    bodice = [((half_top, armpit), "right_armhole"), (arm_mid, "right_armhole"), ((half_shoulder_out, length), SEWN),
              ((half_shoulder_in, length), "neck"), ((0.0, length - neck_drop), "neck")]
    if category == "Dress":
        half_hem = width / 2
        waist = (half_top * u(0.85, 1.0), length * u(0.50, 0.60))
        right = [((0.0, 0.0), "hem"), ((half_hem, 0.0), SEWN), (waist, SEWN)] + bodice
        return _mirror(right), depth
    half_hem = width / 2 * u(0.85, 0.95)
    half_gap = max(0.012, half_hem * u(0.10, 0.20))
    crotch = length * u(0.38, 0.46)
    hip = (half_top, crotch + length * 0.08)
    right = [((half_gap, 0.0), "right_leg"), ((half_hem, 0.0), SEWN), (hip, SEWN)] + bodice
    return _mirror(right, tail=(((0.0, crotch), SEWN),)), depth


# --- triangulation -------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Pattern:
    """Flat triangulated pattern. points: (P, 2); faces: (T, 3); sewn: (P,) bool; opening: (P,)
    label of the opening a boundary point lies on ("" for interior and sewn points)."""

    points: np.ndarray
    faces: np.ndarray
    sewn: np.ndarray
    opening: np.ndarray
    boundary: np.ndarray  # (B,) indices of the boundary loop, counter-clockwise


def _sample_outline(outline, spacing: float):
    """Boundary samples along the outline; returns points (B, 2), sewn (B,), opening label (B,)."""
    points, sewn, labels = [], [], []
    n = len(outline)
    for i, (start, label) in enumerate(outline):
        end = outline[(i + 1) % n][0]
        length = float(np.hypot(end[0] - start[0], end[1] - start[1]))
        segments = max(2 if label != SEWN else 1, int(np.ceil(length / spacing)))
        previous_label = outline[i - 1][1]
        for s in range(segments):
            t = s / segments
            points.append((start[0] + t * (end[0] - start[0]), start[1] + t * (end[1] - start[1])))
            if s == 0:  # a corner is sewn unless both edges meeting there are the same opening
                is_open = label != SEWN and previous_label == label
            else:
                is_open = label != SEWN
            sewn.append(not is_open)
            labels.append(label if is_open else "")
    return np.array(points), np.array(sewn), np.array(labels, dtype=object)


def _hex_lattice(low: np.ndarray, high: np.ndarray, spacing: float) -> np.ndarray:
    rows = np.arange(low[1], high[1] + spacing, spacing * np.sqrt(3) / 2)
    points = []
    for r, v in enumerate(rows):
        us = np.arange(low[0] + (spacing / 2 if r % 2 else 0.0), high[0] + spacing, spacing)
        points.append(np.column_stack([us, np.full(len(us), v)]))
    return np.vstack(points)


def _segment_distance(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the nearest of the segments starts[i] -> ends[i]."""
    d = ends - starts
    t = np.clip(((points[:, None, :] - starts[None]) * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-18),
                0.0, 1.0)
    nearest = starts[None] + t[..., None] * d[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=-1).min(axis=1)


def _edges_of(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _split_chords(points: np.ndarray, faces: np.ndarray, sewn: np.ndarray, boundary: np.ndarray):
    """Split every interior edge whose two ends are sewn: both layers would share it otherwise,
    giving an edge of four faces. Each split adds a free midpoint vertex."""
    boundary_edges = {frozenset(e) for e in zip(boundary, np.roll(boundary, -1))}
    points, faces, sewn = list(map(tuple, points)), [tuple(f) for f in faces], list(sewn)
    changed = True
    while changed:
        changed = False
        for a, b in {tuple(sorted(e)) for e in _edges_of(np.array(faces)).tolist()}:
            if not (sewn[a] and sewn[b]) or frozenset((a, b)) in boundary_edges:
                continue
            m = len(points)
            points.append(tuple((np.array(points[a]) + np.array(points[b])) / 2))
            sewn.append(False)
            new_faces = []
            for face in faces:
                if a in face and b in face:
                    i, j = face.index(a), face.index(b)
                    first, second = list(face), list(face)
                    first[j], second[i] = m, m
                    new_faces += [tuple(first), tuple(second)]
                else:
                    new_faces.append(face)
            faces = new_faces
            changed = True
            break
    return np.array(points), np.array(faces, dtype=np.int64), np.array(sewn)


def _triangulate(outline, spacing: float) -> _Pattern:
    boundary_points, sewn, labels = _sample_outline(outline, spacing)
    polygon = PolygonPath(np.vstack([boundary_points, boundary_points[:1]]))
    low, high = boundary_points.min(0), boundary_points.max(0)
    lattice = _hex_lattice(low, high, spacing)
    starts, ends = boundary_points, np.roll(boundary_points, -1, axis=0)
    inside = polygon.contains_points(lattice)
    lattice = lattice[inside]
    lattice = lattice[_segment_distance(lattice, starts, ends) > 0.55 * spacing]
    points = np.vstack([boundary_points, lattice])
    faces = Delaunay(points).simplices.astype(np.int64)
    faces = faces[polygon.contains_points(points[faces].mean(axis=1))]
    # orient counter-clockwise in (u, v)
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    faces[cross < 0] = faces[cross < 0][:, [0, 2, 1]]
    faces = faces[np.abs(cross) > 1e-6 * spacing * spacing]
    n_boundary = len(boundary_points)
    boundary = np.arange(n_boundary)
    mesh_edges = {frozenset(e) for e in _edges_of(faces).tolist()}
    missing = [i for i in range(n_boundary) if frozenset((i, (i + 1) % n_boundary)) not in mesh_edges]
    if missing:
        raise InvalidDataError(f"triangulation lost {len(missing)} boundary edges (resolution {spacing} too coarse?)")
    sewn_all = np.concatenate([sewn, np.zeros(len(lattice), bool)])
    points, faces, sewn_all = _split_chords(points, faces, sewn_all, boundary)
    opening = np.concatenate([labels, np.full(len(points) - n_boundary, "", dtype=object)])
    return _Pattern(points=points, faces=faces, sewn=sewn_all, opening=opening, boundary=boundary)


# --- assembling the garment ----------------------------------------------------------------------

def _category_box(category: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, size) of the canonical box: the largest instance of the category fits it."""
    size = np.array([high for _, high in _SIZE_BOUNDS[category]]) * 1.05
    low = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    return low, size


def make_garment(category: str, seed: int, resolution: float = DEFAULT_RESOLUTION_M) -> Garment:
    """A seeded random instance of ``category`` with sim-mesh edge length about ``resolution``."""
    if category not in CLOTH_KINDS:
        raise InvalidDataError(f"category: {category!r} is not one of {CLOTH_KINDS}")
    if not 0.003 <= resolution <= 0.05:
        raise InvalidDataError(f"resolution: {resolution} m is outside [0.003, 0.05]")
    if category == SHEET:
        return _make_sheet(seed, resolution)
    rng = np.random.default_rng([seed, CATEGORIES.index(category)])
    outline, depth = _outline(category, rng)
    pattern = _triangulate(outline, resolution)
    p = len(pattern.points)
    free = np.flatnonzero(~pattern.sewn)
    # front layer = pattern vertices 0..P-1; back layer = copies of the free ones
    back_index = np.arange(p)
    back_index[free] = p + np.arange(len(free))
    # the pattern is counter-clockwise in (u, v) and laid out as (x, z) with the front layer at +y, so
    # its own winding faces into the garment: reversed on the front, kept on the back, every face is
    # counter-clockwise seen from outside (positive signed volume, winding number +1 inside)
    faces = np.vstack([pattern.faces[:, [0, 2, 1]], back_index[pattern.faces]])
    uv = np.vstack([pattern.points, pattern.points[free]])
    layer = np.concatenate([np.where(pattern.sewn, 0, 1), -np.ones(len(free), int)]).astype(np.int8)

    seam_points = [np.array(pt) for pt, _ in outline]
    labels = [label for _, label in outline]
    starts = np.array([seam_points[i] for i in range(len(outline)) if labels[i] == SEWN])
    ends = np.array([seam_points[(i + 1) % len(outline)] for i in range(len(outline)) if labels[i] == SEWN])
    distance = _segment_distance(uv, starts, ends)
    radius = depth / 2
    bulge = np.sqrt(np.clip(distance, 0, radius) * (2 * radius - np.clip(distance, 0, radius)))
    positions = np.column_stack([uv[:, 0], layer * bulge, uv[:, 1]])
    positions[:, 0] -= (positions[:, 0].max() + positions[:, 0].min()) / 2
    positions[:, 2] -= positions[:, 2].min()

    box_low, box_size = _category_box(category)
    canonical = np.clip((positions - box_low) / box_size, 0.0, 1.0)

    openings = []
    for name in sorted({label for label in pattern.opening if label}):
        front = np.flatnonzero(pattern.opening == name)
        openings.append(Opening(name=name, vertices=np.concatenate([front, back_index[front]])))
    return Garment(category=category, seed=seed, rest_positions=positions.astype(np.float32), faces=faces,
                   canonical_coords=canonical.astype(np.float32), layer=layer, pattern_uv=uv.astype(np.float32),
                   openings=tuple(openings), resolution=resolution)


def _make_sheet(seed: int, resolution: float) -> Garment:
    """The square single-layer test sheet, hanging in the x-z plane as its canonical pose (so that
    ``lying_pose`` lays it flat like a garment); every boundary edge is one opening "edge"."""
    half = SHEET_SIDE_M / 2
    outline = [((-half, 0.0), "edge"), ((half, 0.0), "edge"), ((half, SHEET_SIDE_M), "edge"),
               ((-half, SHEET_SIDE_M), "edge")]
    pattern = _triangulate(outline, resolution)
    uv = pattern.points
    positions = np.column_stack([uv[:, 0], np.zeros(len(uv)), uv[:, 1]])
    canonical = np.column_stack([uv[:, 0] / SHEET_SIDE_M + 0.5, np.full(len(uv), 0.5), uv[:, 1] / SHEET_SIDE_M])
    return Garment(category=SHEET, seed=seed, rest_positions=positions.astype(np.float32), faces=pattern.faces,
                   canonical_coords=np.clip(canonical, 0.0, 1.0).astype(np.float32),
                   layer=np.ones(len(uv), np.int8), pattern_uv=uv.astype(np.float32),
                   openings=(Opening(name="edge", vertices=pattern.boundary.copy()),), resolution=resolution)


def _distinct_nearest(tree: cKDTree, points: np.ndarray, candidates: int = 16) -> np.ndarray:
    """(M,) int64: for each point its nearest vertex of ``tree``, no vertex twice. Where several
    points share a nearest vertex, the closest keeps it and each other takes its nearest unused one
    (of its ``candidates`` nearest). Two planning vertices on one sim vertex would move together for
    ever, and MuJoCo's mesh loader merges vertices at one position (the ``mujoco`` model's flex then
    has a face with a repeated vertex); a garment of about 20 had such a pair (scipy has no
    injective nearest-neighbour query, hence by hand).

    The nearest vertex is the one a single-neighbour query names: many planning vertices lie exactly
    as far from two sim vertices (a cluster's centroid between the two layers of a garment), and a
    query for more neighbours breaks those ties otherwise (measured: 15-25% of a Jumpsuit's planning
    vertices moved, up to 2 cm), which would change the planning mesh of every garment, not only of
    those with a shared vertex."""
    distance, registration = tree.query(points)
    registration = np.array(registration, np.int64).reshape(len(points))
    distance = np.asarray(distance).reshape(len(points))
    taken = set(registration.tolist())
    unique, counts = np.unique(registration, return_counts=True)
    for vertex in unique[counts > 1]:
        sharing = np.flatnonzero(registration == vertex)
        for point in sharing[np.argsort(distance[sharing], kind="stable")][1:]:
            _, nearest = tree.query(points[point], k=min(candidates, tree.n))
            free = [v for v in np.atleast_1d(nearest).tolist() if v not in taken]
            if not free:
                raise ValueError(f"planning vertex {point}: no unused sim vertex among its {candidates} nearest")
            registration[point] = free[0]
            taken.add(free[0])
    return registration


def _cluster_rest_pose(garment: Garment, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering of the rest pose (open3d): the clusters' centroids (P, 3) float64 and the
    faces between them (G, 3) int64."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(garment.rest_positions.astype(np.float64)),
                                     o3d.utility.Vector3iVector(garment.faces.astype(np.int32)))
    clustered = mesh.simplify_vertex_clustering(voxel_size=voxel,
                                                contraction=o3d.geometry.SimplificationContraction.Average)
    clustered.remove_degenerate_triangles()
    clustered.remove_duplicated_triangles()
    clustered.remove_unreferenced_vertices()
    return np.asarray(clustered.vertices), np.asarray(clustered.triangles, dtype=np.int64)


def downsample(garment: Garment, voxel: float = PLANNING_VOXEL_M) -> PlanningMesh:
    """Vertex clustering of the rest pose (open3d) with nearest-neighbour registration to the sim mesh
    (each planning vertex a sim vertex of its own: ``_distinct_nearest``)."""
    centroids, faces = _cluster_rest_pose(garment, voxel)
    registration = _distinct_nearest(cKDTree(garment.rest_positions), centroids)
    return PlanningMesh(rest_positions=garment.rest_positions[registration].copy(), faces=faces,
                        registration=registration)
