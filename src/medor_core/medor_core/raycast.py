"""Depth, cloth mask and canonical-coordinate images, and per-vertex visibility, by ray-casting a mesh.

Shared by the simulator (its camera) and perception (visibility of a reconstructed mesh, training
frames re-rendered from recorded states).

One ray per pixel centre of a :class:`medor_core.camera.PinholeCamera` (the model CameraInfo
describes) is cast against the current triangle mesh with open3d's ``RaycastingScene``; the table
plane z = 0 is intersected analytically. Depth is along the optical axis in metres (REP 118), the
table included; the mask marks pixels whose first hit is cloth; canonical coordinates are the
barycentric interpolation of the hit triangle's per-vertex canonical coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from medor_core.camera import PinholeCamera


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """depth: (H, W) float32 metres (NaN: no hit); mask: (H, W) bool cloth pixels;
    canonical: (H, W, 3) float32 canonical coordinates, NaN outside the mask;
    triangle: (H, W) int64 index of the cloth face hit, -1 outside the mask."""

    depth: np.ndarray
    mask: np.ndarray
    canonical: np.ndarray
    triangle: np.ndarray


def _scene(positions: np.ndarray, faces: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(positions, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene


def _cast(scene, origins: np.ndarray, directions: np.ndarray):
    import open3d as o3d

    rays = o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32))
    hits = scene.cast_rays(rays)
    return (hits["t_hit"].numpy().astype(np.float64), hits["primitive_ids"].numpy().astype(np.int64),
            hits["primitive_uvs"].numpy().astype(np.float64))


def render(camera: PinholeCamera, positions: np.ndarray, faces: np.ndarray,
           canonical_coords: np.ndarray | None = None, table: bool = True) -> RenderedFrame:
    """Render (V, 3) world ``positions`` with (F, 3) ``faces``; ``canonical_coords`` (V, 3) optional."""
    k = camera.intrinsics
    rays_camera = camera.pixel_rays().reshape(-1, 3)  # z = 1: ray parameter t is the optical depth
    rotation, origin = camera.world_from_camera[:3, :3], camera.world_from_camera[:3, 3]
    directions = rays_camera @ rotation.T
    origins = np.broadcast_to(origin, directions.shape)
    t_hit, triangle, uv = _cast(_scene(positions, faces), origins, directions)
    cloth = np.isfinite(t_hit)
    depth = np.where(cloth, t_hit, np.inf)
    if table:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(directions[:, 2] < 0, -origin[2] / directions[:, 2], np.inf)
        cloth &= t_hit <= t_table
        depth = np.minimum(depth, t_table)
    depth = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)
    triangle = np.where(cloth, triangle, -1)
    canonical = np.full((len(depth), 3), np.nan, np.float32)
    if canonical_coords is not None and cloth.any():
        corners = np.asarray(canonical_coords, np.float64)[np.asarray(faces)[triangle[cloth]]]  # (M, 3, 3)
        u, v = uv[cloth, 0:1], uv[cloth, 1:2]
        canonical[cloth] = (1 - u - v) * corners[:, 0] + u * corners[:, 1] + v * corners[:, 2]
    shape = (k.height, k.width)
    return RenderedFrame(depth=depth.reshape(shape), mask=cloth.reshape(shape),
                         canonical=canonical.reshape(shape + (3,)), triangle=triangle.reshape(shape))


def visible_vertices(camera: PinholeCamera, positions: np.ndarray, faces: np.ndarray,
                     tolerance: float = 0.002) -> np.ndarray:
    """(V,) bool: a vertex is visible when nothing lies more than ``tolerance`` m in front of it
    on the ray from the camera, and it projects inside the image."""
    positions = np.asarray(positions, np.float64)
    origin = camera.world_from_camera[:3, 3]
    directions = positions - origin
    lengths = np.linalg.norm(directions, axis=1)
    t_hit, _, _ = _cast(_scene(positions, faces), np.broadcast_to(origin, directions.shape), directions)
    unobstructed = t_hit * lengths >= lengths - tolerance
    pixels, depth = camera.project(positions)
    k = camera.intrinsics
    inside = (depth > 0) & (pixels[:, 0] > -0.5) & (pixels[:, 0] < k.width - 0.5) \
        & (pixels[:, 1] > -0.5) & (pixels[:, 1] < k.height - 0.5)
    return unobstructed & inside
