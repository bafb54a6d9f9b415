"""Fit XPBD's parameters to what the planner needs from it: ranking candidate actions as the simulator does.

``medor-calibrate-xpbd`` fits XPBD to the mean vertex error of recorded pick-and-places. The
planner instead needs XPBD's predicted reward to order the candidates of one start state as their
simulated outcomes order them. This script reads candidate sets simulated from tuning states
(``bench/probe_actions.py --save-outcomes``; states of garment seeds never used for evaluation) and
runs a seeded random search over the calibration's fields, with wider ranges
(``RANKING_SEARCH_SPACE``; trial 0: the XPBD defaults, trial 1: ``--start`` when given), each trial
scored by the mean over the states of Spearman's rho between the planner's ``--reward`` of XPBD's
prediction and the simulated NI. It prints every trial and writes the best as a
``medor-calibrate-xpbd`` file (one section, the category of the outcomes; atomic; with ``--update``
into an existing file, as medor-calibrate-xpbd does), which ``probe_actions.py --xpbd``,
dynamics_node and the planner read. This module also owns the outcome files' format
(``save_outcomes``, ``load_outcomes``).

Usage: .venv/bin/python bench/fit_xpbd_ranking.py --outcomes runs/tune-shirt/outcomes.npz --trials 40
--out runs/tune-shirt/xpbd_ranking.yaml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from scipy.stats import spearmanr
from tqdm import tqdm

from medor_core.atomic import write_atomically
from medor_core.types import ClothMesh, RolloutRequest
from medor_dynamics.calibrate import FITTED_FIELDS, SEARCH_SPACE, draw_params, load_calibration
from medor_dynamics.predictor import RolloutPredictor, resolve_xpbd_params_file
from medor_dynamics.xpbd import XpbdModel, XpbdParams
from medor_planner.planner import FLATTENING_REWARDS, PlannerConfig, score


#: medor-calibrate-xpbd's search space, widened where its ranking trials ran to the edge (stiffer
#: bending, whole-share friction) and with more iterations for the stiffer constraints.
RANKING_SEARCH_SPACE = {**SEARCH_SPACE, "friction": (0.0, 1.0, "uniform"), "bend_compliance": (1e-5, 3e-2, "log"),
                        "iterations": ((4, 5, 6, 8, 10), None, "choice")}


@dataclasses.dataclass(frozen=True, eq=False)
class CandidateSet:
    """One start state's simulated candidates. mesh: the planning mesh (with rest positions);
    picks, places: (K, 3) m; pick_vertices: (K,); ni: (K,) NI of each simulated outcome."""

    mesh: ClothMesh
    picks: np.ndarray
    places: np.ndarray
    pick_vertices: np.ndarray
    ni: np.ndarray


def save_outcomes(path: str, sets: list[CandidateSet], labels: list[dict]) -> None:
    """Write candidate sets (one category) to one .npz (atomic): per set ``p`` arrays
    ``p.positions`` (N, 3), ``p.faces`` (F, 3), ``p.rest_positions`` (N, 3), ``p.picks``,
    ``p.places`` (K, 3), ``p.pick_vertices`` (K,), ``p.ni`` (K,), and ``meta`` (JSON: the category,
    and ``labels[p]`` of each set under ``probes``)."""
    arrays = {}
    for p, candidates in enumerate(sets):
        mesh = candidates.mesh
        arrays.update({f"{p}.positions": mesh.positions, f"{p}.faces": mesh.faces,
                       f"{p}.rest_positions": mesh.rest_positions, f"{p}.picks": candidates.picks,
                       f"{p}.places": candidates.places, f"{p}.pick_vertices": candidates.pick_vertices,
                       f"{p}.ni": candidates.ni})
    meta = {"category": sets[0].mesh.category if sets else "", "probes": list(labels)}
    tmp = f"{path}.tmp.npz"
    np.savez_compressed(tmp, meta=json.dumps(meta), **arrays)
    os.replace(tmp, path)


def load_outcomes(path: str) -> list[CandidateSet]:
    """The candidate sets of one ``probe_actions.py --save-outcomes`` file; any other file exits
    naming it and what is missing."""
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            return [CandidateSet(ClothMesh(positions=data[f"{p}.positions"], faces=data[f"{p}.faces"],
                                           rest_positions=data[f"{p}.rest_positions"], category=meta["category"]),
                                 data[f"{p}.picks"], data[f"{p}.places"], data[f"{p}.pick_vertices"], data[f"{p}.ni"])
                    for p in range(len(meta["probes"]))]
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise SystemExit(f"--outcomes {path}: not a probe_actions.py --save-outcomes file ({error})") from None


def predicted_rewards(model, sets: list[CandidateSet]) -> list[dict[str, np.ndarray]]:
    """Per set of ``sets``, per flattening reward, the (K,) reward of ``model``'s predicted outcome of
    every candidate; ``model``: a dynamics_node model (``predictor.make_model``)."""
    predictor = RolloutPredictor(model)
    rewards = []
    for candidates in sets:
        final = predictor(RolloutRequest(mesh=candidates.mesh, picks=candidates.picks, places=candidates.places,
                                         pick_vertices=candidates.pick_vertices)).final_positions
        rewards.append({name: score(final, "flattening", candidates.mesh, PlannerConfig(flattening_reward=name))
                        for name in FLATTENING_REWARDS})
    return rewards


def score_model(model, sets: list[CandidateSet]) -> dict[str, tuple[float, float]]:
    """Per flattening reward, (mean Spearman rho, mean NI of the candidate the reward of the
    prediction picks) over ``sets``; ``model``: a dynamics_node model (``predictor.make_model``)."""
    rhos: dict[str, list[float]] = {name: [] for name in FLATTENING_REWARDS}
    picked: dict[str, list[float]] = {name: [] for name in FLATTENING_REWARDS}
    for candidates, predicted in zip(sets, predicted_rewards(model, sets)):
        for name in FLATTENING_REWARDS:
            rhos[name].append(spearmanr(predicted[name], candidates.ni).statistic)
            picked[name].append(candidates.ni[int(np.argmax(predicted[name]))])
    return {name: (float(np.mean(rhos[name])), float(np.mean(picked[name]))) for name in FLATTENING_REWARDS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outcomes", required=True, nargs="+", help="probe_actions.py --save-outcomes files")
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--reward", default="area", choices=FLATTENING_REWARDS)
    parser.add_argument("--start", help="a medor-calibrate-xpbd file (as dynamics_node's xpbd_params_file) "
                        "whose section for the category is trial 1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="the YAML file to write")
    parser.add_argument("--update", action="store_true",
                        help="keep the other categories' sections of an existing --out file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = [s for path in args.outcomes for s in load_outcomes(path)]
    category = sets[0].mesh.category
    rng = np.random.default_rng(args.seed)
    trials = [XpbdParams()]
    if args.start:
        trials.append(load_calibration(resolve_xpbd_params_file(args.start)).get(category, XpbdParams()))
    trials += [draw_params(rng, RANKING_SEARCH_SPACE) for _ in range(args.trials - len(trials))]
    best = 0
    results = []
    start = time.perf_counter()
    for number, params in enumerate(tqdm(trials, desc=f"{category}: XPBD trials", unit="trial")):
        scores = score_model(XpbdModel(params), sets)
        results.append(scores[args.reward])
        tqdm.write(f"trial {number}: " + ", ".join(f"{name} rho {rho:+.3f} (NI of its pick {picked:+.3f})"
                                                   for name, (rho, picked) in scores.items()) + ", "
                   + ", ".join(f"{name} {getattr(params, name):.4g}" for name in FITTED_FIELDS))
        if results[-1][0] > results[best][0]:
            best = number
    chosen = trials[best]
    section = {"fitted_by": "bench/fit_xpbd_ranking.py", "objective": f"mean Spearman rho of the {args.reward} "
               "reward of XPBD's prediction against the simulated NI", "outcomes": list(args.outcomes),
               "trials": args.trials, "seed": args.seed,
               "params": {name: getattr(chosen, name) for name in FITTED_FIELDS},
               "states": len(sets), "candidates": int(sum(len(s.ni) for s in sets)),
               "rho": round(results[best][0], 3), "ni_of_pick": round(results[best][1], 3),
               "defaults_rho": round(results[0][0], 3), "defaults_ni_of_pick": round(results[0][1], 3),
               "best_of_candidates_ni": round(float(np.mean([s.ni.max() for s in sets])), 3),
               "search_s": round(time.perf_counter() - start, 1)}
    out = Path(args.out)
    document = {"categories": {}}
    if args.update and out.exists():
        load_calibration(out)  # a broken file fails here, naming the field
        document = yaml.safe_load(out.read_text())
    document["categories"][category] = section
    write_atomically(out, "# XPBD parameters per category, fitted to simulator motion (medor-calibrate-xpbd) or to "
                     "simulated candidate rankings (bench/fit_xpbd_ranking.py): each section names its fit\n"
                     + yaml.safe_dump(document, sort_keys=False))
    print(f"{category}: best trial {best}: rho {results[best][0]:+.3f} (defaults {results[0][0]:+.3f}), NI of its "
          f"pick {results[best][1]:+.3f} (defaults {results[0][1]:+.3f}; best of the candidates "
          f"{section['best_of_candidates_ni']:+.3f}); written to {out}")


if __name__ == "__main__":
    main()
