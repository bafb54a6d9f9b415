"""XPBD mass-spring cloth: the physics baseline with the learned model's interface (no weights).

Per model step of ``dt`` (0.05 s, the GNN's step) it runs ``substeps`` XPBD substeps on all K
candidates at once:

1. gravity on the velocities (times ``damping``), predicted positions; the picked node follows
   the picker kinematically (Algorithm 1 of the paper) with zero inverse mass;
2. ``iterations`` Gauss-Seidel passes over the constraints, vectorised by colour: the edges of
   each constraint group are greedily coloured into matchings (no two share a node), so a whole
   colour is projected at once without conflicts: stretch (mesh edges at their rest length),
   bending (the two vertices opposite each interior edge at their rest distance, compliance
   ``bend_compliance``), self-repulsion (non-neighbour pairs closer than ``thickness``, found by
   the collision-edge search once per model step), and the table (z >= ``thickness`` / 2);
   before them, ``friction`` removes a share of the tangential motion of nodes on the table;
3. velocities from the position change.

Defaults were chosen against the simulator: on 8 recorded Trousers pick-and-places (medor-collect,
resolution 0.025) a grid over friction, damping and bending compliance gave a final mean vertex
error of 64 mm at these values (no motion: 92 mm; stiffer, less damped values: 83 mm). Softer
bending (compliance 0.01) predicts better (54 mm) but leaves pulled sheets 9% stretched after the
settle, beyond the 5% the tests allow. On 30 recorded pick-and-places of the dynamics data (the
last 6 trajectories of data/dynamics-cpu as collected before the top-layer grasp rule, "no motion"
68 mm): 4 substeps x 5 iterations (the default) 44.5 mm, 4 x 6
44.8 mm (1.2x the time), 4 x 4 45.0 mm (but a pulled sheet stays 8.6% stretched), 3 x 4 47.5 mm,
2 x 6 49.2 mm, 1 x 8 53.1 mm.

Layout: positions are (N, 3, K), so that every mesh constraint gathers and scatters whole rows of
3 x K numbers with an index of the mesh's size, not of K times it, and every per-constraint
length is a sum of three contiguous K-vectors (on CPU, reductions over a last axis of 3 and
``linalg.norm`` took half the time): written by hand because no
library offers batched position-based cloth over many candidates of one mesh in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from medor_core.topology import hinges
from medor_dynamics.graph import MeshGraph, collision_edges

GRAVITY = 9.81


@dataclass(frozen=True)
class XpbdParams:
    dt: float = 0.05  # s per model step (the GNN's dt: 5 sim steps of 0.01 s)
    substeps: int = 4
    iterations: int = 5  # see the module docstring for 4 and 6
    bend_compliance: float = 2e-3  # m / N per unit inverse mass: floppy, like the simulator's cloth
    thickness: float = 0.006  # m kept between non-neighbour nodes; twice the table offset
    friction: float = 0.3  # share of the tangential motion of table-touching nodes removed per substep
    damping: float = 0.95  # velocity kept per substep
    relaxation: float = 1.6


def bending_pairs(faces: np.ndarray) -> np.ndarray:
    """(B, 2) vertices opposite each interior edge (the two triangles sharing it)."""
    opposite = hinges(faces)[:, 2:]
    opposite = np.sort(opposite[opposite[:, 0] != opposite[:, 1]], axis=1)
    return np.unique(opposite, axis=0).reshape(-1, 2)


def colour_matchings(pairs: np.ndarray) -> list[np.ndarray]:
    """Split (E, 2) node pairs into matchings (greedy edge colouring): index arrays into ``pairs``."""
    used: dict[int, set[int]] = {}
    colours: list[list[int]] = []
    for e, (a, b) in enumerate(np.asarray(pairs).tolist()):
        taken = used.setdefault(a, set()) | used.setdefault(b, set())
        colour = next(c for c in range(len(colours) + 1) if c not in taken)
        if colour == len(colours):
            colours.append([])
        colours[colour].append(e)
        used[a].add(colour)
        used[b].add(colour)
    return [np.array(c, dtype=np.int64) for c in colours]


class XpbdModel:
    """Physics-based dynamics with the rollout-engine interface (see rollout.py)."""

    history_length = 1

    def __init__(self, params: XpbdParams = XpbdParams()):
        self.params = params

    @property
    def dt(self) -> float:
        return self.params.dt

    def prepare(self, graph: MeshGraph, faces: np.ndarray, rest_positions: np.ndarray, k: int,
                device: torch.device, dtype: torch.dtype) -> dict:
        once = graph.senders < graph.receivers
        rest = torch.as_tensor(np.asarray(rest_positions), dtype=dtype, device=device)
        stretch = np.stack([graph.senders[once].numpy(), graph.receivers[once].numpy()], axis=1)
        bend = bending_pairs(faces)
        pairs = np.concatenate([stretch, bend])  # stretch and bending share the colours
        compliance = np.concatenate([np.zeros(len(stretch)), np.full(len(bend), self.params.bend_compliance)])
        groups = []
        for colour in colour_matchings(pairs):
            i = torch.as_tensor(pairs[colour, 0], device=device)
            j = torch.as_tensor(pairs[colour, 1], device=device)
            alpha = torch.as_tensor(compliance[colour], dtype=dtype, device=device)[:, None, None]
            groups.append((i, j, (rest[i] - rest[j]).norm(dim=1)[:, None, None], alpha))
        return {"groups": groups, "neighbours": graph.neighbours.to(device)}

    def step(self, history: torch.Tensor, picked: torch.Tensor, picker: torch.Tensor | None,
             constants: dict) -> torch.Tensor:
        """history: (K, H + 1, N, 3) positions, newest last; picked: (K,); picker: (K, 3) or None.
        Returns (K, N, 3) positions one model step later."""
        p = self.params
        k, _, n, _ = history.shape
        x = history[:, -1].permute(1, 2, 0).contiguous()  # (N, 3, K)
        v = (history[:, -1] - history[:, -2]).permute(1, 2, 0) / p.dt
        h = p.dt / p.substeps
        columns = torch.arange(k, device=x.device)
        inverse_mass = torch.ones(n, 1, k, dtype=x.dtype, device=x.device)
        if picker is not None:
            inverse_mass[picked, :, columns] = 0.0
            start = x[picked, :, columns].clone()  # (K, 3)
        gravity = torch.tensor([0.0, 0.0, -GRAVITY], dtype=x.dtype, device=x.device)[:, None]
        # self-repulsion pairs, once per model step (collision edges closer than the thickness)
        senders, receivers = collision_edges(x.permute(2, 0, 1), constants["neighbours"], p.thickness)
        keep = senders < receivers
        rep_k, rep_i, rep_j = senders[keep] // n, senders[keep] % n, receivers[keep] % n
        floor = p.thickness / 2
        gains = []  # per matching, the (E_c, 1, K) share of the correction each end takes (XPBD)
        for i, j, _, compliance in constants["groups"]:
            w_i, w_j = inverse_mass[i], inverse_mass[j]
            denominator = (w_i + w_j + compliance / (h * h)).clamp_min_(1e-9)
            gains.append((w_i / denominator, -w_j / denominator))
        for substep in range(1, p.substeps + 1):
            v = v * p.damping + gravity * h
            predicted = x + v * h
            touching = predicted[:, 2:3] <= floor  # friction before the constraints, so that they have the last word
            predicted = torch.cat([torch.where(touching, x[:, :2] + (predicted[:, :2] - x[:, :2]) * (1.0 - p.friction),
                                               predicted[:, :2]), predicted[:, 2:3]], dim=1)
            if picker is not None:
                predicted[picked, :, columns] = start + (picker - start) * (substep / p.substeps)
            for _ in range(p.iterations):
                for (i, j, rest, _), (gain_i, gain_j) in zip(constants["groups"], gains):  # one matching at a time
                    delta = predicted[j] - predicted[i]  # (E_c, 3, K)
                    length = (delta * delta).sum(dim=1, keepdim=True).sqrt_().clamp_min_(1e-9)  # (E_c, 1, K)
                    error = 1.0 - rest / length
                    predicted.index_add_(0, i, delta * (error * gain_i))
                    predicted.index_add_(0, j, delta * (error * gain_j))
                if len(rep_k):
                    a, b = predicted[rep_i, :, rep_k], predicted[rep_j, :, rep_k]  # (C, 3)
                    delta = b - a
                    length = (delta * delta).sum(dim=1, keepdim=True).sqrt_().clamp_min_(1e-9)
                    w_a, w_b = inverse_mass[rep_i, :, rep_k], inverse_mass[rep_j, :, rep_k]  # (C, 1)
                    push = (length - p.thickness).clamp_max(0.0) / (w_a + w_b).clamp_min(1e-9) * (delta / length)
                    total = torch.zeros(n, k, 3, dtype=x.dtype, device=x.device)
                    total.index_put_((rep_i, rep_k), 0.5 * w_a * push, accumulate=True)
                    total.index_put_((rep_j, rep_k), -0.5 * w_b * push, accumulate=True)
                    predicted = predicted + p.relaxation * total.permute(0, 2, 1)
                predicted[:, 2].clamp_(min=floor)
            v = (predicted - x) / h
            x = predicted
        return x.permute(2, 0, 1).contiguous()
