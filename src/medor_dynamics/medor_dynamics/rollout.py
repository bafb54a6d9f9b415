"""Batched rollouts: K candidate pick-and-places from one mesh state, all at once.

Each action is the model-time version of the simulator's primitive (reference code): the picked
vertex (given, or the vertex nearest the pick point) follows the picker kinematically along the
straight line from its position to the place point over ``pull_steps`` model steps, then is
released and the cloth settles ``settle_steps`` steps (10 and 6 in the reference code; a model
step is 0.05 s). The cloth starts at rest. Candidates are processed ``chunk_size`` at a time, on
any torch device and dtype.

A model provides ``history_length`` (the positions it needs before the current ones), ``dt``,
``prepare(graph, faces, rest_positions, k, device, dtype)`` and ``step(history, picked, picker,
constants)``; see ``gnn.GnnDynamics`` and ``xpbd.XpbdModel``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from medor_core.types import ClothMesh, RolloutRequest, RolloutResult
from medor_dynamics.graph import mesh_graph

#: Model steps while the picker pulls, and after the release (reference code).
DEFAULT_PULL_STEPS = 10
DEFAULT_SETTLE_STEPS = 6


@dataclass(frozen=True)
class RolloutConfig:
    pull_steps: int = DEFAULT_PULL_STEPS
    settle_steps: int = DEFAULT_SETTLE_STEPS
    chunk_size: int = 512
    device: str = "cpu"
    dtype: str = "float32"  # or "bfloat16", "float64"


def nearest_vertices(positions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(K,) index of the vertex of (N, 3) ``positions`` nearest to each of the (K, 3) ``points``."""
    return np.argmin(((points[:, None, :] - positions[None, :, :]) ** 2).sum(axis=-1), axis=1)


def rollout(model, mesh: ClothMesh, picks: np.ndarray, places: np.ndarray, pick_vertices: np.ndarray | None = None,
            config: RolloutConfig = RolloutConfig(), frames: bool = False) -> np.ndarray:
    """(K, N, 3) float32 predicted final positions of K pick-and-places from ``mesh``; with
    ``frames``, (K, 1 + pull_steps + settle_steps, N, 3): the start and every model step."""
    device, dtype = torch.device(config.device), getattr(torch, config.dtype)
    positions = mesh.positions.astype(np.float64)
    rest = mesh.rest_positions if mesh.rest_positions is not None else mesh.positions
    graph = mesh_graph(mesh.faces, rest.astype(np.float64))
    picks, places = np.asarray(picks, np.float64), np.asarray(places, np.float64)
    vertices = nearest_vertices(positions, picks) if pick_vertices is None else np.asarray(pick_vertices, np.int64)
    finals = []
    for start in range(0, len(picks), config.chunk_size):
        stop = min(start + config.chunk_size, len(picks))
        k = stop - start
        constants = model.prepare(graph, mesh.faces, rest, k, device, dtype)
        state = torch.as_tensor(positions, dtype=dtype, device=device).expand(k, -1, -1)
        history = state[:, None].repeat(1, model.history_length + 1, 1, 1)  # at rest
        picked = torch.as_tensor(vertices[start:stop], device=device)
        begin = torch.as_tensor(positions[vertices[start:stop]], dtype=dtype, device=device)
        end = torch.as_tensor(places[start:stop], dtype=dtype, device=device)
        steps = [state] if frames else []
        with torch.no_grad():
            for step in range(config.pull_steps + config.settle_steps):
                pulling = step < config.pull_steps
                picker = begin + (end - begin) * ((step + 1) / config.pull_steps) if pulling else None
                new = model.step(history, picked, picker, constants)
                history = torch.cat([history[:, 1:], new[:, None]], dim=1)
                if frames:
                    steps.append(new)
        done = torch.stack(steps, dim=1) if frames else history[:, -1]
        finals.append(done.to(torch.float32).cpu().numpy())
    return np.concatenate(finals)


def predict(model, request: RolloutRequest, config: RolloutConfig = RolloutConfig()) -> RolloutResult:
    """Serve a PredictRollouts request (0 steps in the request mean the config's defaults)."""
    begin = time.perf_counter()
    steps = RolloutConfig(pull_steps=request.num_pull_steps or config.pull_steps,
                          settle_steps=request.num_settle_steps or config.settle_steps,
                          chunk_size=config.chunk_size, device=config.device, dtype=config.dtype)
    final = rollout(model, request.mesh, request.picks, request.places, request.pick_vertices, steps)
    return RolloutResult(final_positions=final, compute_time_s=time.perf_counter() - begin)


def flat_grid(side: int = 12, spacing: float = 0.02) -> ClothMesh:
    """A flat square cloth of side x side vertices ``spacing`` apart, 1 cm above the table (two
    triangles per cell): a garment-free mesh for warming a model up."""
    u, v = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    positions = np.stack([u.ravel() * spacing, v.ravel() * spacing, np.full(side * side, 0.01)], axis=1)
    corner = (u[:-1, :-1] * side + v[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([corner, corner + side, corner + 1], axis=1),
                            np.stack([corner + 1, corner + side, corner + side + 1], axis=1)])
    return ClothMesh(positions=positions.astype(np.float32), faces=faces.astype(np.int32),
                     rest_positions=positions.astype(np.float32))


#: Candidates of ``flat_grid`` per warm-up batch: torch.compile specialises graphs with fewer and
#: more than 32766 edges (its 32-bit index guard), so one batch of each compiles both.
WARM_UP_BATCHES = (2, 40)


def warm_up(model, config: RolloutConfig = RolloutConfig()) -> None:
    """Roll a flat grid forward once per WARM_UP_BATCHES size, one model step each, so that a
    compiled model (``GnnDynamics.enable_compile``) compiles now rather than in the first request."""
    grid = flat_grid()
    for k in WARM_UP_BATCHES:
        picks = grid.positions[np.arange(k) % grid.num_vertices]
        steps = RolloutConfig(pull_steps=1, settle_steps=0, chunk_size=k, device=config.device, dtype=config.dtype)
        rollout(model, grid, picks, picks + [0.02, 0.0, 0.02], config=steps)
