"""``medor-train-dynamics``: train the GNN dynamics on ``medor-collect`` data (planning-mesh motion).

A sample is one model step of one recorded action: the planning-mesh positions every 0.05 s
(``Trajectory.action_planning_positions``), the ``history`` positions before step t (padded with
the first, resting frame), the picked planning vertex and the picker position (NaN once
released). The loss is the MSE of the normalised one-step acceleration over the free nodes. Input
noise follows GNS (Sanchez-Gonzalez et al. 2020, ``random_walk_noise``): a random walk on the
history's velocities whose last step has a std of ``noise_std`` metres per model step, added to the
free nodes' positions, with the target position moved by the last position noise, so the model
learns to undo the velocity error and not the position's. The acceleration target is the model's
own ``acceleration_of`` (the inverse of the integrator it rolls out with) and the inputs its own
``features``. With ``rollout_steps``, a multi-step loss is added (``rollout_loss``): windows of
recorded motion rolled forward on the model's own predictions, every step's error scored (the
gradient clipped to ``max_grad_norm``). With ``ema_decay``, validation, model selection and
``model.pt`` use an exponential moving average of the weights (``torch.optim.swa_utils``). A
sub-batch holds samples of one trajectory (one mesh, so one disjoint graph); a batch is
``trajectories_per_batch`` such sub-batches (their losses averaged), each turned about the vertical
by a random angle (``yaw_augmentation``); the network's forward runs in bfloat16 autocast where the
CPU multiplies bfloat16 natively (``native_bfloat16``: there its matrix products are 4-5x faster;
elsewhere bfloat16 is emulated and a batch took 8x as long as in float32, measured on an AVX2-only
AMD EPYC). Adam (paper: lr 1e-4, batch 16), ReduceLROnPlateau on the validation error (VCD: factor
0.8, patience 3).

Data: one or several ``medor-collect`` directories, any categories (the paper trains one model for
all). Held out: the first ``validation_fraction`` of each category's trajectories in each directory
(``split_records``, the split ``medor-calibrate-xpbd`` uses), so the GNN and the calibrated XPBD are
scored on the same recordings. Validation (every epoch): roll each held-out action forward with the
rollout engine from its first frame and report the mean vertex error of the final frame against the
simulator, per category and over all held-out actions, beside "no motion" and (once, before the first
epoch) the shipped calibrated XPBD. The normalisation statistics are fitted on the training set
before the first epoch and saved in the checkpoint. ``checkpoint.pt`` (weights, optimiser, epoch,
losses, the XPBD baseline) is written atomically after every epoch; a restart resumes from it.
With ``torchrun --nproc_per_node N`` each process trains on every N-th batch, data parallel as DDP
does it (torch.distributed, gloo: parameters broadcast from rank 0, gradients all-reduced and
averaged every step); rank 0 writes.
Outputs in ``--out``: checkpoint.pt (the last epoch), model.pt (weights only, the epoch of the lowest
validation error so far: model selection on the held-out split), metrics.json, loss.png.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from medor_core.dataset import read_dataset
from medor_core.types import ClothMesh
from medor_dynamics.gnn import CONFIGS, GnnDynamics, save_checkpoint
from medor_dynamics.graph import mesh_graph
from medor_dynamics.rollout import RolloutConfig, rollout


def native_bfloat16() -> bool:
    """Whether this CPU has bfloat16 matrix instructions (AVX512-BF16 or AMX), so that autocast to
    bfloat16 speeds training up instead of emulating it."""
    checks = (getattr(torch.cpu, "_is_avx512_bf16_supported", None),  # private but long-standing; absent: False
              getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(check is not None and check() for check in checks)


@dataclass(frozen=True)
class TrainConfig:
    model: str = "full"
    epochs: int = 120
    batch_size: int = 16
    learning_rate: float = 1e-4
    noise_std: float = 1e-3  # m per model step: std of the random walk's last velocity noise (GNS)
    validation_fraction: float = 0.1
    seed: int = 0
    max_normalizer_batches: int = 200
    batches_per_epoch: int = 0  # 0: as many batches as a pass over every training sample takes
    # the network's forward in bfloat16 autocast (features, loss and weights stay float32): 1.5x
    # faster per batch on a 2-core CPU with AMX, the same losses over the first 60 batches; 8x slower
    # on an AVX2-only one (both measured), so the default follows the CPU
    autocast_bf16: bool = field(default_factory=native_bfloat16)
    # a batch's samples come from this many trajectories (a graph each, the losses averaged): batches of
    # one trajectory share one pull direction, and the network chased their mean (a rollout from rest
    # drifted 10 cm the same way whatever the pick; measured)
    trajectories_per_batch: int = 4
    # each sub-batch turned about the vertical by a random angle: cloth on a table behaves the same in
    # every direction, the world-frame features do not know it
    yaw_augmentation: bool = True
    # the multi-step loss (``rollout_loss``) added to the one-step loss with ``rollout_weight``:
    # ``rollout_windows`` windows of ``rollout_steps`` model steps per batch, spread over the batch's
    # trajectories (0 steps: the one-step loss alone, the GNS recipe)
    rollout_steps: int = 0
    rollout_weight: float = 1.0
    rollout_windows: int = 4
    max_grad_norm: float = 0.0  # clip the gradient's norm to this (0: no clipping)
    # validate and ship an exponential moving average of the weights with this decay per batch (0:
    # the weights themselves): the held-out rollout error of the raw weights swung between 52 and 95
    # mm from one epoch to the next while the one-step loss fell steadily (measured, docs/dynamics.md)
    ema_decay: float = 0.0


@dataclass(frozen=True, eq=False)
class ActionRecord:
    """One recorded action of a trajectory: positions (S, M, 3), picker (S, 3), picked vertex."""

    positions: np.ndarray
    picker: np.ndarray
    picked: int


@dataclass(frozen=True, eq=False)
class MeshRecord:
    """A trajectory's planning mesh and its actions."""

    faces: np.ndarray
    rest: np.ndarray
    actions: list[ActionRecord]
    category: str = ""


