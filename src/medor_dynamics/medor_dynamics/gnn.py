"""GNN mesh dynamics: encode-process-decode over mesh and collision edges (paper Table 3, GNS/VCD).

Nodes: the last ``history`` velocities (3 each), height above the table (1), picked one-hot (2).
Edges: displacement sender - receiver (3), its norm (1), deviation from the rest length (1; 0 for
collision edges), edge type one-hot (mesh, collision). Encoders and decoder are MLPs with
``mlp_layers`` hidden layers of ``hidden`` units (paper: 3 x 128); the processor is
``message_passing_steps`` (paper: 10) interaction blocks with residual node and edge updates and
sum aggregation. With ``global_latent`` each graph (candidate) also carries one latent vector, the
global attribute of Battaglia et al.'s GN block: started from the mean and max of the encoded
nodes, fed to every node update and updated from the new nodes in every block, so a pull reaches
the whole garment within one model step (5 message-passing steps on the 2.5 cm planning mesh reach
12.5 cm; a stiff crumpled garment is lifted whole). The decoder predicts each node's acceleration;
integration is semi-implicit Euler over ``dt`` = 0.05 s (``integrate``; training's targets come from
its inverse, ``acceleration_of``), and the picked node follows the picker kinematically
(Algorithm 1). The feature layout is the model's own (``features``): training builds its inputs with
it, never by patching columns. Input and output normalisation statistics are buffers of the model,
so they travel in its checkpoint.

Rollouts (``step``) run the network in the rollout dtype with weights of that dtype (pure bfloat16,
not autocast), and through ``torch.compile`` after ``enable_compile()``: on a 2-core CPU the
element-wise work around the matrix products costs as much as the products, and inductor fuses it.

Configs: ``full`` (the paper's sizes), ``cpu`` (64 units, 2 hidden layers, 5 message-passing steps:
the CPU-sized model under models/) and ``tiny`` (same code path, for tests).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from medor_dynamics.graph import COLLISION_RADIUS_M, MeshGraph, collision_edges


@dataclass(frozen=True)
class GnnConfig:
    hidden: int = 128
    mlp_layers: int = 3
    message_passing_steps: int = 10
    history: int = 5  # velocities in the node input (VCD: 5)
    collision_radius: float = COLLISION_RADIUS_M
    dt: float = 0.05  # s per model step
    # the picked node is moved to this step's picker position before the network sees the history
    # (``seen_history``), so its last velocity is the picker's current one: without it the network
    # learns the pull's direction one step late and must guess it at the first step (a rollout from
    # rest then drifted 10-15 cm in one direction whatever the pick, measured). Checkpoints without
    # the field predate it and load with False.
    picker_moves_first: bool = True
    # one latent per graph, fed to every node update (see the module docstring); checkpoints without
    # the field predate it and load with False
    global_latent: bool = False

    @property
    def node_features(self) -> int:
        return 3 * self.history + 1 + 2

    edge_features = 3 + 1 + 1 + 2


CONFIGS = {
    "full": GnnConfig(),
    # trainable and usable for planning on a 2-core CPU (the model shipped under models/)
    "cpu": GnnConfig(hidden=64, mlp_layers=2, message_passing_steps=5),
    # the `cpu` sizes with the global latent: a pull seen garment-wide within one step
    "cpu-global": GnnConfig(hidden=64, mlp_layers=2, message_passing_steps=5, global_latent=True),
    "tiny": GnnConfig(hidden=16, mlp_layers=1, message_passing_steps=2, history=2),
    "tiny-global": GnnConfig(hidden=16, mlp_layers=1, message_passing_steps=2, history=2, global_latent=True),
}


def mlp(inputs: int, hidden: int, outputs: int, layers: int, layer_norm: bool = True) -> nn.Sequential:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    modules.append(nn.Linear(width, outputs))
    if layer_norm:
        modules.append(nn.LayerNorm(outputs))
    return nn.Sequential(*modules)


class Normalizer(nn.Module):
    """Feature-wise (x - mean) / std with statistics set from training data (``fit``)."""

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def fit(self, samples: torch.Tensor) -> None:
        """samples: (M, size)."""
        self.mean.copy_(samples.mean(dim=0))
        self.std.copy_(samples.std(dim=0).clamp_min(1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std + self.mean


class InteractionBlock(nn.Module):
    def __init__(self, config: GnnConfig):
        super().__init__()
        h = config.hidden
        self.edge_mlp = mlp(3 * h, h, h, config.mlp_layers)
        self.node_mlp = mlp((3 if config.global_latent else 2) * h, h, h, config.mlp_layers)
        self.global_mlp = mlp(3 * h, h, h, config.mlp_layers) if config.global_latent else None

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, index: "EdgeIndex",
                latent: torch.Tensor | None = None):
        """edge_mlp([edge, sender, receiver]) and node_mlp([node, sum of incoming edges]), residual;
        with a (K, h) global ``latent`` of the K graphs (equal node counts), node_mlp([node, sum,
        its graph's latent]) and then latent + global_mlp([latent, mean, max of its new nodes]).
        Returns (nodes, edges, latent).

        The edge MLP's first layer is applied by parts: its sender and receiver columns multiply the
        (K N) node latents once, and each edge sums the two products it needs with one
        ``embedding_bag`` (a fused gather-sum); that is the same sum as multiplying the concatenated
        (E, 3 h) input, for a third of the first layer's work (there are ~6 edges per node) and no
        (E, 3 h) copy. The incoming edges are summed with ``embedding_bag`` too, over the edges sorted
        by receiver: on CPU both are several times faster than indexing and ``index_add_``."""
        first = self.edge_mlp[0]
        h = nodes.shape[1]
        w_edge, w_sender, w_receiver = first.weight.split(h, dim=1)
        by_node = nn.functional.linear(nodes, torch.cat([w_sender, w_receiver])).reshape(-1, h)  # (2 K N, h)
        endpoints = nn.functional.embedding_bag(index.endpoints, by_node, index.pairs, mode="sum")
        hidden = nn.functional.linear(edges, w_edge, first.bias) + endpoints
        edges = edges + self.edge_mlp[1:](hidden)
        aggregated = nn.functional.embedding_bag(index.by_receiver, edges, index.receiver_starts, mode="sum")
        if latent is None:
            return nodes + self.node_mlp(torch.cat([nodes, aggregated], dim=1)), edges, None
        k = latent.shape[0]
        broadcast = latent.repeat_interleave(nodes.shape[0] // k, dim=0)
        nodes = nodes + self.node_mlp(torch.cat([nodes, aggregated, broadcast], dim=1))
        return nodes, edges, latent + self.global_mlp(torch.cat([latent, *pooled(nodes, k)], dim=1))


def pooled(nodes: torch.Tensor, graphs: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, h) mean and max of the (K N, h) node latents of K graphs of N nodes each."""
    per_graph = nodes.reshape(graphs, -1, nodes.shape[1])
    return per_graph.mean(dim=1), per_graph.amax(dim=1)


@dataclass(frozen=True, eq=False)
class EdgeIndex:
    """The index tensors every message-passing step of one forward pass shares (``edge_index``).

    endpoints: (2 E,) rows of the (2 K N, h) sender/receiver products, 2 s and 2 r + 1 per edge;
    pairs: (E,) start of each edge's two rows in ``endpoints``; by_receiver: (E,) edge numbers
    sorted by receiver; receiver_starts: (K N,) start of each node's incoming edges in
    ``by_receiver`` (a node without any gets an empty bag, i.e. zeros)."""

    endpoints: torch.Tensor
    pairs: torch.Tensor
    by_receiver: torch.Tensor
    receiver_starts: torch.Tensor


def edge_index(senders: torch.Tensor, receivers: torch.Tensor, num_nodes: int) -> EdgeIndex:
    endpoints = torch.stack([2 * senders, 2 * receivers + 1], dim=1).reshape(-1)
    pairs = torch.arange(0, len(endpoints), 2, device=senders.device)
    by_receiver = torch.argsort(receivers, stable=True)
    incoming = torch.zeros(num_nodes, dtype=torch.int64, device=senders.device)
    incoming.index_add_(0, receivers, torch.ones_like(receivers))
    return EdgeIndex(endpoints, pairs, by_receiver, torch.cumsum(incoming, 0) - incoming)


@dataclass(frozen=True, eq=False)
class GraphInputs:
    """Features of one batch: nodes (K N, node_features), edges (E, edge_features), senders and
    receivers (E,) into the K N nodes; graphs: K, the number of graphs (N nodes each)."""

    nodes: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    graphs: int = 1


class GnnDynamics(nn.Module):
    def __init__(self, config: GnnConfig = CONFIGS["full"]):
        super().__init__()
        self.config = config
        h = config.hidden
        self.node_encoder = mlp(config.node_features, h, h, config.mlp_layers)
        self.edge_encoder = mlp(config.edge_features, h, h, config.mlp_layers)
        self.processor = nn.ModuleList(InteractionBlock(config) for _ in range(config.message_passing_steps))
        self.global_encoder = mlp(2 * h, h, h, config.mlp_layers) if config.global_latent else None
        self.decoder = mlp(h, h, 3, config.mlp_layers, layer_norm=False)
        self.node_normalizer = Normalizer(config.node_features)
        self.edge_normalizer = Normalizer(config.edge_features)
        self.output_normalizer = Normalizer(3)
        self.compile_inference = False  # set by enable_compile()
        self._inference_cache: dict = {}  # a plain dict, so not a submodule: see inference_network

    def enable_compile(self) -> None:
        """Run rollouts through ``torch.compile`` (inductor; fuses the element-wise work around the
        matrix products, which dominates on CPU). The first step compiles: 35 s for the `cpu` config on
        2 cores the first time on a machine, 11 s once inductor has cached its kernels under /tmp;
        shapes are dynamic, so other K and edge counts do not compile again."""
        self.compile_inference = True
        self._inference_cache.clear()

    def inference_network(self, dtype: torch.dtype):
        """``network`` for rollouts in ``dtype``: this model's own in float32, otherwise a copy with
        its weights cast to ``dtype`` (pure bfloat16 instead of autocast: no casts around each layer),
        compiled after ``enable_compile``. The copy is rebuilt whenever the weights change (training
        validates with rollouts between optimiser steps), which their versions tell."""
        parameters = tuple(self.parameters())
        if dtype == parameters[0].dtype and not self.compile_inference:
            return self.network
        key = (dtype, tuple((p.data_ptr(), p._version) for p in parameters))
        if key not in self._inference_cache:
            copy = GnnDynamics(self.config).to(parameters[0].device)
            copy.load_state_dict(self.state_dict())
            copy = copy.to(dtype).eval()
            network = torch.compile(copy.network, dynamic=True) if self.compile_inference else copy.network
            self._inference_cache.clear()
            self._inference_cache[key] = network
        return self._inference_cache[key]

    # -- the rollout-engine interface (see rollout.py) -------------------------------------------
    @property
    def history_length(self) -> int:
        return self.config.history

    @property
    def dt(self) -> float:
        return self.config.dt

    def prepare(self, graph: MeshGraph, faces: np.ndarray, rest_positions: np.ndarray, k: int,
                device: torch.device, dtype: torch.dtype) -> dict:
        senders, receivers, rest = graph.batched(k)
        return {"senders": senders.to(device), "receivers": receivers.to(device), "rest": rest.to(device),
                "neighbours": graph.neighbours.to(device), "dtype": dtype}

    def step(self, history: torch.Tensor, picked: torch.Tensor, picker: torch.Tensor | None,
             constants: dict) -> torch.Tensor:
        """history: (K, H + 1, N, 3) positions, newest last; picked: (K,); picker: (K, 3) or None.
        Returns (K, N, 3) positions one model step later."""
        k, _, n, _ = history.shape
        seen = self.seen_history(history, picked, picker) if picker is not None else history
        inputs = self.features(seen, picked if picker is not None else None, constants)
        dtype = constants["dtype"]
        normalized = self.inference_network(dtype)(
            self.node_normalizer(inputs.nodes).to(dtype), self.edge_normalizer(inputs.edges).to(dtype),
            inputs.senders, inputs.receivers, inputs.graphs)
        acceleration = self.output_normalizer.inverse(normalized.float()).reshape(k, n, 3).to(history.dtype)
        positions = self.integrate(history, acceleration)
        if picker is not None:
            positions[torch.arange(k, device=positions.device), picked] = picker.to(positions.dtype)
        return positions

    def seen_history(self, history: torch.Tensor, picked: torch.Tensor, picker_next: torch.Tensor,
                     holding: torch.Tensor | None = None) -> torch.Tensor:
        """The (K, H + 1, N, 3) history the network sees: with ``picker_moves_first``, each holding
        candidate's picked node already at its (K, 3) next picker position (training and rollouts
        both build their inputs with this)."""
        if not self.config.picker_moves_first:
            return history
        rows = torch.arange(history.shape[0], device=history.device)
        if holding is not None:
            rows, picked, picker_next = rows[holding], picked[holding], picker_next[holding]
        seen = history.clone()
        seen[rows, -1, picked] = picker_next.to(history.dtype)
        return seen

    # -- the integrator and its inverse (the only place either is written) -----------------------
    def integrate(self, history: torch.Tensor, acceleration: torch.Tensor) -> torch.Tensor:
        """Semi-implicit Euler: (K, H + 1, N, 3) positions and (K, N, 3) accelerations -> the (K, N, 3)
        positions one step of ``dt`` later."""
        velocity = (history[:, -1] - history[:, -2]) / self.dt + acceleration * self.dt
        return history[:, -1] + velocity * self.dt

    def acceleration_of(self, history: torch.Tensor, next_positions: torch.Tensor) -> torch.Tensor:
        """The inverse of ``integrate``: the (K, N, 3) acceleration that takes ``history`` to
        ``next_positions`` (the training target)."""
        return (next_positions - 2 * history[:, -1] + history[:, -2]) / self.dt**2

    # -- features and network --------------------------------------------------------------------
    def features(self, history: torch.Tensor, picked: torch.Tensor | None, constants: dict,
                 holding: torch.Tensor | None = None) -> GraphInputs:
        """Raw (unnormalised) node and edge features of a (K, H + 1, N, 3) position history.

        picked: (K,) vertex each candidate's picker holds, or None when no candidate holds the cloth;
        holding: (K,) bool, which candidates still hold it (default: all), so that one batch can mix
        samples from the pull and from the settling after the release."""
        k, steps, n, _ = history.shape
        history = history.float()
        velocities = (history[:, 1:] - history[:, :-1]) / self.dt  # (K, H, N, 3)
        velocities = velocities[:, -self.config.history:]
        if velocities.shape[1] < self.config.history:  # pad a short history with rest
            pad = velocities.new_zeros(k, self.config.history - velocities.shape[1], n, 3)
            velocities = torch.cat([pad, velocities], dim=1)
        current = history[:, -1]
        is_picked = torch.zeros(k, n, device=history.device)
        if picked is not None:
            rows = torch.arange(k, device=history.device)
            if holding is not None:
                rows, picked = rows[holding], picked[holding]
            is_picked[rows, picked] = 1.0
        nodes = torch.cat([velocities.permute(0, 2, 1, 3).reshape(k, n, -1), current[..., 2:3],
                           is_picked[..., None], 1.0 - is_picked[..., None]], dim=-1).reshape(k * n, -1)
        flat = current.reshape(k * n, 3)
        mesh_s, mesh_r = constants["senders"], constants["receivers"]
        coll_s, coll_r = collision_edges(current, constants["neighbours"], self.config.collision_radius)
        senders, receivers = torch.cat([mesh_s, coll_s]), torch.cat([mesh_r, coll_r])
        displacement = flat[senders] - flat[receivers]
        norm = displacement.norm(dim=1, keepdim=True)
        deviation = torch.zeros_like(norm)
        deviation[:len(mesh_s)] = norm[:len(mesh_s)] - constants["rest"].float()[:, None]
        edge_type = torch.zeros(len(senders), 2, device=history.device)
        edge_type[:len(mesh_s), 0] = 1.0
        edge_type[len(mesh_s):, 1] = 1.0
        edges = torch.cat([displacement, norm, deviation, edge_type], dim=1)
        return GraphInputs(nodes=nodes, edges=edges, senders=senders, receivers=receivers, graphs=k)

    def forward(self, inputs: GraphInputs) -> torch.Tensor:
        """Normalised acceleration (K N, 3) of a batch of raw features."""
        return self.network(self.node_normalizer(inputs.nodes), self.edge_normalizer(inputs.edges),
                            inputs.senders, inputs.receivers, inputs.graphs)

    def network(self, nodes: torch.Tensor, edges: torch.Tensor, senders: torch.Tensor,
                receivers: torch.Tensor, graphs: int = 1) -> torch.Tensor:
        """Encode-process-decode of normalised features: nodes (K N, node_features), edges (E,
        edge_features), senders and receivers (E,) -> normalised acceleration (K N, 3). graphs: K
        (only the global latent needs it)."""
        index = edge_index(senders, receivers, nodes.shape[0])
        nodes, edges = self.node_encoder(nodes), self.edge_encoder(edges)
        latent = self.global_encoder(torch.cat(pooled(nodes, graphs), dim=1)) if self.config.global_latent else None
        for block in self.processor:
            nodes, edges, latent = block(nodes, edges, index, latent)
        return self.decoder(nodes)


def save_checkpoint(path, model: GnnDynamics, extra: dict | None = None) -> None:
    """Atomically write the weights, normalisation statistics and config (plain tensors and numbers)."""
    import os

    payload = {"config": asdict(model.config), "state_dict": model.state_dict(), **(extra or {})}
    tmp = f"{path}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, device: str = "cpu") -> GnnDynamics:
    """Load with ``weights_only=True``; a bad file or field fails with the file named."""
    import pickle

    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as error:
        raise ValueError(f"{path}: cannot load the GNN checkpoint: {str(error).splitlines()[0]}") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: a checkpoint is a dict with 'config' and 'state_dict', got {type(payload).__name__}")
    for field in ("config", "state_dict"):
        if field not in payload:
            raise ValueError(f"{path}: checkpoint has no '{field}' field")
    try:
        config = GnnConfig(**{"picker_moves_first": False, **payload["config"]})
    except TypeError as error:
        raise ValueError(f"{path}: field 'config' is invalid: {error}") from None
    model = GnnDynamics(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{path}: field 'state_dict' does not match config {config}: {error}") from None
    return model.to(device).eval()
