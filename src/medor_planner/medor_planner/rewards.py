"""Rewards of predicted final meshes, batched over K candidates (DESIGN.md section 9).

- flattening: the covered table area of the predicted vertices, each a disc of radius 0.01 m
  (reference code), counted inside the workspace only (the planner's choice: cloth pushed beyond
  the 0.53 m workspace leaves the camera's view and the gripper's reach). Rasterised for all K at once on a grid of ``radius / cells_per_radius`` cells
  (torch, on a disc stencil); ``medor_core.metrics.coverage`` is the exact one-mesh version, which
  this agrees with within ~2% at the default 4 cells per radius (tests).
- canonicalization: minus the minimum over the goal set of the mean per-vertex distance.
"""

from __future__ import annotations

import numpy as np
import torch

from medor_core.metrics import COVERAGE_RADIUS_M


def batched_coverage(positions: np.ndarray, radius: float = COVERAGE_RADIUS_M, cells_per_radius: int = 4,
                     chunk: int = 32, half_extent: float | None = None) -> np.ndarray:
    """(K,) float64 covered area in m^2 of (K, N, 3) positions (x, y used), ``chunk`` meshes at a time;
    with ``half_extent``, only the area inside the square |x|, |y| <= half_extent counts."""
    positions = np.asarray(positions)
    if len(positions) > chunk:
        return np.concatenate([batched_coverage(positions[i:i + chunk], radius, cells_per_radius, chunk, half_extent)
                               for i in range(0, len(positions), chunk)])
    xy = torch.as_tensor(positions[..., :2], dtype=torch.float64)
    k = xy.shape[0]
    cell = radius / cells_per_radius
    low = xy.reshape(-1, 2).min(dim=0).values - radius - cell
    high = xy.reshape(-1, 2).max(dim=0).values + radius + cell
    if half_extent is not None:  # the raster spans the workspace at most, however far a vertex lies
        low, high = low.clamp(-half_extent - cell, half_extent + cell), high.clamp(-half_extent - cell,
                                                                                   half_extent + cell)
        high = torch.maximum(high, low)
    origin = low
    size = torch.ceil((high - origin) / cell).long() + 1
    reach = cells_per_radius  # a cell further away has its centre beyond the radius of any point of the base cell
    offsets = torch.stack(torch.meshgrid(torch.arange(-reach, reach + 1), torch.arange(-reach, reach + 1),
                                         indexing="ij"), dim=-1).reshape(-1, 2)
    # keep the offsets whose cell centre can lie within the radius of some point of the base cell
    nearest = (offsets.abs() - 0.5).clamp_min(0.0)  # centre minus point lies in (d - 0.5, d + 0.5] cells
    offsets = offsets[(nearest ** 2).sum(dim=1) <= cells_per_radius ** 2]
    # (K, N, 2); clamped so that a vertex far outside the raster cannot overflow the cell index
    base = torch.floor(((xy - origin) / cell).clamp(-reach - 2, float(size.max()) + reach + 2)).long()
    cells = base[:, :, None, :] + offsets  # (K, N, S, 2)
    centres = origin + (cells + 0.5) * cell
    inside = ((centres - xy[:, :, None, :]) ** 2).sum(-1) <= radius * radius
    inside &= ((cells >= 0) & (cells < size)).all(dim=-1)
    if half_extent is not None:
        inside &= (centres.abs() <= half_extent).all(dim=-1)
    candidate = torch.arange(k)[:, None, None].expand_as(inside)
    flat = (candidate[inside] * size[0] + cells[..., 0][inside]) * size[1] + cells[..., 1][inside]
    covered = torch.zeros(k * int(size[0]) * int(size[1]), dtype=torch.bool)
    covered[flat] = True
    return covered.reshape(k, -1).sum(dim=1).double().numpy() * cell * cell


def canonicalization_reward(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(K,) minus min over the (G, N, 3) goals of the mean vertex distance of each (K, N, 3) mesh."""
    distance = np.linalg.norm(np.asarray(positions)[:, None] - np.asarray(goals)[None], axis=-1).mean(axis=-1)
    return -distance.min(axis=1)