def records_of(trajectories) -> list[MeshRecord]:
    """The planning-mesh records of medor-collect trajectories (``medor_core.dataset.Trajectory``)."""
    records = []
    for t in trajectories:
        actions = [ActionRecord(t.action_planning_positions[a].astype(np.float32), t.action_picker[a],
                                int(t.picked_planning_vertex[a])) for a in range(len(t.picks))]
        records.append(MeshRecord(t.planning_faces, t.planning_rest.astype(np.float64), actions, t.category))
    return records


def as_directories(data) -> list[str]:
    """One ``medor-collect`` directory or a list of them, as a list of strings."""
    return [str(data)] if isinstance(data, (str, Path)) else [str(d) for d in data]


def load_records(directories) -> list[MeshRecord]:
    """Records of one ``medor-collect`` directory or of a list of them, in that order."""
    records = []
    for directory in as_directories(directories):
        found = records_of(read_dataset(directory))
        if not found:
            raise ValueError(f"{directory}: no trajectories")
        records += found
    return records


def split_group(records: list[MeshRecord], validation_fraction: float) -> tuple[list[MeshRecord], list[MeshRecord]]:
    """(validation, training) of one group: the first ``validation_fraction`` of the trajectories
    are held out (at least one; with a single trajectory it serves as both)."""
    split = max(1, int(round(len(records) * validation_fraction))) if len(records) > 1 else 0
    return records[:split] or records, records[split:] or records


def split_records(records: list[MeshRecord], validation_fraction: float) -> tuple[list[MeshRecord], list[MeshRecord]]:
    """(validation, training): ``split_group`` of each category, in the order the records came (so a
    list of several directories is split directory by directory, as ``load_records`` concatenates
    them: a directory's category group is a contiguous run of records)."""
    validation, training = [], []
    for _, group in itertools.groupby(records, key=lambda record: record.category):
        held, kept = split_group(list(group), validation_fraction)
        validation += held
        training += kept
    return validation, training


