"""How well a dynamics model ranks simulated candidates: the planner's view of prediction quality.

Reads candidate sets simulated from start states (``bench/probe_actions.py --save-outcomes``) and
rolls every candidate forward with a dynamics_node model (``--model xpbd`` with
``--xpbd-params-file``, or ``--model gnn --checkpoint``); per flattening reward it prints the mean
over the states of Spearman's rho between the reward of the prediction and the simulated NI, and
the mean NI of the candidate that reward picks (one greedy step of the Oracle with this model),
beside the best NI among the candidates (a perfect model). Seconds per state set, not minutes:
model selection can use it where a loop evaluation would take an hour.

Usage: .venv/bin/python bench/rank_dynamics.py --outcomes runs/probe-test-shirt-outcomes.npz
--model gnn --checkpoint models/gnn_cpu.pt
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from fit_xpbd_ranking import load_outcomes, score_model
from medor_dynamics.predictor import make_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outcomes", required=True, nargs="+", help="probe_actions.py --save-outcomes files")
    parser.add_argument("--model", default="xpbd", choices=("xpbd", "gnn"))
    parser.add_argument("--checkpoint", default="", help="GNN checkpoint (--model gnn)")
    parser.add_argument("--xpbd-params-file", default="xpbd_calibrated.yaml",
                        help="as dynamics_node's xpbd_params_file (\"\" for the XPBD defaults)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = [s for path in args.outcomes for s in load_outcomes(path)]
    model = make_model(args.model, checkpoint=args.checkpoint, xpbd_params_file=args.xpbd_params_file)
    scores = score_model(model, sets)
    print(f"{args.model} on {len(sets)} states ({sets[0].mesh.category}), best of the candidates NI "
          f"{np.mean([s.ni.max() for s in sets]):+.3f}, a random candidate {np.mean([s.ni.mean() for s in sets]):+.3f}")
    for name, (rho, picked) in scores.items():
        print(f"  {name}: Spearman rho {rho:+.3f}, NI of its pick {picked:+.3f}")


if __name__ == "__main__":
    main()
