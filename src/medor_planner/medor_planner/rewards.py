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


def batched_projected_area(positions: np.ndarray, faces: np.ndarray, half_extent: float, cell: float = 0.005,
                           chunk: int = 64, max_span_cells: int = 48) -> np.ndarray:
    """(K,) float64 table area in m^2 that each of the (K, N, 3) predicted meshes covers seen from
    above (the union of its projected (F, 3) triangles, layers counted once), inside the square
    |x|, |y| <= ``half_extent`` (the workspace: cloth beyond it leaves the camera's view and the
    gripper's reach). The metric's definition (``medor_core.metrics.projected_area``) rasterised for
    all K at once in torch on cells of ``cell`` metres: each triangle's cell centres are tested
    against its three edges on a square stencil of its bounding cells, triangles grouped by the
    stencil they need (most of a 2.5 cm mesh's fit 8 x 8 cells of 5 mm); a triangle wider than
    ``max_span_cells`` (a torn prediction) is rasterised over its first ``max_span_cells`` only."""
    positions = np.asarray(positions)
    faces = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    size = int(np.ceil(2 * half_extent / cell))
    areas = []
    for start in range(0, len(positions), chunk):
        xy = torch.as_tensor(positions[start:start + chunk, :, :2], dtype=torch.float32)
        k = xy.shape[0]
        corners = ((xy[:, faces] + half_extent) / cell).reshape(-1, 3, 2)  # (k F, 3, 2) cells from the corner
        owner = torch.arange(k).repeat_interleave(len(faces))
        low = torch.floor(corners.min(dim=1).values - 0.5).clamp(0, size - 1).long()  # cells whose centre
        high = torch.ceil(corners.max(dim=1).values - 0.5).clamp(0, size - 1).long()  # can lie inside
        a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
        twice = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        span = (high - low).max(dim=1).values + 1
        covered = torch.zeros(k * size * size, dtype=torch.bool)
        smaller = 0
        for stencil in (4, 8, 16, max_span_cells):
            chosen = torch.nonzero((span > smaller) & ((span <= stencil) | (stencil == max_span_cells))
                                   & (twice.abs() > 1e-9)).flatten()
            smaller = stencil
            if len(chosen) == 0:
                continue
            steps = torch.arange(stencil)
            i = low[chosen, 0, None, None] + steps[:, None]  # (T, stencil, 1)
            j = low[chosen, 1, None, None] + steps[None, :]  # (T, 1, stencil)
            inside = (i <= high[chosen, 0, None, None]) & (j <= high[chosen, 1, None, None])
            sign = torch.sign(twice[chosen])[:, None, None]
            x, y = i + 0.5, j + 0.5
            pa, pb, pc = a[chosen], b[chosen], c[chosen]
            for p, q in ((pa, pb), (pb, pc), (pc, pa)):
                inside &= sign * ((q[:, 0] - p[:, 0])[:, None, None] * (y - p[:, 1, None, None])
                                  - (q[:, 1] - p[:, 1])[:, None, None] * (x - p[:, 0, None, None])) >= 0
            flat = (owner[chosen, None, None] * size + i) * size + j
            covered[flat.expand_as(inside)[inside]] = True
        areas.append(covered.view(k, -1).sum(dim=1).double() * cell * cell)
    return torch.cat(areas).numpy() if areas else np.zeros(0)