def sample_windows(record: MeshRecord, history: int, steps: int, size: int, rng: np.random.Generator):
    """``size`` windows of ``steps`` model steps of ``record``'s recorded actions: (B, H + 1, M, 3)
    history before the window (padded with the first, resting frame), (B, steps, M, 3) positions of
    its steps, (B,) picked, (B, steps, 3) picker at each step (NaN: released)."""
    histories, targets, picked, picker = [], [], [], []
    for _ in range(size):
        action = record.actions[rng.integers(len(record.actions))]
        t = int(rng.integers(0, len(action.positions) - steps))  # predict t + 1, ..., t + steps from ..., t
        histories.append(action.positions[np.clip(np.arange(t - history, t + 1), 0, None)])
        targets.append(action.positions[t + 1:t + 1 + steps])
        picked.append(action.picked)
        picker.append(action.picker[t + 1:t + 1 + steps])
    return (torch.from_numpy(np.stack(histories)), torch.from_numpy(np.stack(targets)),
            torch.tensor(picked), torch.from_numpy(np.stack(picker)))


def sample_batch(record: MeshRecord, history: int, size: int, rng: np.random.Generator):
    """(B, H + 1, M, 3) history, (B, M, 3) next positions, (B,) picked, (B, 3) picker (NaN: released):
    one-step ``sample_windows``."""
    history, targets, picked, picker = sample_windows(record, history, 1, size, rng)
    return history, targets[:, 0], picked, picker[:, 0]


def rotate_about_vertical(batch, angle: float):
    """A ``sample_batch`` or ``sample_windows`` batch turned by ``angle`` radians about the z axis
    (NaN picker stays NaN)."""
    history, target, picked, picker = batch
    c, s = np.cos(angle), np.sin(angle)
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=history.dtype)
    return history @ rotation.T, target @ rotation.T, picked, picker @ rotation.T.to(picker.dtype)


def random_walk_noise(shape: tuple, noise_std: float, generator: torch.Generator) -> torch.Tensor:
    """GNS input noise for a (B, H + 1, N, 3) position history: the H velocities (metres per model
    step) get a random walk whose last step has std ``noise_std`` (each step ``noise_std / sqrt(H)``),
    and the positions the running sum of it (the oldest position unchanged)."""
    b, steps, n, _ = shape
    velocities = torch.randn((b, steps - 1, n, 3), generator=generator) * (noise_std / max(1, steps - 1) ** 0.5)
    velocity_noise = torch.cumsum(velocities, dim=1)
    return torch.cat([torch.zeros(b, 1, n, 3), torch.cumsum(velocity_noise, dim=1)], dim=1)


