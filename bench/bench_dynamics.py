"""Benchmark: batched rollouts and one planning decision, GNN and XPBD, CPU (and CUDA if present).

For K candidates on a planning mesh of a Trousers garment (about 280 vertices): wall seconds of the
rollouts (10 pull + 6 settle model steps) per model and dtype, and of one planning decision
(sampling + rollouts + scoring). The GNN is the full (paper) config (``--gnn-config cpu``: the shipped
size) with untrained weights: speed
does not depend on them. With ``--data`` (a medor-collect directory) it also prints the prediction
error against the simulator on the held-out recorded pick-and-places (the training's split, per
category): GNN (``--checkpoint``), XPBD (defaults, and calibrated with ``--xpbd-params-file``) and
"no motion".

``--compile`` runs the GNN through torch.compile (compiled before timing; the compile time is
printed) and ``--chunk-size`` sets the candidates per batch (16 is fastest for the compiled GNN on
a 2-core CPU, whose caches larger batches spill).

Usage: ``.venv/bin/python bench/bench_dynamics.py [--ks 50 500] [--dtypes float32 bfloat16] [--compile]
[--chunk-size 16] [--data DIR ...] [--all-trajectories] [--skip-speed]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from medor_core.camera import PinholeCamera
from medor_core.types import ClothMesh
from medor_dynamics.gnn import CONFIGS, GnnDynamics, load_checkpoint
from medor_dynamics.rollout import RolloutConfig, predict, warm_up
from medor_dynamics.predictor import make_model
from medor_dynamics.xpbd import XpbdModel
from medor_planner.planner import PlannerConfig, plan
from medor_planner.sampler import SamplerConfig
from medor_core.canonical import lying_pose
from medor_planner.planner import rollout_request
from medor_planner.sampler import sample_actions
from medor_sim_bridge.garments import downsample, make_garment


def planning_mesh(category: str, seed: int) -> ClothMesh:
    """The garment's planning mesh laid front up (two layers, some collision edges)."""
    garment = make_garment(category, seed)
    planning = downsample(garment)
    return ClothMesh(positions=lying_pose(planning.rest_positions), faces=planning.faces,
                     rest_positions=planning.rest_positions, visibility=None, category=category)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[50, 500])
    parser.add_argument("--models", nargs="+", default=["xpbd", "gnn"])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--gnn-config", default="full", choices=sorted(CONFIGS), help="GNN size for the speed table")
    parser.add_argument("--compile", action="store_true", help="GNN through torch.compile")
    parser.add_argument("--chunk-size", type=int, default=RolloutConfig.chunk_size, help="candidates per batch")
    parser.add_argument("--data", nargs="+", help="medor-collect directories for the prediction-error comparison")
    parser.add_argument("--checkpoint", help="GNN model.pt for the prediction-error comparison")
    parser.add_argument("--all-trajectories", action="store_true",
                        help="score every trajectory of --data (a test set never trained or tuned on, e.g. the "
                             "perception evaluation data of seed 1), not the training's held-out split")
    parser.add_argument("--skip-speed", action="store_true", help="only the prediction-error comparison")
    parser.add_argument("--xpbd-params-file", default="",
                        help="medor-calibrate-xpbd output: time XPBD with its Trousers parameters (their held-out "
                             "errors are in the file)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    mesh = planning_mesh("Trousers", 0)
    calibrated = make_model("xpbd", xpbd_params_file=args.xpbd_params_file) if args.xpbd_params_file else None
    xpbd = calibrated.for_category("Trousers") if calibrated is not None else XpbdModel()
    camera = PinholeCamera.top_down()
    print(f"planning mesh: {mesh.num_vertices} vertices, {mesh.num_faces} faces; torch threads {args.threads}; "
          f"XPBD {'calibrated (Trousers)' if calibrated is not None else 'defaults'}; "
          f"GNN config {args.gnn_config}{', compiled' if args.compile else ''}; chunk size {args.chunk_size}")
    print("| model | device | dtype | K | rollouts s | decision s |\n|---|---|---|---|---|---|")
    for device in [] if args.skip_speed else args.devices:
        for name in args.models:
            model = xpbd if name == "xpbd" else GnnDynamics(CONFIGS[args.gnn_config]).eval().to(device)
            if name == "gnn" and args.compile:
                model.enable_compile()
            for dtype in args.dtypes:
                if name == "xpbd" and dtype == "bfloat16":
                    continue  # position-based constraints need float32 precision
                config = RolloutConfig(device=device, dtype=dtype, chunk_size=args.chunk_size)
                if name == "gnn" and args.compile:
                    begin = time.perf_counter()
                    warm_up(model, config)
                    print(f"(compiled the GNN for {dtype} in {time.perf_counter() - begin:.1f} s)", flush=True)
                for k in args.ks:
                    sampler = SamplerConfig(num_candidates=k)
                    request = rollout_request(mesh, sample_actions(mesh, camera, np.random.default_rng(0), sampler))
                    rollouts = predict(model, request, config).compute_time_s
                    begin = time.perf_counter()
                    plan(mesh, camera, lambda r: predict(model, r, config), np.random.default_rng(0),
                         PlannerConfig(sampler=sampler))
                    decision = time.perf_counter() - begin
                    print(f"| {name} | {device} | {dtype} | {k} + no-op | {rollouts:.2f} | {decision:.2f} |", flush=True)
    if args.data:
        from medor_dynamics.train import TrainConfig, load_records, split_records, validation_by_category

        records = load_records(args.data)
        if not args.all_trajectories:
            records, _ = split_records(records, TrainConfig.validation_fraction)  # held out in training
        models = {"xpbd (defaults)": XpbdModel()}
        if calibrated is not None:
            models["xpbd (calibrated)"] = calibrated
        if args.checkpoint:
            models["gnn"] = load_checkpoint(args.checkpoint)
        actions = sum(len(r.actions) for r in records)
        split = "every trajectory (test set)" if args.all_trajectories else "the training's held-out split"
        print(f"\npick-and-places of {split}: {actions} of {len(records)} trajectories")
        print("| model | category | final mean vertex error (mm) | no motion (mm) | actions |\n|---|---|---|---|---|")
        for name, model in models.items():
            for category, row in validation_by_category(model, records).items():
                print(f"| {name} | {category} | {1000 * row['error_m']:.1f} | {1000 * row['no_motion_m']:.1f} | "
                      f"{row['actions']} |", flush=True)


if __name__ == "__main__":
    main()
