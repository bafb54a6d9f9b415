"""How well a dynamics model ranks simulated candidates: the planner's view of prediction quality.

Reads candidate sets simulated from start states (``bench/probe_actions.py --save-outcomes``) and
rolls every candidate forward with a dynamics_node model (``--model xpbd`` with
``--xpbd-params-file``, ``--model gnn --checkpoint``, or ``--model mujoco`` with ``--mujoco
NAME=VALUE`` overrides of the model's ``MujocoParams`` and ``--edge-rest``); per flattening reward
it prints the mean over the states of Spearman's rho between the reward of the prediction and the
simulated NI, and the mean NI of the candidate that reward picks (one greedy step of the Oracle with
this model), beside the best NI among the candidates (a perfect model). Seconds per state set, not
minutes: model selection can use it where a loop evaluation would take an hour.

Usage: .venv/bin/python bench/rank_dynamics.py --outcomes runs/probe-test-shirt-outcomes.npz
--model gnn --checkpoint models/gnn_cpu.pt   (or --model mujoco [--mujoco timestep=0.002])
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from fit_xpbd_ranking import load_outcomes, score_model
from medor_core.cloth_physics import mujoco_overrides
from medor_dynamics.physics_model import EDGE_REST, PhysicsModelConfig
from medor_dynamics.predictor import MODELS, make_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outcomes", required=True, nargs="+", help="probe_actions.py --save-outcomes files")
    parser.add_argument("--model", default="xpbd", choices=MODELS)
    parser.add_argument("--checkpoint", default="", help="GNN checkpoint (--model gnn)")
    parser.add_argument("--xpbd-params-file", default="xpbd_calibrated.yaml",
                        help="as dynamics_node's xpbd_params_file (\"\" for the XPBD defaults)")
    parser.add_argument("--mujoco", nargs="*", default=[], metavar="NAME=VALUE",
                        help="MujocoParams overrides of --model mujoco (e.g. timestep=0.004 iterations=30)")
    parser.add_argument("--edge-rest", default=PhysicsModelConfig.edge_rest, choices=EDGE_REST,
                        help="--model mujoco: stretch at rest in the start pose or in the rest pose")
    parser.add_argument("--workers", type=int, default=1, help="--model mujoco: threads simulating candidates")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = [s for path in args.outcomes for s in load_outcomes(path)]
    params = dataclasses.replace(PhysicsModelConfig().params, **mujoco_overrides(args.mujoco))
    physics = PhysicsModelConfig(params=params, edge_rest=args.edge_rest, max_candidates=max(len(s.ni) for s in sets),
                                 workers=args.workers)
    model = make_model(args.model, checkpoint=args.checkpoint, xpbd_params_file=args.xpbd_params_file,
                       physics=physics)
    begin = time.perf_counter()
    scores = score_model(model, sets)
    seconds = time.perf_counter() - begin
    if args.model == "mujoco":
        print(f"mujoco {args.mujoco or 'defaults'}, edge rest {args.edge_rest}: "
              f"{seconds / sum(len(s.ni) for s in sets):.2f} s a candidate")
    print(f"{args.model} on {len(sets)} states ({sets[0].mesh.category}), best of the candidates NI "
          f"{np.mean([s.ni.max() for s in sets]):+.3f}, a random candidate {np.mean([s.ni.mean() for s in sets]):+.3f}")
    for name, (rho, picked) in scores.items():
        print(f"  {name}: Spearman rho {rho:+.3f}, NI of its pick {picked:+.3f}")


if __name__ == "__main__":
    main()