def free_nodes(k: int, n: int, picked: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
    """(K, N) bool: the nodes the model predicts (all but the vertex a picker still holds)."""
    free = torch.ones(k, n, dtype=torch.bool)
    free[torch.arange(k)[holding], picked[holding]] = False
    return free


def batch_loss(model: GnnDynamics, record: MeshRecord, graph, batch, noise_std: float, generator,
               autocast_bf16: bool = False) -> torch.Tensor:
    history, target, picked, picker = batch
    k, _, n, _ = history.shape
    holding = torch.isfinite(picker[:, 0])
    free = free_nodes(k, n, picked, holding)
    noise = random_walk_noise(history.shape, noise_std, generator) * free[:, None, :, None]
    noisy = history + noise
    inputs = sample_inputs(model, record, graph, noisy, target, picked, holding)
    # GNS: the target moves with the last position noise, so only the velocity noise is corrected
    expected = model.output_normalizer(model.acceleration_of(noisy, target + noise[:, -1]))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
        predicted = model(inputs).reshape(k, n, 3).float()
    return ((predicted - expected) ** 2)[free].mean()


def rollout_loss(model: GnnDynamics, record: MeshRecord, graph, windows, autocast_bf16: bool = False) -> torch.Tensor:
    """Multi-step loss of ``sample_windows`` windows: the model rolls each window forward on its own
    predictions (the picker's recorded path given, as in a planning rollout) and every step's
    position error over the free nodes is scored, back-propagated through the whole window. The
    one-step loss never sees the model's own errors, and a small bias in it compounded into a
    10-15 cm drift over a 16-step rollout (measured, ``docs/dynamics.md``). The error of step j is
    divided by dt^2 sigma j (j + 1) / 2 (sigma: the output normaliser's std), the position error a
    constant acceleration error of one normalised unit makes after j steps, so every step weighs
    like the one-step loss's units and step 1 equals it."""
    history, targets, picked, picker = windows
    k, steps, n, _ = targets.shape
    constants = model.prepare(graph, record.faces, record.rest, k, torch.device("cpu"), torch.float32)
    total = history.new_zeros(())
    for j in range(steps):
        holding = torch.isfinite(picker[:, j, 0])
        picker_now = torch.nan_to_num(picker[:, j])
        seen = model.seen_history(history, picked, picker_now, holding)
        inputs = model.features(seen, picked, constants, holding)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
            normalized = model(inputs).reshape(k, n, 3).float()
        new = model.integrate(history, model.output_normalizer.inverse(normalized))
        free = free_nodes(k, n, picked, holding)
        new = torch.where(free[..., None], new, picker_now[:, None, :])  # the picker carries its vertex
        scale = model.dt ** 2 * model.output_normalizer.std * ((j + 1) * (j + 2) / 2)
        total = total + (((new - targets[:, j]) / scale) ** 2)[free].mean()
        history = torch.cat([history[:, 1:], new[:, None]], dim=1)
    return total / steps


def sample_inputs(model: GnnDynamics, record: MeshRecord, graph, history: torch.Tensor, target: torch.Tensor,
                  picked: torch.Tensor, holding: torch.Tensor):
    """The network's raw inputs (``GraphInputs``) for a (B, H + 1, M, 3) history of ``record``: the
    history as the network sees it (``seen_history``: a holding picker's vertex already at its (B, M,
    3) ``target`` position) through the model's ``features``."""
    k = history.shape[0]
    constants = model.prepare(graph, record.faces, record.rest, k, torch.device("cpu"), torch.float32)
    seen = model.seen_history(history, picked, target[torch.arange(k), picked], holding)
    return model.features(seen, picked, constants, holding)


def fit_normalizers(model: GnnDynamics, records, graphs, config: TrainConfig, rng) -> None:
    nodes, edges, outputs = [], [], []
    for _ in range(min(config.max_normalizer_batches, 20 * len(records))):
        r = int(rng.integers(len(records)))
        history, target, picked, picker = sample_batch(records[r], model.history_length, config.batch_size, rng)
        holding = torch.isfinite(picker[:, 0])
        inputs = sample_inputs(model, records[r], graphs[r], history, target, picked, holding)
        nodes.append(inputs.nodes)
        edges.append(inputs.edges)
        free = free_nodes(len(history), history.shape[2], picked, holding)
        outputs.append(model.acceleration_of(history, target)[free])
    model.node_normalizer.fit(torch.cat(nodes))
    model.edge_normalizer.fit(torch.cat(edges))
    model.output_normalizer.fit(torch.cat(outputs))


def validation_error(model: GnnDynamics, records: list[MeshRecord]) -> tuple[float, float]:
    """Mean vertex error (m) of the final frame of each held-out action: model, and "no motion".
    ``model`` is any rollout-engine model (GNN or XPBD)."""
    errors, still = action_errors(model, records)
    return float(np.mean(errors)), float(np.mean(still))


def validation_by_category(model, records: list[MeshRecord]) -> dict[str, dict]:
    """``validation_error`` per category: {category: {"error_m", "no_motion_m", "actions"}}.
    ``model`` is a rollout-engine model or a ``predictor.CategoryModels`` (each category its own)."""
    by_category: dict[str, list[MeshRecord]] = {}
    for record in records:
        by_category.setdefault(record.category, []).append(record)
    table = {}
    for category, group in by_category.items():
        chosen = model.for_category(category) if hasattr(model, "for_category") else model
        errors, still = action_errors(chosen, group)
        table[category] = {"error_m": float(np.mean(errors)), "no_motion_m": float(np.mean(still)),
                           "actions": len(errors)}
    return table


def action_errors(model, records: list[MeshRecord]) -> tuple[list[float], list[float]]:
    """Final mean vertex error (m) of each action of ``records``: the model's, and "no motion"."""
    errors, still = [], []
    training = getattr(model, "training", False)
    if training:
        model.eval()
    for record in records:
        for action in record.actions:
            start, final = action.positions[0], action.positions[-1]
            mesh = ClothMesh(positions=start, faces=record.faces, rest_positions=record.rest)
            pull = int(np.flatnonzero(np.isfinite(action.picker[:, 0]))[-1])
            predicted = rollout(model, mesh, start[[action.picked]], action.picker[pull][None],
                                np.array([action.picked]),
                                RolloutConfig(pull_steps=pull, settle_steps=len(action.positions) - 1 - pull))[0]
            errors.append(float(np.linalg.norm(predicted - final, axis=1).mean()))
            still.append(float(np.linalg.norm(start - final, axis=1).mean()))
    if training:
        model.train()
    return errors, still


def plot_losses(path: Path, history: list[dict], xpbd_error_m: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5))
    left.semilogy(epochs, [h["train_loss"] for h in history], "o-")
    left.set(xlabel="epoch", ylabel="one-step loss (normalised)", title="training")
    right.plot(epochs, [1000 * h["val_error_m"] for h in history], "o-", label="GNN")
    right.plot(epochs, [1000 * h["no_motion_error_m"] for h in history], "--", label="no motion")
    if xpbd_error_m is not None:
        right.axhline(1000 * xpbd_error_m, color="tab:green", linestyle=":", label="calibrated XPBD")
    right.set(xlabel="epoch", ylabel="final vertex error (mm)", title="validation rollouts")
    right.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def xpbd_baseline(validation: list[MeshRecord]) -> dict[str, dict]:
    """The shipped calibrated XPBD (``predictor.XPBD_CALIBRATION``, each category its fitted or
    default parameters) on the held-out records, per category."""
    from medor_dynamics.predictor import XPBD_CALIBRATION, make_model

    return validation_by_category(make_model("xpbd", xpbd_params_file=XPBD_CALIBRATION), validation)


