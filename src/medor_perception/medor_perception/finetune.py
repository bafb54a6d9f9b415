"""Test-time fine-tuning of the reconstructed mesh against the observed point cloud.

MEDOR's procedure (reference code): a per-vertex offset, initialised at zero, is optimised with
Adam (re-created at ``restart_optimizer_at``) on

- chamfer: mean over the observed points of the squared distance to the nearest *visible* vertex
  (visibility of the current vertices recomputed every ``visibility_every`` iterations);
- consistency (first ``consistency_iterations`` only): each vertex whose canonical coordinate has an
  observed point's predicted canonical coordinate nearby (the nearest occupied cell of a
  ``consistency_grid``^3 voxel grid within ``consistency_radius``) is pulled to the mean observed
  3D position of that cell's points;
- table: mean(relu(table_margin - z)^2), keeping vertices above the table plane z = 0.

The chamfer's nearest visible vertices are found under no_grad and the loss gathers the matched
vertices (the gradient of a min is that of its argmin), so the backward pass is a gather, not a
P x N matrix. The search is a scipy KD-tree on the visible vertices (default) or ``torch.cdist`` in
chunks of observed points (chunk x N memory); both give the same matches (up to ties). On one CPU
thread for N = 2000, P = 8000, 100 iterations take about 0.5 s with the KD-tree (about 4 ms a
search) and about 4.2 s with the chunked cdist (16 M distances and their argmin a search,
memory-bound), hence the KD-tree default. ``nearest_every`` = k > 1 searches every k iterations
only and keeps the assignment in between (0.19 s instead of 0.5 s at k = 5; the matches then lag
the moving vertices by up to k - 1 Adam steps of about ``learning_rate`` each, small against the
mesh's edge length, but an observed point may stay with a vertex that is no longer its nearest).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from medor_core.types import InvalidDataError

_CHUNK_ELEMENTS = 1 << 22  # observed points x visible vertices per cdist chunk (16 MiB of float32)


@dataclass(frozen=True)
class FinetuneConfig:
    """Fine-tuning hyper-parameters (reference code's defaults); lengths in metres, canonical
    lengths in the unit canonical box.

    nearest: how the chamfer finds each observed point's nearest visible vertex: "kdtree"
        (scipy cKDTree) or "cdist" (chunked torch.cdist).
    nearest_every: search every this many iterations, keeping the assignment in between.
    """

    iterations: int = 100
    learning_rate: float = 1e-3
    chamfer_weight: float = 1.0
    consistency_weight: float = 10.0
    consistency_iterations: int = 50
    table_weight: float = 10.0
    table_margin: float = 0.005
    restart_optimizer_at: int = 50
    visibility_every: int = 25
    consistency_grid: int = 64
    consistency_radius: float = 2.0 / 64
    nearest: str = "kdtree"
    nearest_every: int = 1

    def __post_init__(self) -> None:
        for name in ("iterations", "consistency_iterations", "restart_optimizer_at"):
            if getattr(self, name) < 0:
                raise InvalidDataError(f"{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("visibility_every", "consistency_grid", "nearest_every"):
            if getattr(self, name) < 1:
                raise InvalidDataError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("chamfer_weight", "consistency_weight", "table_weight", "table_margin", "consistency_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InvalidDataError(f"{name}: must be finite and >= 0, got {value}")
        if self.nearest not in ("kdtree", "cdist"):
            raise InvalidDataError(f"nearest: {self.nearest!r} is not 'kdtree' or 'cdist'")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise InvalidDataError(f"learning_rate: must be finite and > 0, got {self.learning_rate}")


@dataclass(frozen=True, eq=False)
class FinetuneResult:
    """vertices: (N, 3) float32 fine-tuned world positions, metres.
    losses: per-iteration (iterations,) float64 arrays "total" (weighted sum) and the unweighted
        terms "chamfer", "consistency" (0 from consistency_iterations on) and "table"; a term whose
        weight is 0 is not computed and reads 0.
    visible: (N,) bool visibility of the fine-tuned vertices.
    visibility_calls: iterations at which visibility was recomputed (the final call is ``iterations``).
    """

    vertices: np.ndarray
    losses: dict[str, np.ndarray]
    visible: np.ndarray
    visibility_calls: tuple[int, ...] = field(default=())


def _finite(name: str, value, shape: tuple) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "fiub":
        raise InvalidDataError(f"{name}: expected a numeric array, got dtype {array.dtype}")
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        pretty = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InvalidDataError(f"{name}: expected shape {pretty}, got {array.shape}")
    if not np.isfinite(array).all():
        raise InvalidDataError(f"{name}: contains {int((~np.isfinite(array)).sum())} non-finite values")
    return array


def consistency_targets(vertex_canonical: np.ndarray, observed_points: np.ndarray, observed_canonical: np.ndarray,
                        grid: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Matched vertices and their targets for the consistency term (reference code).

    The observed points' predicted canonical coordinates are binned into a ``grid``^3 voxel grid
    over [0, 1]^3; each vertex is matched to the occupied voxel whose centre is nearest its
    canonical coordinate if that centre is within ``radius``; its target is the mean observed
    position of that voxel's points. Returns indices (M,) int64 of the matched vertices and
    targets (M, 3) float64, metres.
    """
    if len(observed_points) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    cells = np.clip(np.floor(np.asarray(observed_canonical, np.float64) * grid), 0, grid - 1).astype(np.int64)
    flat = (cells[:, 0] * grid + cells[:, 1]) * grid + cells[:, 2]
    occupied, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.zeros((len(occupied), 3))
    np.add.at(sums, inverse.ravel(), np.asarray(observed_points, np.float64))
    means = sums / counts[:, None]
    centres = (np.stack(np.unravel_index(occupied, (grid, grid, grid)), axis=1) + 0.5) / grid
    distance, nearest = cKDTree(centres).query(np.asarray(vertex_canonical, np.float64),
                                               distance_upper_bound=radius)
    matched = np.flatnonzero(np.isfinite(distance))
    return matched.astype(np.int64), means[nearest[matched]]


def _nearest_cdist(points: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """(P,) int64 index into ``candidates`` (C, 3) of each point's nearest, chunked torch.cdist."""
    chunk = max(1, _CHUNK_ELEMENTS // max(1, len(candidates)))
    out = torch.empty(len(points), dtype=torch.int64)
    for start in range(0, len(points), chunk):
        out[start:start + chunk] = torch.cdist(points[start:start + chunk], candidates).argmin(dim=1)
    return out


def finetune(vertices: np.ndarray, faces: np.ndarray, vertex_canonical: np.ndarray, observed_points: np.ndarray,
             observed_canonical: np.ndarray, visibility: Callable[[np.ndarray], np.ndarray],
             config: FinetuneConfig = FinetuneConfig()) -> FinetuneResult:
    """Fine-tune a reconstructed mesh to the observation.

    vertices: (N, 3) world positions, metres; faces: (F, 3) int vertex indices (validated; the
    ``visibility`` callable is what uses the mesh's connectivity); vertex_canonical: (N, 3) in
    [0, 1]; observed_points: (P, 3) world points of the cloth pixels, metres; observed_canonical:
    (P, 3) the network's predicted canonical coordinate of each observed point; visibility: maps
    (N, 3) float32 vertices to (N,) bool (e.g. ``medor_core.raycast.visible_vertices`` with the
    camera and faces bound). With no visible vertex the chamfer term is 0 until visibility changes.
    """
    if not isinstance(config, FinetuneConfig):
        raise InvalidDataError(f"config: expected a FinetuneConfig, got {type(config).__name__}")
    vertices = _finite("vertices", vertices, (None, 3)).astype(np.float32)
    n = len(vertices)
    if n == 0:
        raise InvalidDataError("vertices: the mesh has no vertices")
    faces = _finite("faces", faces, (None, 3))
    if faces.dtype.kind not in "iu" or (faces.size and (faces.min() < 0 or faces.max() >= n)):
        raise InvalidDataError(f"faces: expected integer indices in [0, {n})")
    vertex_canonical = _finite("vertex_canonical", vertex_canonical, (n, 3))
    if vertex_canonical.size and (vertex_canonical.min() < -1e-6 or vertex_canonical.max() > 1 + 1e-6):
        raise InvalidDataError("vertex_canonical: values must lie in [0, 1]")
    observed_points = _finite("observed_points", observed_points, (None, 3)).astype(np.float32)
    observed_canonical = _finite("observed_canonical", observed_canonical, (len(observed_points), 3))
    if not callable(visibility):
        raise InvalidDataError(f"visibility: expected a callable, got {type(visibility).__name__}")

    def visible_of(positions: np.ndarray) -> np.ndarray:
        result = np.asarray(visibility(positions))
        if result.shape != (n,) or (result.dtype != np.bool_ and not np.isin(result, (0, 1)).all()):
            raise InvalidDataError(f"visibility: must return ({n},) bool, got shape {result.shape} "
                                   f"dtype {result.dtype}")
        return result.astype(bool)

    matched, targets = consistency_targets(vertex_canonical, observed_points, observed_canonical,
                                           config.consistency_grid, config.consistency_radius)
    matched_t = torch.from_numpy(matched)
    targets_t = torch.from_numpy(targets.astype(np.float32))
    base = torch.from_numpy(vertices)
    observed = torch.from_numpy(observed_points)
    offset = torch.zeros_like(base, requires_grad=True)
    optimizer = torch.optim.Adam([offset], lr=config.learning_rate)

    names = ("total", "chamfer", "consistency", "table")
    losses = {name: np.zeros(config.iterations) for name in names}
    calls: list[int] = []
    visible_index = torch.zeros(0, dtype=torch.int64)
    assignment = None
    zero = torch.zeros(())
    for iteration in range(config.iterations):
        if iteration == config.restart_optimizer_at and iteration > 0:
            optimizer = torch.optim.Adam([offset], lr=config.learning_rate)  # as the reference: fresh moments
        current = base + offset
        if iteration % config.visibility_every == 0:
            visible_index = torch.from_numpy(np.flatnonzero(visible_of(current.detach().numpy().copy())))
            calls.append(iteration)
            assignment = None
        chamfer = zero
        if len(visible_index) and len(observed) and config.chamfer_weight > 0:
            candidates = current.detach()[visible_index]
            if assignment is None or iteration % config.nearest_every == 0:
                if config.nearest == "kdtree":
                    _, nearest = cKDTree(candidates.numpy()).query(observed_points)
                    nearest = torch.from_numpy(np.asarray(nearest, np.int64))
                else:
                    nearest = _nearest_cdist(observed, candidates)
                assignment = visible_index[nearest]
            chamfer = ((observed - current[assignment]) ** 2).sum(dim=1).mean()
        consistency = zero
        if iteration < config.consistency_iterations and len(matched) and config.consistency_weight > 0:
            consistency = ((current[matched_t] - targets_t) ** 2).sum(dim=1).mean()
        table = (torch.relu(config.table_margin - current[:, 2]) ** 2).mean()
        total = config.chamfer_weight * chamfer + config.table_weight * table
        if iteration < config.consistency_iterations:
            total = total + config.consistency_weight * consistency
        optimizer.zero_grad(set_to_none=True)
        if total.requires_grad:
            total.backward()
            optimizer.step()
        for name, value in zip(names, (total.detach(), chamfer.detach(), consistency.detach(), table.detach())):
            losses[name][iteration] = value.item()

    final = (base + offset).detach().numpy().astype(np.float32)
    calls.append(config.iterations)
    return FinetuneResult(vertices=final, losses=losses, visible=visible_of(final.copy()),
                          visibility_calls=tuple(calls))
