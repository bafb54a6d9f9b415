"""Advance saved test states by one planned pick-and-place: the states a planner sees at its next decision.

``bench/probe_actions.py`` measures what one action can do from a saved start; the loop's second and
third decisions start from states the first action made. This script makes such states: for each
chosen flattening test state it samples ``--candidates`` actions with the planner's sampler from the
ground-truth planning mesh, picks one by ``--policy`` and executes it in the simulator exactly as
sim_node would (``SimSession.execute``: refusals, undo out of view, settle), then saves the cloth's
new pose as a test state (same garment, goals and C_max; C_0 the new pose's coverage) to ``--out``,
so ``probe_actions.py --states OUT`` probes the next decision and ``rank_dynamics.py`` scores a
model's ranking there.

Policies: ``mujoco`` (the Oracle with dynamics_node's ``mujoco`` model and the ``area`` reward: the
loop's own first step), ``best`` (every candidate simulated, the best NI kept: the Ceiling's step),
``random`` (the first candidate). The state is saved after the primitive's settle, as the loop's next
decision sees it (not settled to rest); its velocities are not kept, as no model's rollouts keep
them either.

Usage: .venv/bin/python bench/advance_states.py --states runs/eval-bend1/test_states/shirt-flattening.npz
--indices 0 1 2 3 4 --policy mujoco --out runs/advanced-shirt-1.npz
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from medor_core.metrics import normalized_improvement_flattening, projected_area
from medor_core.types import EpisodeRequest, PickPlaceAction, RolloutRequest
from medor_planner.planner import PlannerConfig, score
from medor_planner.sampler import Candidates, SamplerConfig, sample_actions
from medor_sim_bridge.episodes import TestState, load_test_states, save_test_states
from medor_sim_bridge.sim_session import SimConfig, SimSession
from medor_sim_bridge.simulated_rollouts import SimulatedRollouts
from probe_actions import simulated_ni

POLICIES = ("mujoco", "best", "random")


def choose(policy: str, session: SimSession, candidates: Candidates, request: RolloutRequest, coverage_max: float,
           predictor=None, rollouts: SimulatedRollouts | None = None) -> int:
    """Index of the candidate of ``request`` (``candidates`` on the planning mesh) that ``policy`` executes."""
    if policy == "random":
        return 0
    if policy == "mujoco":
        finals = predictor(request).final_positions
        return int(np.argmax(score(finals, "flattening", request.mesh, PlannerConfig(flattening_reward="area"))))
    ni, _ = simulated_ni(session, rollouts, session.observe().full, candidates, coverage_max)
    return int(np.argmax(ni))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="a flattening test-state file (medor-eval's test_states/)")
    parser.add_argument("--indices", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--candidates", type=int, default=40)
    parser.add_argument("--policy", default="mujoco", choices=POLICIES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="the advanced states (.npz, in the order of --indices)")
    args = parser.parse_args()
    states = load_test_states(args.states)
    session = SimSession(SimConfig(category=states[0].category, test_state_file=args.states,
                                   bending_stiffness=states[args.indices[0]].bending_stiffness))
    predictor = rollouts = None
    if args.policy == "mujoco":
        import torch

        from medor_dynamics.physics_model import PhysicsModelConfig
        from medor_dynamics.predictor import RolloutPredictor, make_model

        torch.set_num_threads(1)
        predictor = RolloutPredictor(make_model("mujoco", physics=PhysicsModelConfig(max_candidates=args.candidates)))
    elif args.policy == "best":
        rollouts = SimulatedRollouts(session.config.world_config(), session.config.primitive)
    sampler = SamplerConfig(num_candidates=args.candidates, include_noop=False)
    advanced: list[TestState] = []
    start = time.perf_counter()
    for index in tqdm(args.indices, desc="states", unit="state"):
        reset = session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=index))
        if not reset.success:
            raise SystemExit(f"advance_states: state {index}: {reset.message}")
        state = states[index]
        observation = session.observe()
        candidates = sample_actions(observation.cloth, session.camera, np.random.default_rng([args.seed, index]),
                                    sampler)
        request = RolloutRequest(mesh=observation.cloth, picks=candidates.picks, places=candidates.places,
                                 pick_vertices=candidates.pick_vertices)
        chosen = choose(args.policy, session, candidates, request, state.coverage_max, predictor, rollouts)
        result = session.execute(PickPlaceAction(pick=candidates.picks[chosen].astype(np.float32),
                                                 place=candidates.places[chosen].astype(np.float32)))
        with session.lock:
            positions = session.world.positions().astype(np.float32)
        garment = session.garment
        coverage = projected_area(positions, garment.faces)
        ni = normalized_improvement_flattening(coverage, state.coverage_0, state.coverage_max)
        tqdm.write(f"state {index}: candidate {chosen} {result.outcome.name.lower()}, NI from the saved start {ni:+.3f} "
                   f"(C/C_max {coverage / state.coverage_max:.3f})")
        advanced.append(TestState(state.category, state.garment_seed, state.resolution, positions, float(coverage),
                                  state.coverage_max, state.goals, state.bending_stiffness))
    session.close()
    if rollouts is not None:
        rollouts.close()
    save_test_states(args.out, advanced)
    print(f"{len(advanced)} states advanced by policy {args.policy} ({args.candidates} candidates) in "
          f"{time.perf_counter() - start:.0f} s: {args.out}")


if __name__ == "__main__":
    main()