def overall(table: dict[str, dict], key: str = "error_m") -> float:
    """Mean of ``key`` over every held-out action of a ``validation_by_category`` table."""
    return float(sum(v[key] * v["actions"] for v in table.values()) / sum(v["actions"] for v in table.values()))


def train(data, out: str | Path, config: TrainConfig, progress: bool = True, xpbd: bool = True) -> list[dict]:
    """Train (or resume) into ``out`` on one ``medor-collect`` directory or a list of them; returns
    the per-epoch metrics. ``xpbd``: score the shipped calibrated XPBD on the held-out split once (the
    baseline in metrics.json and loss.png)."""
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if distributed:
        torch.distributed.init_process_group("gloo")
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    validation, training = split_records(load_records(data), config.validation_fraction)
    shortest = min(len(a.positions) for r in training for a in r.actions)
    if config.rollout_steps >= shortest:
        raise ValueError(f"rollout_steps: {config.rollout_steps} model steps do not fit in the recorded actions "
                         f"of {as_directories(data)} ({shortest - 1} steps)")
    torch.manual_seed(config.seed)
    model = GnnDynamics(CONFIGS[config.model])
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(optimizer, factor=0.8, patience=3)
    graphs = [mesh_graph(r.faces, r.rest) for r in training]
    metrics: list[dict] = []
    checkpoint_path = out / "checkpoint.pt"
    state = torch.load(checkpoint_path, weights_only=True) if checkpoint_path.exists() else None
    if state is not None:
        model.load_state_dict(state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        metrics = json.loads(state["history"])
        baselines = json.loads(state.get("baselines", "{}"))
    else:
        fit_normalizers(model, training, graphs, config, np.random.default_rng(config.seed))
        baselines = {}
    # the averaged weights start as a copy of the model (also when a run without them is resumed)
    averaged = (torch.optim.swa_utils.AveragedModel(
        model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
        if config.ema_decay > 0 else None)
    if averaged is not None and state is not None and "averaged" in state:
        averaged.load_state_dict(state["averaged"])
    evaluated = averaged.module if averaged is not None else model
    if xpbd and "xpbd" not in baselines and rank == 0:
        baselines["xpbd"] = xpbd_baseline(validation)
        if progress:
            print("calibrated XPBD on the held-out split: " + ", ".join(
                f"{c} {1000 * v['error_m']:.1f} mm (no motion {1000 * v['no_motion_m']:.1f}, {v['actions']} actions)"
                for c, v in baselines["xpbd"].items()), flush=True)
    if distributed:  # data parallel as DDP does it: same start, gradients averaged every step
        for tensor in model.state_dict().values():
            torch.distributed.broadcast(tensor, 0)
    batches_per_epoch = config.batches_per_epoch or max(1, sum(len(r.actions) for r in training) * 16
                                                        // config.batch_size)
    batches_per_epoch = world * -(-batches_per_epoch // world)  # every rank takes as many steps
    for epoch in range(len(metrics), config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        generator = torch.Generator().manual_seed(config.seed * 1000 + epoch)
        losses, rollout_losses = [], []
        bar = tqdm(range(batches_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress or rank)
        parts = max(1, min(config.trajectories_per_batch, config.batch_size))
        for b in bar:
            sub_batches = []
            for part in range(parts):
                r = int(rng.integers(len(training)))
                size = config.batch_size // parts + (part < config.batch_size % parts)
                batch = sample_batch(training[r], model.history_length, size, rng)
                count = config.rollout_windows // parts + (part < config.rollout_windows % parts)
                windows = (sample_windows(training[r], model.history_length, config.rollout_steps, count, rng)
                           if config.rollout_steps and count else None)
                if config.yaw_augmentation:
                    angle = float(rng.uniform(0, 2 * np.pi))
                    batch = rotate_about_vertical(batch, angle)
                    windows = rotate_about_vertical(windows, angle) if windows is not None else None
                sub_batches.append((r, batch, windows))
            if b % world != rank:
                continue
            one_step = sum(batch_loss(model, training[r], graphs[r], batch, config.noise_std, generator,
                                      config.autocast_bf16) for r, batch, _ in sub_batches) / len(sub_batches)
            multi = [rollout_loss(model, training[r], graphs[r], windows, config.autocast_bf16)
                     for r, _, windows in sub_batches if windows is not None]
            multi_step = sum(multi) / len(multi) if multi else None
            loss = one_step + config.rollout_weight * multi_step if multi else one_step
            optimizer.zero_grad()
            loss.backward()
            if config.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            if distributed:
                for parameter in model.parameters():
                    if parameter.grad is not None:
                        torch.distributed.all_reduce(parameter.grad)
                        parameter.grad /= world
            optimizer.step()
            if averaged is not None:
                averaged.update_parameters(model)
            losses.append(loss.item())
            if multi:
                rollout_losses.append(multi_step.item())
            bar.set_postfix(loss=f"{np.mean(losses):.4f}")
        by_category = validation_by_category(evaluated, validation)
        val_error, still = overall(by_category), overall(by_category, "no_motion_m")
        scheduler.step(val_error)
        metrics.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                        "train_rollout_loss": float(np.mean(rollout_losses)) if rollout_losses else None,
                        "val_error_m": val_error,
                        "no_motion_error_m": still,
                        "val_error_by_category_m": {c: v["error_m"] for c, v in by_category.items()},
                        "lr": optimizer.param_groups[0]["lr"], "time": time.time()})
        if rank == 0:
            extra = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                     "history": json.dumps(metrics), "baselines": json.dumps(baselines)}
            if averaged is not None:
                extra["averaged"] = averaged.state_dict()
            save_checkpoint(checkpoint_path, model, extra)
            if val_error <= min(m["val_error_m"] for m in metrics):  # model.pt: the best validation epoch
                save_checkpoint(out / "model.pt", evaluated)
            tmp = out / ".metrics.json.tmp"
            tmp.write_text(json.dumps({"config": config.__dict__, "data": as_directories(data),
                                       "baselines": baselines, "epochs": metrics}, indent=1))
            os.replace(tmp, out / "metrics.json")
            plot_losses(out / "loss.png", metrics, overall(baselines["xpbd"]) if "xpbd" in baselines else None)
            if progress:
                print(f"epoch {epoch + 1}: train loss {metrics[-1]['train_loss']:.4f}, validation final-vertex "
                      f"error {1000 * val_error:.1f} mm (no motion {1000 * still:.1f} mm; "
                      + ", ".join(f"{c} {1000 * v['error_m']:.1f}" for c, v in by_category.items()) + ")",
                      flush=True)
    if distributed:
        torch.distributed.destroy_process_group()
    return metrics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Train the GNN dynamics (medor-train-dynamics).")
    parser.add_argument("--data", required=True, nargs="+", help="one or several medor-collect directories")
    parser.add_argument("--out", required=True, help="run directory (resumed if it has a checkpoint)")
    defaults = TrainConfig()
    parser.add_argument("--model", default=defaults.model, choices=sorted(CONFIGS))
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--noise-std", type=float, default=defaults.noise_std,
                        help="m per model step: std of the random-walk noise on the last input velocity (GNS)")
    parser.add_argument("--batches-per-epoch", type=int, default=defaults.batches_per_epoch,
                        help="batches between validations (0: one pass over the training samples)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    precision = parser.add_mutually_exclusive_group()
    precision.add_argument("--float32", action="store_true", help="no bfloat16 autocast of the network's forward "
                           "(default: autocast only where the CPU has bfloat16 instructions)")
    precision.add_argument("--bfloat16", action="store_true", help="bfloat16 autocast even where it is emulated")
    parser.add_argument("--trajectories-per-batch", type=int, default=defaults.trajectories_per_batch)
    parser.add_argument("--no-yaw-augmentation", action="store_true")
    parser.add_argument("--rollout-steps", type=int, default=defaults.rollout_steps,
                        help="model steps of the multi-step loss's windows (0: the one-step loss alone)")
    parser.add_argument("--rollout-weight", type=float, default=defaults.rollout_weight)
    parser.add_argument("--rollout-windows", type=int, default=defaults.rollout_windows,
                        help="multi-step windows per batch")
    parser.add_argument("--max-grad-norm", type=float, default=defaults.max_grad_norm,
                        help="clip the gradient norm (0: off)")
    parser.add_argument("--ema-decay", type=float, default=defaults.ema_decay,
                        help="validate and ship a moving average of the weights with this decay per batch (0: off)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    autocast_bf16 = True if args.bfloat16 else False if args.float32 else defaults.autocast_bf16
    config = TrainConfig(model=args.model, epochs=args.epochs, batch_size=args.batch_size,
                         learning_rate=args.learning_rate, noise_std=args.noise_std, seed=args.seed,
                         batches_per_epoch=args.batches_per_epoch, autocast_bf16=autocast_bf16,
                         trajectories_per_batch=args.trajectories_per_batch,
                         yaw_augmentation=not args.no_yaw_augmentation, rollout_steps=args.rollout_steps,
                         rollout_weight=args.rollout_weight, rollout_windows=args.rollout_windows,
                         max_grad_norm=args.max_grad_norm, ema_decay=args.ema_decay)
    train(args.data, args.out, config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
