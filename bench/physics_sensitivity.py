"""How much a model has to match the simulator to rank its candidates: MuJoCo against itself.

Reads the candidate sets of ``bench/probe_actions.py --save-outcomes`` (simulated NI of each
candidate) and their start states (the same test-state file) and executes every candidate again
in the simulator's own physics on the simulator's own dense mesh, changed in one way:

- ``--state-noise M``: every vertex of the start moved by Gaussian noise of M metres (x and y), the
  kind of error a reconstruction makes;
- ``--seam-rule angle``: bending springs on every hinge bent less than 60 degrees at rest instead
  of on every hinge within a layer (the simulator's rule), the kind of change a model that does
  not know the garment's layers makes.

With neither it reproduces the saved outcomes (rho of the ``area`` reward about 0.92 on the 6
tuning states: the planner's reward itself, with a perfect model). Per state it prints the mean
no-op drift over 0.8 s (how far the start is from rest in the changed physics), and over the
states the Spearman rho of the ``area`` and ``discs`` rewards of the outcomes against the saved
NI and the NI of each reward's pick. One simulated pick-and-place per candidate: 240 candidates
take 4-11 minutes.

Usage: .venv/bin/python bench/physics_sensitivity.py --states runs/xpbd-ranking/shirt-flattening.npz
--outcomes runs/xpbd-ranking/shirt-outcomes.npz [--state-noise 0.001] [--seam-rule angle]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.stats import spearmanr
from tqdm import tqdm

from fit_xpbd_ranking import load_outcomes
from medor_core.cloth_physics import hinge_springs
from medor_core.topology import hinges
from medor_core.types import EpisodeRequest
from medor_planner.planner import FLATTENING_REWARDS, PlannerConfig, score
from medor_sim_bridge.sim_session import SimConfig, SimSession
from medor_sim_bridge.world import (
    MujocoClothWorld,
    MujocoParams,
    NothingToGrabError,
    PrimitiveParams,
    SimulationDivergedError,
)

#: Hinges bent more than this at rest get no spring under ``--seam-rule angle``, degrees.
MAX_REST_BEND_DEG = 60.0


def springs_by_angle(rest: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, 2) opposite-vertex pairs and (H,) flat rest lengths of the hinges bent less than
    MAX_REST_BEND_DEG in the rest pose (``world.bending_springs`` with an angle for the layers)."""
    p = rest.astype(np.float64)
    rows = hinges(faces)
    a, b, c, d = rows.T
    n1, n2 = np.cross(p[b] - p[a], p[c] - p[a]), np.cross(p[d] - p[a], p[b] - p[a])
    cosine = (n1 * n2).sum(axis=1) / (np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1))
    return hinge_springs(p, rows[cosine > np.cos(np.radians(MAX_REST_BEND_DEG))])


class AngleRuleWorld(MujocoClothWorld):
    """The simulator's MuJoCo world with ``springs_by_angle`` for its bending springs."""

    def _load(self, garment, positions: np.ndarray) -> None:
        super()._load(garment, positions)
        pairs, rest = springs_by_angle(garment.rest_positions, garment.faces)
        n, h = garment.num_vertices, len(pairs)
        incidence = coo_matrix((np.r_[np.ones(h), -np.ones(h)], (pairs.T.ravel(), np.tile(np.arange(h), 2))),
                               shape=(n, h)).tocsr()
        self._bending = (pairs, rest, incidence)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="the test-state file the outcomes were probed from")
    parser.add_argument("--outcomes", required=True, help="its probe_actions.py --save-outcomes file")
    parser.add_argument("--state-noise", type=float, default=0.0, metavar="M")
    parser.add_argument("--seam-rule", default="layer", choices=("layer", "angle"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the per-state numbers here")
    args = parser.parse_args()
    with np.load(args.outcomes) as data:
        probed = [entry["state"] for entry in json.loads(str(data["meta"]))["probes"]]
    sets = load_outcomes(args.outcomes)
    session = SimSession(SimConfig(category=sets[0].mesh.category, test_state_file=args.states))
    world = (AngleRuleWorld if args.seam_rule == "angle" else MujocoClothWorld)(MujocoParams())
    rng = np.random.default_rng(args.seed)
    rows = []
    start = time.perf_counter()
    for index, candidates in zip(tqdm(probed, desc="states", unit="state"), sets):
        session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=index))
        garment, registration = session.garment, session.planning.registration
        positions = session.world.positions()
        positions[:, :2] += rng.normal(0.0, args.state_noise, (len(positions), 2)) if args.state_noise else 0.0
        world.load(garment, positions)
        world.settle(0.8)
        drift = np.linalg.norm(world.positions() - positions, axis=1).mean()
        final = np.repeat(candidates.mesh.positions[None], len(candidates.ni), axis=0)
        for i, (pick, place) in enumerate(zip(candidates.picks, candidates.places)):
            world.load(garment, positions)
            try:
                world.pick_and_place(pick, place, PrimitiveParams())
            except (NothingToGrabError, SimulationDivergedError):
                continue
            final[i] = world.positions()[registration]
        row = {"state": int(index), "drift_mm": float(1000 * drift)}
        for name in FLATTENING_REWARDS:
            reward = score(final, "flattening", candidates.mesh, PlannerConfig(flattening_reward=name))
            row[f"{name}_rho"] = float(spearmanr(reward, candidates.ni).statistic)
            row[f"{name}_pick"] = float(candidates.ni[int(np.argmax(reward))])
        rows.append(row)
        tqdm.write(json.dumps(row))
    session.close()
    world.close()
    print(f"seam rule {args.seam_rule}, state noise {1000 * args.state_noise:g} mm, {len(rows)} states, "
          f"{time.perf_counter() - start:.0f} s; best of the candidates NI {np.mean([s.ni.max() for s in sets]):+.3f}")
    drifts = ", ".join(f"{row['drift_mm']:.1f}" for row in rows)
    print(f"  no-op drift over 0.8 s: {drifts} mm a vertex")
    for name in FLATTENING_REWARDS:
        print(f"  {name}: Spearman rho {np.mean([r[f'{name}_rho'] for r in rows]):+.3f}, "
              f"NI of its pick {np.mean([r[f'{name}_pick'] for r in rows]):+.3f}")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(rows, file, indent=1)


if __name__ == "__main__":
    main()
