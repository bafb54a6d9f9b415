"""Would a second model re-ranking the first's best candidates pick better? A cascade, measured offline.

Reads candidate sets simulated from start states (``bench/probe_actions.py --save-outcomes``),
predicts every candidate with a first model (``--first``, by default the shipped calibrated XPBD)
and a second (``--second``, by default dynamics_node's ``mujoco`` model), and prints, per flattening
reward, the mean over the states of the simulated NI of the candidate picked by the first model
alone, by the second alone, and by the second among the first's top k (``--top``), beside a perfect
model's pick and a random candidate. A planner cascade (the first model over all candidates, the
second over its top k) is worth building only if it picks better here.

Usage: .venv/bin/python bench/cascade_ranking.py --outcomes runs/cascade/outcomes-a.npz --top 3 5 10 20
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from fit_xpbd_ranking import load_outcomes, predicted_rewards
from medor_core.atomic import write_atomically
from medor_dynamics.physics_model import PhysicsModelConfig
from medor_dynamics.predictor import MODELS, make_model
from medor_planner.planner import FLATTENING_REWARDS, shortlist_indices


def cascade_pick(first: np.ndarray, second: np.ndarray, top: int) -> int:
    """The candidate with the highest ``second`` reward among the ``top`` highest ``first`` rewards
    (first, second: (K,) predicted rewards of the same candidates)."""
    finalists = shortlist_indices(first, top)  # as the planner's cascade chooses them
    return int(finalists[np.argmax(second[finalists])])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outcomes", required=True, nargs="+", help="probe_actions.py --save-outcomes files")
    parser.add_argument("--first", default="xpbd", choices=MODELS)
    parser.add_argument("--second", default="mujoco", choices=MODELS)
    parser.add_argument("--xpbd-params-file", default="xpbd_calibrated.yaml",
                        help="as dynamics_node's xpbd_params_file (\"\" for the XPBD defaults)")
    parser.add_argument("--checkpoint", default="", help="GNN checkpoint (a model gnn)")
    parser.add_argument("--top", type=int, nargs="+", default=[3, 5, 10, 20])
    parser.add_argument("--json", default="", help="write the picks' NI per state here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = [s for path in args.outcomes for s in load_outcomes(path)]
    physics = PhysicsModelConfig(max_candidates=max(len(s.ni) for s in sets))
    rewards = {}
    for role, name in (("first", args.first), ("second", args.second)):
        model = make_model(name, checkpoint=args.checkpoint, xpbd_params_file=args.xpbd_params_file, physics=physics)
        rewards[role] = predicted_rewards(model, sets)
    print(f"{len(sets)} states ({sets[0].mesh.category}), {len(sets[0].ni)} candidates each: a perfect pick "
          f"{np.mean([s.ni.max() for s in sets]):+.3f}, a random candidate {np.mean([s.ni.mean() for s in sets]):+.3f}")
    report = {}
    for reward in FLATTENING_REWARDS:
        picks = {f"{args.first} alone": [s.ni[int(np.argmax(r[reward]))] for s, r in zip(sets, rewards["first"])],
                 f"{args.second} alone": [s.ni[int(np.argmax(r[reward]))] for s, r in zip(sets, rewards["second"])]}
        for top in args.top:
            picks[f"{args.second} among {args.first}'s top {top}"] = [
                s.ni[cascade_pick(a[reward], b[reward], top)]
                for s, a, b in zip(sets, rewards["first"], rewards["second"])]
        print(f"reward {reward}:")
        for label, values in picks.items():
            print(f"  {label}: NI of the pick {np.mean(values):+.3f}  ({', '.join(f'{v:+.2f}' for v in values)})")
        report[reward] = {label: [float(v) for v in values] for label, values in picks.items()}
    if args.json:
        write_atomically(args.json, json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
