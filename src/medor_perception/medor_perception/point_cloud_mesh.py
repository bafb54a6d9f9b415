"""A triangle mesh of the visible cloth only: the planning graph of the "VCD-style" baseline.

VCD (Lin et al., "Learning Visible Connectivity Dynamics for Cloth Smoothing", CoRL 2021) plans on
a graph of the voxel-downsampled *visible* point cloud, with nothing of the occluded cloth. The
MEDOR paper (appendix C.2) evaluates that baseline with its own dynamics model and planner; there
the graph's edges join point-cloud neighbours whose geodesic distance on the simulator's mesh is
short, which needs the simulator's mesh. Here, as on a real robot, the mesh comes from the depth
frame alone, and it is a triangle mesh because the dynamics takes its edges from faces:

1. Points: the cloth pixels of :func:`medor_perception.preprocess.segment_cloth` back-projected
   to the world, one vertex per occupied ``voxel`` cube (the mean of its points), as in VCD.
2. Outline: the cloth mask's outline (holes included) sampled about every ``voxel`` of 3D arc
   length also becomes vertices. Without it the mesh stops at the means of the border voxels,
   about a quarter voxel inside the cloth, and loses 10-35% of a garment's area along its long
   outline (sleeves, legs). Holes smaller than (``voxel`` / 2)^2 (missing depth returns) are no
   outline and no gap. Vertices closer than ``MIN_SPACING`` voxels are thinned out, the outline's
   and the fuller voxels' kept: a cloth edge just past a voxel face leaves a sliver voxel whose
   mean lies almost on its neighbour's.
3. Triangles: a 2D Delaunay triangulation of the vertices' image pixels. The image plane rather
   than the table's, because the visible surface is a height field along the camera's rays (one
   surface point per pixel) for any camera pose, so its projection never folds over; seen at an
   angle, it need not be one over the table.
4. Pruning, so that the mesh stays on the visible surface: triangles are dropped with an edge
   longer than ``max_edge`` in 3D (a depth discontinuity, such as a fold's edge over a lower layer),
   with a centroid whose pixel is not cloth (concavities between legs or under sleeves, and holes,
   stay open), or with a centroid farther than ``max_gap`` from the point observed at its pixel
   (a bridge over a smaller depth step: the image counterpart of the paper's geodesic test).
   Vertices left in no triangle are removed.

The :class:`~medor_core.types.ClothMesh` returned has the observed positions as its rest pose
(VCD takes the visible surface as at rest), every vertex visible, no canonical coordinates, faces
counter-clockwise seen from the camera. About 5-10 ms for a 200 x 200 frame.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.spatial import Delaunay, cKDTree

from medor_core.camera import PinholeCamera
from medor_core.types import ClothMesh, DepthFrame, InvalidDataError
from medor_perception.preprocess import DEFAULT_MIN_HEIGHT_M, PerceptionInputError, segment_cloth

#: Vertex spacing of the planning meshes, metres (``reconstruct.PLANNING_VOXEL_M``; not imported
#: from there, which would load torch and the network).
VOXEL_M = 0.025
#: Vertices closer than this many voxels are thinned out.
MIN_SPACING = 0.75
#: Default ``max_edge``: this many times the voxel's diagonal (sqrt(3) voxels).
MAX_EDGE_DIAGONALS = 1.5
#: Default ``max_gap``: this many voxels.
MAX_GAP_VOXELS = 0.5


def voxel_means(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3) float64 mean of the (M, 3) ``points`` in each occupied cube of side ``voxel`` (a grid
    anchored at the world origin: a still cloth gets the same vertices in every frame) and (C,) the
    number of points in each."""
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, cluster, count = np.unique(keys, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    sums = np.stack([np.bincount(cluster, points[:, d]) for d in range(3)], axis=1)
    return sums / count[:, None], count


def thin(points: np.ndarray, min_spacing: float) -> np.ndarray:
    """Ascending indices of the (M, 3) ``points`` kept when each in turn is kept unless an earlier
    kept one lies within ``min_spacing``."""
    removed = np.zeros(len(points), bool)
    for i, near in enumerate(cKDTree(points).query_ball_point(points, min_spacing)):
        if not removed[i]:
            for j in near:
                if j > i:
                    removed[j] = True
    return np.flatnonzero(~removed)


def fill_small_holes(mask: np.ndarray, max_pixels: int) -> np.ndarray:
    """``mask`` with its holes (4-connected non-mask regions off the image border) of at most
    ``max_pixels`` filled."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    x, y, w, h, area = (stats[:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                              cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    small = (x > 0) & (y > 0) & (x + w < mask.shape[1]) & (y + h < mask.shape[0]) & (area <= max_pixels)
    small[0] = False  # label 0: the mask itself
    return mask | small[labels] if small.any() else mask


def outline_samples(mask: np.ndarray, xyz: np.ndarray, spacing: float) -> np.ndarray:
    """(B, 3) float64 world points about ``spacing`` apart (3D arc length) along the outlines of
    ``mask`` (outer ones and holes), taken from the pixels' points ``xyz`` (H, W, 3; NaN skipped)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    samples = []
    for contour in contours:
        pixels = contour[:, 0, ::-1]  # (L, 2) (row, col), in order along the outline
        points = xyz[pixels[:, 0], pixels[:, 1]].astype(np.float64)
        points = points[np.isfinite(points).all(axis=1)]
        if len(points) == 0:
            continue
        closed = np.vstack([points, points[:1]])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        count = max(1, int(round(arc[-1] / spacing)))
        wanted = arc[-1] * np.arange(count) / count
        samples.append(points[np.minimum(np.searchsorted(arc, wanted), len(points) - 1)])
    return np.concatenate(samples) if samples else np.zeros((0, 3))


def point_cloud_mesh(frame: DepthFrame | np.ndarray, camera: PinholeCamera, voxel: float = VOXEL_M,
                     max_edge: float | None = None, min_height: float = DEFAULT_MIN_HEIGHT_M, *,
                     category: str = "", max_gap: float | None = None, outline: bool = True,
                     stamp_ns: int | None = None, **segment_options) -> ClothMesh:
    """The visible cloth of ``frame`` as a triangle mesh in the world (see the module docstring).

    frame: a DepthFrame, or what :func:`segment_cloth` takes (float metres, uint16 millimetres).
    voxel: vertex spacing, metres. max_edge: longest edge kept, metres (default
    MAX_EDGE_DIAGONALS x sqrt(3) x voxel). max_gap: farthest a triangle's centroid may lie from the
    point observed at its pixel, metres (default MAX_GAP_VOXELS x voxel). outline: add the mask's
    outline as vertices (False: the voxel means only, as VCD). category: the mesh's category.
    stamp_ns: default the frame's. min_height and ``segment_options`` go to :func:`segment_cloth`.
    Raises PerceptionInputError for a frame without cloth, or with too little to triangulate.
    """
    if not (math.isfinite(voxel) and voxel > 0):
        raise InvalidDataError(f"voxel: must be a positive length, got {voxel}")
    max_edge = MAX_EDGE_DIAGONALS * math.sqrt(3.0) * voxel if max_edge is None else float(max_edge)
    max_gap = MAX_GAP_VOXELS * voxel if max_gap is None else float(max_gap)
    if not (max_edge > 0 and max_gap > 0):
        raise InvalidDataError(f"max_edge and max_gap must be positive, got {max_edge} and {max_gap}")
    seg = segment_cloth(frame, camera, min_height, **segment_options)
    cloth = seg.mask & np.isfinite(seg.xyz).all(axis=-1)
    if not cloth.any():
        raise PerceptionInputError("no cloth: no cloth pixel has a depth return")
    points = seg.xyz[cloth].astype(np.float64)
    k = camera.intrinsics

    # holes the voxel cannot resolve (dropped returns) are cloth for the outline and the pruning
    depth = np.median(camera.world_to_camera(points)[:, 2])
    pixel_area = (depth / k.fx) * (depth / k.fy)
    solid = fill_small_holes(seg.mask, int((0.5 * voxel) ** 2 / pixel_area))

    means, count = voxel_means(points, voxel)
    candidates = means[np.argsort(-count, kind="stable")]  # the fullest voxels first
    if outline:
        candidates = np.vstack([outline_samples(solid, seg.xyz, voxel), candidates])
    vertices = candidates[thin(candidates, MIN_SPACING * voxel)]
    pixels, _ = camera.project(vertices)  # (u, v)
    if len(vertices) < 3 or np.linalg.matrix_rank(pixels[1:] - pixels[0], tol=1e-6) < 2:
        raise PerceptionInputError(f"too little cloth to triangulate: {len(vertices)} vertices at voxel {voxel} m")
    faces = Delaunay(pixels).simplices.astype(np.int64)

    corners = vertices[faces]  # (F, 3, 3)
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1).max(axis=1)
    centre = pixels[faces].mean(axis=1)
    col = np.clip(np.rint(centre[:, 0]).astype(np.int64), 0, k.width - 1)
    row = np.clip(np.rint(centre[:, 1]).astype(np.int64), 0, k.height - 1)
    gap = np.linalg.norm(seg.xyz[row, col] - corners.mean(axis=1), axis=1)
    gap = np.where(np.isfinite(gap), gap, 0.0)  # no return at the centroid: no evidence of a step
    faces = faces[(longest <= max_edge) & solid[row, col] & (gap <= max_gap)]
    if len(faces) == 0:
        raise PerceptionInputError("too little cloth to triangulate: no triangle lies on the visible cloth")

    # counter-clockwise seen from the camera: with u right and v down, a negative signed area
    uv = pixels[faces]
    cross = ((uv[:, 1, 0] - uv[:, 0, 0]) * (uv[:, 2, 1] - uv[:, 0, 1])
             - (uv[:, 1, 1] - uv[:, 0, 1]) * (uv[:, 2, 0] - uv[:, 0, 0]))
    faces[cross > 0] = faces[cross > 0][:, [0, 2, 1]]
    used, faces = np.unique(faces, return_inverse=True)
    positions = vertices[used].astype(np.float32)
    if stamp_ns is None:
        stamp_ns = frame.stamp_ns if isinstance(frame, DepthFrame) else 0
    return ClothMesh(positions=positions, faces=faces.reshape(-1, 3), rest_positions=positions.copy(),
                     visibility=np.ones(len(positions), bool), category=category, source="perception",
                     stamp_ns=int(stamp_ns))
