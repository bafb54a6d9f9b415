"""Graphs of cloth meshes for the dynamics models (DESIGN.md section 8, paper Table 3).

Mesh edges come from the mesh's faces, in both directions, with their rest lengths (from the rest
positions). Collision edges join nodes closer than R = 0.036 m (paper) that are not mesh
neighbours; they are rebuilt every model step. K candidate states of the same mesh are batched as
one disjoint graph of K * N nodes: node ``k * N + i`` is vertex ``i`` of candidate ``k``.

The radius search works per candidate on (chunk, N, N) distance blocks (16 candidates at a time: on
CPU 1.7x faster than 64, which spill the cache), never on a dense
(K N) x (K N) matrix; torch keeps it on the device of the positions (CPU or CUDA).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from medor_core.topology import unique_edges

#: Collision-edge radius, metres (paper, MEDOR; VCD uses 0.045).
COLLISION_RADIUS_M = 0.036


@dataclass(frozen=True, eq=False)
class MeshGraph:
    """Topology of one mesh. senders, receivers: (2E,) int64, both directions of every edge;
    rest_lengths: (2E,) float32 metres; neighbours: (N, N) bool, mesh neighbours and self."""

    num_nodes: int
    senders: torch.Tensor
    receivers: torch.Tensor
    rest_lengths: torch.Tensor
    neighbours: torch.Tensor

    def to(self, device: torch.device | str) -> "MeshGraph":
        return MeshGraph(self.num_nodes, self.senders.to(device), self.receivers.to(device),
                         self.rest_lengths.to(device), self.neighbours.to(device))

    def batched(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mesh edges of K copies as one disjoint graph: senders, receivers (K 2E,), rest lengths."""
        offsets = (torch.arange(k, device=self.senders.device) * self.num_nodes).repeat_interleave(len(self.senders))
        return (self.senders.repeat(k) + offsets, self.receivers.repeat(k) + offsets, self.rest_lengths.repeat(k))


def mesh_graph(faces: np.ndarray, rest_positions: np.ndarray) -> MeshGraph:
    """Graph of a mesh with (F, 3) faces and (N, 3) rest positions."""
    n = int(np.asarray(rest_positions).shape[0])
    edges = unique_edges(faces)
    rest = np.linalg.norm(rest_positions[edges[:, 0]] - rest_positions[edges[:, 1]], axis=1)
    senders = np.concatenate([edges[:, 0], edges[:, 1]])
    receivers = np.concatenate([edges[:, 1], edges[:, 0]])
    neighbours = np.eye(n, dtype=bool)
    neighbours[senders, receivers] = True
    return MeshGraph(num_nodes=n, senders=torch.from_numpy(senders), receivers=torch.from_numpy(receivers),
                     rest_lengths=torch.from_numpy(np.concatenate([rest, rest]).astype(np.float32)),
                     neighbours=torch.from_numpy(neighbours))


def collision_edges(positions: torch.Tensor, neighbours: torch.Tensor, radius: float = COLLISION_RADIUS_M,
                    chunk: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """Collision edges of a (K, N, 3) batch: senders, receivers (C,) int64 into the K * N nodes,
    both directions, between non-neighbour nodes of the same candidate closer than ``radius``."""
    k, n, _ = positions.shape
    senders, receivers = [], []
    for start in range(0, k, chunk):
        block = positions[start:start + chunk]
        close = torch.cdist(block, block) < radius  # (chunk, N, N)
        close &= ~neighbours
        candidate, i, j = torch.nonzero(close, as_tuple=True)
        base = (candidate + start) * n
        senders.append(base + i)
        receivers.append(base + j)
    return torch.cat(senders), torch.cat(receivers)
