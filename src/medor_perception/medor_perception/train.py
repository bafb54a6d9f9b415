"""``medor-train-perception``: train the reconstruction model on ``medor-collect`` data (paper B.1.2).

Two stages, as the paper trains it:

1. the canonicalization network alone (its per-pixel features included): cross-entropy of the
   per-pixel canonical coordinate over its bins, on cloth pixels, against the nearer of the frame's
   two labellings (``canonical_symmetry``: the front and back of these garments are cut from one
   pattern, so a garment face up looks like one face down turned by 180 degrees, and a depth image
   cannot tell which; without it the network learns the average of the two); validation: the mean
   canonical-coordinate error (L2 in the unit box, against the nearer labelling) on cloth pixels,
   beside predicting the training set's mean coordinate everywhere;
2. canonicalization frozen (its predicted coordinates place the features, as at inference): the
   point MLP, the 3D UNet and the two implicit decoders, mean squared error of the winding-number
   field at the queries plus that of the normalised flow, the queries taken in the labelling the
   canonicalization chose for the frame; validation: WNF error, the fraction of queries on the
   right side of 0.5, and the flow error in millimetres.

Adam (the paper: lr 1e-4; ``make perception-model`` uses 1e-3, see the Makefile). One category per run (the model is category-specific); the first
``validation_fraction`` of its trajectories (whole garments) are held out. ``checkpoint.pt``
(stage, epoch, weights, optimiser, metrics) is written atomically after every epoch and a restart
resumes from it; ``model.pt`` holds the weights with the config and the normalisers (category,
canonical box, input size, height scale), the best validation epoch of the latest stage, loaded
with ``weights_only=True``. ``metrics.json`` and ``loss.png`` are rewritten every epoch. With
``torchrun --nproc_per_node N -m medor_perception.train ...`` each process trains on every N-th
batch, gradients averaged every step (gloo), as medor-train-dynamics does it; rank 0 writes.
``--init-from MODEL_PT`` starts a new run from a trained model's weights instead of random ones
(fine-tuning on data of changed physics); its config, category and canonical box must be this run's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from medor_core.dataset import Trajectory, read_dataset
from medor_perception.frames import FrameConfig, PerceptionFrames, garment_box
from medor_perception.model import (
    CONFIGS,
    PerceptionModel,
    coordinate_error,
    coordinate_loss,
    expected_coordinates,
    flip_canonical,
    flipped_samples,
    load_checkpoint,
    save_checkpoint,
)
from medor_perception.preprocess import HEIGHT_SCALE_M

STAGES = ("canonicalization", "completion")


@dataclass(frozen=True)
class TrainConfig:
    model: str = "cpu"
    category: str = ""  # "" = the dataset's only category
    stage1_epochs: int = 20
    stage2_epochs: int = 30
    batch_size: int = 8
    learning_rate: float = 1e-4  # paper
    flow_weight: float = 1.0
    # score each frame against the nearer of its two canonical labellings (model.flip_canonical): the
    # procedural garments' front and back are one pattern, so face up and face down look the same
    canonical_symmetry: bool = True
    validation_fraction: float = 0.1
    seed: int = 0
    workers: int = 1  # frame-making processes beside the training one
    # a model.pt whose weights start the run (fine-tuning, e.g. on data of changed physics) instead of
    # the random initialisation; "" = from scratch. Its config and normalisers must match this run's.
    init_from: str = ""


def load_trajectories(directory: str | Path, category: str) -> tuple[str, list[Trajectory]]:
    trajectories = read_dataset(directory)
    categories = sorted({t.category for t in trajectories})
    if not category:
        if len(categories) != 1:
            raise ValueError(f"{directory}: holds {categories}; choose one with --category")
        category = categories[0]
    chosen = [t for t in trajectories if t.category == category]
    if not chosen:
        raise ValueError(f"{directory}: no {category} trajectories (it holds {categories})")
    return category, chosen


def split(trajectories: list[Trajectory], fraction: float) -> tuple[list[Trajectory], list[Trajectory]]:
    """(validation, training) by whole trajectories (each one garment instance)."""
    count = max(1, int(round(len(trajectories) * fraction))) if len(trajectories) > 1 else 0
    return trajectories[:count] or trajectories, trajectories[count:] or trajectories


def mean_coordinate(frames: PerceptionFrames, samples: int = 64) -> torch.Tensor:
    """(3,) the mean canonical coordinate of cloth pixels over some training frames (the baseline)."""
    total, count = torch.zeros(3), 0
    for i in np.linspace(0, len(frames) - 1, min(samples, len(frames))).astype(int):
        item = frames[int(i)]
        total += item["canonical"][:, item["mask"]].sum(dim=1)
        count += int(item["mask"].sum())
    return total / max(count, 1)


def flipped_queries(queries: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
    """(B, Q, 3) canonical queries, turned (``flip_canonical``) in the samples where ``flip`` (B,) is set."""
    return torch.where(flip[:, None, None], flip_canonical(queries, dim=-1), queries)


def completion(model: PerceptionModel, batch: dict, symmetric: bool):
    """Predicted coordinates (B, 3, S, S), WNF (B, Q) and flow (B, Qf, 3) at the batch's queries, the
    queries taken in the labelling the (frozen) canonicalization chose for each sample."""
    with torch.no_grad():
        output = model.canonicalize(batch["image"])
        canonical = expected_coordinates(output.logits)
        flip = (flipped_samples(canonical, batch["canonical"], batch["mask"]) if symmetric
                else torch.zeros(len(canonical), dtype=torch.bool))
    volume = model.volume(output.features, canonical, batch["observed"], batch["mask"])
    wnf = model.winding_number(volume, flipped_queries(batch["wnf_queries"], flip))
    flow = model.flow(volume, flipped_queries(batch["flow_queries"], flip))
    return canonical, wnf, flow


def stage_losses(model: PerceptionModel, batch: dict, stage: str, config: TrainConfig) -> dict[str, torch.Tensor]:
    if stage == "canonicalization":
        output = model.canonicalize(batch["image"])
        return {"loss": coordinate_loss(output.logits, batch["canonical"], batch["mask"], config.canonical_symmetry)}
    _, wnf, flow = completion(model, batch, config.canonical_symmetry)
    wnf_loss = ((wnf - batch["wnf"]) ** 2).mean()
    flow_loss = ((flow - batch["flow"]) ** 2).mean()
    return {"loss": wnf_loss + config.flow_weight * flow_loss, "wnf_loss": wnf_loss, "flow_loss": flow_loss}


@torch.no_grad()
def validate(model: PerceptionModel, loader, stage: str, baseline: torch.Tensor, symmetric: bool) -> dict[str, float]:
    model.eval()
    sums: dict[str, float] = {}
    batches = 0
    for batch in loader:
        if stage == "completion":
            predicted, wnf, flow = completion(model, batch, symmetric)
        else:
            predicted = expected_coordinates(model.canonicalize(batch["image"]).logits)
        constant = baseline.view(1, 3, 1, 1).expand_as(predicted)
        values = {"coordinate_error": coordinate_error(predicted, batch["canonical"], batch["mask"], symmetric).item(),
                  "mean_coordinate_error": coordinate_error(constant, batch["canonical"], batch["mask"],
                                                            symmetric).item()}
        if stage == "completion":
            values["wnf_mse"] = ((wnf - batch["wnf"]) ** 2).mean().item()
            values["wnf_side_accuracy"] = ((wnf > 0.5) == (batch["wnf"] > 0.5)).float().mean().item()
            metres = (flow - batch["flow"]).norm(dim=-1) * batch["half_extent"][:, None]
            values["flow_error_mm"] = 1000 * metres.mean().item()
        for key, value in values.items():
            sums[key] = sums.get(key, 0.0) + value
        batches += 1
    model.train()
    return {key: value / max(batches, 1) for key, value in sums.items()}


def plot(path: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for stage, marker in zip(STAGES, ("o-", "s-")):
        rows = [h for h in history if h["stage"] == stage]
        if not rows:
            continue
        epochs = [h["epoch"] for h in rows]
        axes[0].semilogy(epochs, [h["train_loss"] for h in rows], marker, label=f"{stage} (train)")
        if stage == "canonicalization":
            axes[1].plot(epochs, [h["coordinate_error"] for h in rows], marker, label="network")
            axes[1].plot(epochs, [h["mean_coordinate_error"] for h in rows], "--", label="category mean")
        else:
            axes[2].plot(epochs, [h["flow_error_mm"] for h in rows], marker, label="flow error (mm)")
            axes[2].plot(epochs, [100 * (1 - h["wnf_side_accuracy"]) for h in rows], "s--",
                         label="WNF wrong side (%)")
    axes[0].set(xlabel="epoch", ylabel="loss", title="training loss")
    axes[1].set(xlabel="epoch", ylabel="L2 in the unit box", title="validation: canonical coordinates")
    axes[2].set(xlabel="epoch", title="validation: completion")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def _loader(frames: PerceptionFrames, indices: list[int], batch_size: int, workers: int):
    subset = torch.utils.data.Subset(frames, indices)
    return torch.utils.data.DataLoader(subset, batch_size=batch_size, shuffle=False, num_workers=workers,
                                       drop_last=False, persistent_workers=False)


def train(data: str | Path, out: str | Path, config: TrainConfig, frame_config: FrameConfig = FrameConfig(),
          progress: bool = True) -> list[dict]:
    """Train (or resume) into ``out``; returns the per-epoch metrics of both stages."""
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if distributed:
        torch.distributed.init_process_group("gloo")
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    category, trajectories = load_trajectories(data, config.category)
    validation, training = split(trajectories, config.validation_fraction)
    model_config = CONFIGS[config.model]
    frame_config = replace(frame_config, input_size=model_config.input_size)
    train_frames = PerceptionFrames(training, frame_config, seed=config.seed)
    val_frames = PerceptionFrames(validation, frame_config, seed=config.seed + 1)
    box_low, box_size = garment_box(trajectories[0])
    normalisers = {"category": category, "box_low": box_low.tolist(), "box_size": box_size.tolist(),
                   "height_scale_m": HEIGHT_SCALE_M, "canonical_symmetry": config.canonical_symmetry,
                   "frames": asdict(frame_config)}
    torch.manual_seed(config.seed)
    model = PerceptionModel(model_config)
    history: list[dict] = []
    checkpoint_path = out / "checkpoint.pt"
    stage_index, optimizer_state = 0, None
    if checkpoint_path.exists():
        state = torch.load(checkpoint_path, weights_only=True)
        model.load_state_dict(state["state_dict"])
        history = json.loads(state["history"])
        stage_index = int(state["stage_index"])
        optimizer_state = state["optimizer"]
        baseline = torch.as_tensor(state["baseline"])
    else:
        baseline = mean_coordinate(train_frames)
        if config.init_from:
            warm_start(model, config.init_from, normalisers)
    epochs = (config.stage1_epochs, config.stage2_epochs)
    # resume at the first stage with fewer epochs than asked for (a finished run asked for more goes on)
    stage_index = next((i for i, stage in enumerate(STAGES) if sum(h["stage"] == stage for h in history) < epochs[i]),
                       len(STAGES))
    if stage_index >= len(STAGES):  # a finished run: nothing more to do
        if distributed:
            torch.distributed.destroy_process_group()
        return history
    if distributed:
        for tensor in model.state_dict().values():
            torch.distributed.broadcast(tensor, 0)
    val_loader = _loader(val_frames, list(range(len(val_frames))), config.batch_size, 0)
    for stage_index in range(stage_index, len(STAGES)):
        stage = STAGES[stage_index]
        done = sum(1 for h in history if h["stage"] == stage)
        parameters = model.set_stage(stage_index + 1)  # the rest frozen
        optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
        if optimizer_state is not None and done and history[-1]["stage"] == stage:  # the state of this stage
            optimizer.load_state_dict(optimizer_state)
        optimizer_state = None
        for epoch in range(done, epochs[stage_index]):
            train_frames.set_epoch(stage_index * 10_000 + epoch)
            order = np.random.default_rng([config.seed, stage_index, epoch]).permutation(len(train_frames))
            batches = [order[i:i + config.batch_size] for i in range(0, len(order), config.batch_size)]
            batches = batches[: world * (len(batches) // world)] or batches
            mine = [int(i) for b, batch in enumerate(batches) if b % world == rank for i in batch]
            loader = _loader(train_frames, mine, config.batch_size, config.workers)
            losses: dict[str, list[float]] = {}
            bar = tqdm(loader, desc=f"{stage} {epoch + 1}/{epochs[stage_index]}", disable=not progress or rank)
            begin = time.time()
            for batch in bar:
                terms = stage_losses(model, batch, stage, config)
                optimizer.zero_grad()
                terms["loss"].backward()
                if distributed:
                    for parameter in parameters:
                        if parameter.grad is not None:
                            torch.distributed.all_reduce(parameter.grad)
                            parameter.grad /= world
                optimizer.step()
                for key, value in terms.items():
                    losses.setdefault(key, []).append(value.item())
                bar.set_postfix(loss=f"{np.mean(losses['loss']):.4f}")
            metrics = validate(model, val_loader, stage, baseline, config.canonical_symmetry)
            row = {"stage": stage, "epoch": epoch + 1, **{f"train_{k}": float(np.mean(v)) for k, v in losses.items()},
                   **metrics, "seconds": time.time() - begin}
            history.append(row)
            if rank == 0:
                _write_epoch(out, model, optimizer, history, stage_index, baseline, normalisers, config, stage)
                if progress:
                    shown = ", ".join(f"{k} {v:.4f}" for k, v in metrics.items())
                    print(f"{stage} epoch {epoch + 1}: train loss {row['train_loss']:.4f}; validation {shown}",
                          flush=True)
    if rank == 0:  # the run is complete: the checkpoint says so, resuming does nothing more
        _write_epoch(out, model, optimizer, history, len(STAGES), baseline, normalisers, config, None)
    if distributed:
        torch.distributed.destroy_process_group()
    return history


def warm_start(model: PerceptionModel, path: str | Path, normalisers: dict) -> None:
    """Copy the weights of the ``model.pt`` at ``path`` into ``model``; ValueError naming the file and
    the field when its config, category or canonical box differ from this run's (its canonical
    coordinates would mean something else)."""
    loaded, extra = load_checkpoint(path)
    if loaded.config != model.config:
        raise ValueError(f"{path}: field 'config' is {loaded.config}, this run trains {model.config}")
    try:
        theirs = json.loads(extra["normalisers"])
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: field 'normalisers' is missing or invalid ({error})") from None
    if theirs.get("category") != normalisers["category"]:
        raise ValueError(f"{path}: field 'normalisers' is of category {theirs.get('category')!r}, "
                         f"the data is {normalisers['category']!r}")
    for key in ("box_low", "box_size"):
        if not np.allclose(theirs.get(key, []), normalisers[key], atol=1e-5):
            raise ValueError(f"{path}: field 'normalisers' has {key} {theirs.get(key)}, the data gives "
                             f"{normalisers[key]}")
    model.load_state_dict(loaded.state_dict())


def _score(row: dict) -> float:
    """Lower is better: the coordinate error in stage 1, WNF error plus flow error (in m) in stage 2."""
    if row["stage"] == "canonicalization":
        return row["coordinate_error"]
    return row["wnf_mse"] + row["flow_error_mm"] / 1000


def _write_epoch(out: Path, model, optimizer, history: list[dict], stage_index: int, baseline, normalisers: dict,
                 config: TrainConfig, stage: str | None) -> None:
    save_checkpoint(out / "checkpoint.pt", model, {"optimizer": optimizer.state_dict(), "history": json.dumps(history),
                                                   "stage_index": stage_index, "baseline": baseline})
    if stage is not None:
        rows = [h for h in history if h["stage"] == stage]
        if _score(rows[-1]) <= min(_score(h) for h in rows):  # model.pt: the best epoch of the latest stage
            save_checkpoint(out / "model.pt", model, {"normalisers": json.dumps(normalisers), "stage": stage,
                                                      "epoch": rows[-1]["epoch"]})
    tmp = out / ".metrics.json.tmp"
    tmp.write_text(json.dumps({"config": asdict(config), "normalisers": normalisers, "epochs": history}, indent=1))
    os.replace(tmp, out / "metrics.json")
    plot(out / "loss.png", history)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Train the reconstruction model (medor-train-perception).")
    parser.add_argument("--data", required=True, help="a medor-collect dataset directory")
    parser.add_argument("--out", required=True, help="run directory (resumed if it has a checkpoint)")
    defaults = TrainConfig()
    parser.add_argument("--model", default=defaults.model, choices=sorted(CONFIGS))
    parser.add_argument("--category", default=defaults.category)
    parser.add_argument("--stage1-epochs", type=int, default=defaults.stage1_epochs)
    parser.add_argument("--stage2-epochs", type=int, default=defaults.stage2_epochs)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--workers", type=int, default=defaults.workers, help="frame-making processes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--init-from", default=defaults.init_from,
                        help="a model.pt to start from (fine-tuning) instead of random weights")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = TrainConfig(model=args.model, category=args.category, stage1_epochs=args.stage1_epochs,
                         stage2_epochs=args.stage2_epochs, batch_size=args.batch_size,
                         learning_rate=args.learning_rate, seed=args.seed, workers=args.workers,
                         init_from=args.init_from)
    try:
        train(args.data, args.out, config)
    except ValueError as error:
        print(f"medor-train-perception: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
