"""Random-shooting action sampler (DESIGN.md section 9, MEDOR reference code).

Pick: a pixel drawn uniformly in the bounding box of the mesh's projection, expanded by
``bbox_margin_px`` pixels of a ``margin_reference_width``-pixel image (reference code: 30 px of a
720 px image, scaled to the camera's width), back-projected onto the plane at the mesh's mean
visible height, and mapped to the nearest VISIBLE vertex. Place: a direction with x, y ~
U(-0.5, 0.5) and vertical z ~ U(0, 0.5), normalised, times a distance ~ U[0.05, 0.2] m. A no-op
(place = pick) is appended when ``include_noop``. Places are clipped into the workspace, which
the executor would otherwise reject.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.types import ClothMesh
from medor_core.workspace import WORKSPACE_HALF_EXTENT_M


@dataclass(frozen=True)
class SamplerConfig:
    num_candidates: int = 500  # paper
    include_noop: bool = True
    bbox_margin_px: float = 30.0
    margin_reference_width: int = 720
    distance_range: tuple[float, float] = (0.05, 0.2)  # m
    workspace_half_extent: float = WORKSPACE_HALF_EXTENT_M  # places are clipped into the workspace


@dataclass(frozen=True, eq=False)
class Candidates:
    """picks, places: (K, 3) float64 metres; pick_vertices: (K,) int64; the last is the no-op when present."""

    picks: np.ndarray
    places: np.ndarray
    pick_vertices: np.ndarray
    has_noop: bool


def sample_actions(mesh: ClothMesh, camera: PinholeCamera, rng: np.random.Generator,
                   config: SamplerConfig = SamplerConfig()) -> Candidates:
    positions = mesh.positions.astype(np.float64)
    visible = mesh.visibility if mesh.visibility is not None and mesh.visibility.any() else np.ones(len(positions), bool)
    candidates = np.flatnonzero(visible)
    pixels, _ = camera.project(positions)
    margin = config.bbox_margin_px * camera.intrinsics.width / config.margin_reference_width
    low, high = np.nanmin(pixels, axis=0) - margin, np.nanmax(pixels, axis=0) + margin
    k = config.num_candidates
    uv = rng.uniform(low, high, size=(k, 2))
    # back-project the pixels onto the plane z = mean height of the visible vertices
    height = positions[candidates, 2].mean()
    intr, pose = camera.intrinsics, camera.world_from_camera
    rays = np.column_stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(k)]) @ pose[:3, :3].T
    origin = pose[:3, 3]
    t = (height - origin[2]) / rays[:, 2]
    points = origin + rays * t[:, None]
    nearest = candidates[np.argmin(((points[:, None, :] - positions[None, candidates]) ** 2).sum(-1), axis=1)]
    direction = np.column_stack([rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k), rng.uniform(0.0, 0.5, k)])
    direction /= np.linalg.norm(direction, axis=1, keepdims=True).clip(1e-9)
    picks = positions[nearest]
    places = picks + direction * rng.uniform(*config.distance_range, size=(k, 1))
    places[:, :2] = np.clip(places[:, :2], -config.workspace_half_extent, config.workspace_half_extent)
    if config.include_noop:
        picks = np.vstack([picks, positions[candidates[0]]])
        places = np.vstack([places, positions[candidates[0]]])
        nearest = np.append(nearest, candidates[0])
    return Candidates(picks=picks, places=places, pick_vertices=nearest.astype(np.int64), has_noop=config.include_noop)
