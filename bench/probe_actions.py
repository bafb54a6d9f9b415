"""Probe: what one pick-and-place can do from saved test states, measured in the simulator.

For each chosen flattening test state, ``--candidates`` actions drawn by the planner's sampler
(``--pick-strategies``) from the ground-truth planning mesh are executed in the
simulator from that state (``SimulatedRollouts``: a freshly loaded world per candidate, the
executor's refusals and undos mirrored) and scored with the evaluation's coverage (projected area of
the dense sim mesh) as NI = (C_1 - C_0) / (C_max - C_0). Per variant it prints the mean NI, the
share of actions that raise coverage, the best NI and the mean of the best 5: the best of K is what
one greedy step of a planner with a perfect model and K candidates gets. Each candidate's simulated
outcome is also scored with the planner's flattening rewards on the planning mesh (``discs``,
``area``): the NI of the candidate each reward picks, beside the best NI, is what the reward itself
costs a planner with a perfect model, and Spearman's rho says how well it ranks the real outcomes.
With ``--xpbd PARAMS_FILE`` the same candidates are also rolled forward by XPBD (dynamics_node's
model, that parameter file; ``""`` for the defaults) and scored with each reward the same way: the
NI of the candidate XPBD + reward would pick is one greedy step of the Oracle row;
``--xpbd-param NAME=VALUE`` overrides ``XpbdParams`` fields of it (all categories), and the line
"XPBD no-op drift" gives the mean and largest vertex motion XPBD predicts for a no-op (the start
states are at rest in the simulator, so any drift is the model's own).
``--mujoco NAME=VALUE``
overrides ``MujocoParams`` fields for the candidates (not for the saved start states), so
simulator changes are compared on the same starts and the same candidates; with ``--regenerate``
the test states themselves (start poses and C_max) are made again by the test-state protocol under
the overridden physics (same garments, same seeds), since a start made by other physics is not at
rest in these. ``--save-outcomes FILE.npz`` keeps each start's planning mesh, candidates and NI for
``bench/rank_dynamics.py`` and ``bench/fit_xpbd_ranking.py``, which score a dynamics model's ranking
of them without the simulator. ``--jitter M`` moves every candidate's pick and place M metres in a
random horizontal direction: compared with a run without it (same seed, same candidates otherwise)
it measures how much the simulated outcome itself depends on an error of M in the action, the
ranking any model that is off by that much can reach.

Usage: .venv/bin/python bench/probe_actions.py --states runs/table/test_states/shirt-flattening.npz
[--indices 0 1 2] [--candidates 40] [--pick-strategies bbox corners] [--mujoco friction=1.2]
[--regenerate] [--xpbd xpbd_calibrated.yaml [--xpbd-param bend_compliance=1e-4]] [--json out.json]
[--save-outcomes outcomes.npz] [--jitter 0.005]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time

import numpy as np
from scipy.stats import spearmanr
from tqdm import tqdm

from medor_core.camera import PinholeCamera
from medor_core.metrics import normalized_improvement_flattening, projected_area
from medor_core.overrides import field_overrides
from medor_core.types import ClothMesh, EpisodeRequest, RolloutRequest, RolloutResult
from medor_planner.planner import FLATTENING_REWARDS, PlannerConfig, score
from medor_planner.sampler import PICK_STRATEGIES, Candidates, SamplerConfig, sample_actions
from medor_sim_bridge.episodes import TestStateSpec, generate_test_state, load_test_states, save_test_states
from medor_sim_bridge.sim_session import SimConfig, SimSession
from medor_sim_bridge.simulated_rollouts import SimulatedRollouts, executor_mirror
from medor_sim_bridge.world import MujocoParams, WorldConfig, make_world, mujoco_overrides


def parse_overrides(items: list[str]) -> dict:
    try:
        return mujoco_overrides(items)
    except ValueError as error:
        raise SystemExit(f"--mujoco {error}") from None


def override_xpbd(model, items: list[str]):
    """``model`` (an XpbdModel or per-category CategoryModels) with ``NAME=VALUE`` XpbdParams overrides."""
    from medor_dynamics.predictor import CategoryModels
    from medor_dynamics.xpbd import XpbdModel

    def changed(xpbd: XpbdModel) -> XpbdModel:
        try:
            overrides = field_overrides(xpbd.params, items)
        except ValueError as error:
            raise SystemExit(f"--xpbd-param {error}") from None
        return XpbdModel(dataclasses.replace(xpbd.params, **overrides))

    if isinstance(model, CategoryModels):
        return CategoryModels(changed(model.default), {c: changed(m) for c, m in model.by_category.items()})
    return changed(model)


@dataclasses.dataclass(frozen=True, eq=False)
class StateProbe:
    """One start state's probe. ni: (K,) NI of each candidate's simulated outcome; rewards: per
    reward name (K,) rewards (see ``probe_state``); drift: (N,) XPBD no-op motion of each planning
    vertex, m, or None; planning: the start's ground-truth planning mesh; candidates: the K actions."""

    ni: np.ndarray
    rewards: dict[str, np.ndarray]
    drift: np.ndarray | None
    planning: ClothMesh
    candidates: Candidates


def simulated_ni(session: SimSession, rollouts: SimulatedRollouts, full: ClothMesh, candidates: Candidates,
                 coverage_max: float) -> tuple[np.ndarray, RolloutResult]:
    """Every candidate executed in the simulator on the dense mesh ``full`` (the session's current
    state), the executor's refusals and undos mirrored: (K,) NI by the evaluation's coverage, and
    the rollouts' result ((K, V, 3) dense final positions)."""
    request = RolloutRequest(mesh=full, picks=candidates.picks, places=candidates.places,
                             pick_vertices=np.zeros(len(candidates.picks), np.int64))
    with session.lock:
        refused, keep = executor_mirror(session, request)
    result = rollouts(session.garment, full.positions, np.arange(full.num_vertices), request, refused=refused,
                      keep=keep)
    coverage_0 = projected_area(full.positions, full.faces)
    ni = np.array([normalized_improvement_flattening(projected_area(final, full.faces), coverage_0, coverage_max)
                   for final in result.final_positions])
    return ni, result


def probe_state(session: SimSession, rollouts: SimulatedRollouts, index: int, coverage_max: float,
                sampler: SamplerConfig, rng: np.random.Generator,
                predictor=None, disc_radii: tuple[float, ...] = (),
                measure_drift: bool = False, jitter: float = 0.0) -> StateProbe:
    """Simulate K sampled actions from test state ``index``: their NI, and per flattening reward the
    planner's reward of each simulated outcome on the planning mesh (keys ``discs``, ``area``) and,
    with a ``predictor`` (a dynamics_node model), of each predicted outcome (``xpbd/discs``, ...);
    ``disc_radii`` add the discs reward at other radii (``discs@0.015``); with ``measure_drift`` (and
    a ``predictor``), the distances it moves the planning vertices in a no-op (a 1 mm lift of
    vertex 0); ``jitter`` (m) moves every pick and every place that far in a random horizontal
    direction after sampling (the same candidates as without it, from the same ``rng`` state)."""
    reset = session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=index))
    if not reset.success:
        raise SystemExit(f"probe_actions: state {index}: {reset.message}")
    observation = session.observe()
    candidates = sample_actions(observation.cloth, session.camera, rng, sampler)
    if jitter:
        angles = rng.uniform(0.0, 2.0 * np.pi, (2, len(candidates.picks)))
        offsets = jitter * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=-1)  # (2, K, 3)
        candidates = dataclasses.replace(candidates, picks=candidates.picks + offsets[0],
                                         places=candidates.places + offsets[1])
    ni, result = simulated_ni(session, rollouts, observation.full, candidates, coverage_max)
    planning = observation.cloth
    planning_finals = result.final_positions[:, session.planning.registration]
    configs = {name: PlannerConfig(flattening_reward=name) for name in FLATTENING_REWARDS}
    configs.update({f"discs@{radius:g}": PlannerConfig(coverage_radius=radius) for radius in disc_radii})
    outcomes, drift = {"": planning_finals}, None
    if predictor is not None:
        outcomes["xpbd/"] = predictor(RolloutRequest(mesh=planning, picks=candidates.picks, places=candidates.places,
                                                     pick_vertices=candidates.pick_vertices)).final_positions
        if measure_drift:
            still = planning.positions[:1].astype(np.float64)
            noop = predictor(RolloutRequest(mesh=planning, picks=still, places=still + [0.0, 0.0, 0.001],
                                            pick_vertices=[0])).final_positions[0]
            drift = np.linalg.norm(noop - planning.positions, axis=1)
    rewards = {prefix + name: score(finals, "flattening", planning, config)
               for prefix, finals in outcomes.items() for name, config in configs.items()}
    return StateProbe(ni, rewards, drift, planning, candidates)


def save_probes(path: str, probes: dict[tuple[str, int], StateProbe]) -> None:
    """Every probed state's planning mesh, candidates and simulated NI, in the order probed, as a
    ``fit_xpbd_ranking.save_outcomes`` file (labelled by pick strategy and state index)."""
    from fit_xpbd_ranking import CandidateSet, save_outcomes

    sets = [CandidateSet(probe.planning, probe.candidates.picks, probe.candidates.places,
                         probe.candidates.pick_vertices, probe.ni) for probe in probes.values()]
    save_outcomes(path, sets, [{"pick_strategy": strategy, "state": index} for strategy, index in probes])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="a flattening test-state file (medor-test-states, medor-eval)")
    parser.add_argument("--indices", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--candidates", type=int, default=40)
    parser.add_argument("--pick-strategies", nargs="+", default=list(PICK_STRATEGIES), choices=PICK_STRATEGIES)
    parser.add_argument("--distance", type=float, nargs=2, default=SamplerConfig.distance_range, metavar=("MIN", "MAX"))
    parser.add_argument("--vertical", type=float, nargs=2, default=SamplerConfig.vertical_range, metavar=("MIN", "MAX"),
                        help="the sampler's vertical_range: the place direction's vertical component (the lift)")
    parser.add_argument("--outward", type=float, default=SamplerConfig.outward_probability, metavar="P",
                        help="the sampler's outward_probability: that share of places pulled away from the "
                        "cloth's centre")
    parser.add_argument("--folds", type=float, default=SamplerConfig.fold_probability, metavar="P",
                        help="share of picks at fold edges, pulled across them (SamplerConfig.fold_probability)")
    parser.add_argument("--mujoco", nargs="*", default=[], metavar="NAME=VALUE")
    parser.add_argument("--regenerate", action="store_true", help="make the test states again under the overrides")
    parser.add_argument("--xpbd", metavar="PARAMS_FILE", help="also score XPBD's predictions of the candidates "
                        "(dynamics_node's xpbd_params_file; \"\" for the defaults)")
    parser.add_argument("--xpbd-param", nargs="*", default=[], metavar="NAME=VALUE",
                        help="XpbdParams overrides of --xpbd's model, every category")
    parser.add_argument("--disc-radii", type=float, nargs="*", default=[],
                        help="also score with the discs reward at these radii, m (the planner's: 0.01)")
    parser.add_argument("--jitter", type=float, default=0.0, metavar="M",
                        help="move every sampled pick and place M metres in a random horizontal direction: "
                        "the simulator's own sensitivity to a small error in the action")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write every candidate's NI here")
    parser.add_argument("--save-outcomes", metavar="NPZ", help="write the start meshes, candidates and their NI "
                        "here (the input of bench/fit_xpbd_ranking.py)")
    args = parser.parse_args()
    states = load_test_states(args.states)
    overrides = parse_overrides(args.mujoco)
    world_config = WorldConfig(mujoco=dataclasses.replace(MujocoParams(), **overrides))
    state_file = args.states
    if args.regenerate:
        state_file = tempfile.mkstemp(suffix=".npz")[1]
        defaults = SimConfig()  # the camera sim_node renders with
        camera = PinholeCamera.top_down(defaults.image_width, defaults.image_height, defaults.fov_deg,
                                        defaults.camera_height)
        world = make_world(world_config)
        for index in tqdm(args.indices, desc="regenerating states", unit="state"):
            test_seed, state_index = TestStateSpec.split_garment_seed(states[index].garment_seed)
            spec = TestStateSpec(states[index].category, "flattening", len(states), seed=test_seed,
                                 resolution=states[index].resolution)
            states[index] = generate_test_state(world, camera, spec, state_index)
        world.close()
        save_test_states(state_file, states)
    # the session only poses and observes the start states (under the physics they were made with)
    session = SimSession(SimConfig(category=states[0].category, test_state_file=state_file,
                                   bending_stiffness=states[args.indices[0]].bending_stiffness))
    rollouts = SimulatedRollouts(world_config, session.config.primitive)
    predictor = None
    if args.xpbd is not None:
        import torch

        from medor_dynamics.predictor import RolloutPredictor, make_model

        torch.set_num_threads(1)
        model = make_model("xpbd", xpbd_params_file=args.xpbd)
        if args.xpbd_param:
            model = override_xpbd(model, args.xpbd_param)
        predictor = RolloutPredictor(model)
    probes: dict[tuple[str, int], StateProbe] = {}
    start = time.perf_counter()
    with tqdm(total=len(args.pick_strategies) * len(args.indices), desc="states", unit="state") as bar:
        for strategy in args.pick_strategies:
            sampler = SamplerConfig(num_candidates=args.candidates, include_noop=False, pick_strategy=strategy,
                                    distance_range=tuple(args.distance), vertical_range=tuple(args.vertical),
                                    outward_probability=args.outward, fold_probability=args.folds)
            for index in args.indices:
                rng = np.random.default_rng([args.seed, index])
                # the drift depends on the start state only: measured with the first strategy's candidates
                probes[(strategy, index)] = probe_state(
                    session, rollouts, index, states[index].coverage_max, sampler, rng, predictor,
                    tuple(args.disc_radii), measure_drift=strategy == args.pick_strategies[0],
                    jitter=args.jitter)
                bar.update()
    session.close()
    rollouts.close()
    if args.save_outcomes:
        save_probes(args.save_outcomes, probes)
    results = {key: probe.ni for key, probe in probes.items()}
    rewards = {key: probe.rewards for key, probe in probes.items()}
    drift = [probe.drift for probe in probes.values() if probe.drift is not None]
    print(f"{states[0].category}, states {args.indices}, {args.candidates} candidates each, mujoco {overrides or 'defaults'}"
          f"{f', actions jittered {args.jitter * 1000:g} mm' if args.jitter else ''}"
          f"{' (states regenerated)' if args.regenerate else ''}, "
          f"distance {args.distance}, vertical {args.vertical}; {time.perf_counter() - start:.0f} s")
    print("start states: " + ", ".join(f"{i}: C_0/C_max {states[i].coverage_0 / states[i].coverage_max:.3f} "
                                       f"(C_max {states[i].coverage_max * 1e4:.0f} cm^2)" for i in args.indices))
    if drift:
        overridden = f" ({' '.join(args.xpbd_param)})" if args.xpbd_param else ""
        print(f"XPBD no-op drift: mean {1000 * np.mean(np.concatenate(drift)):.1f} mm a vertex, largest "
              f"{1000 * max(d.max() for d in drift):.0f} mm{overridden}")
    names = list(rewards[(args.pick_strategies[0], args.indices[0])])
    print("| pick | mean NI | improves | best NI | best-5 mean | "
          + " | ".join(f"NI of {n}'s pick (rho)" for n in names) + " |")
    print("|---|---|---|---|---|" + "---|" * len(names))
    for strategy in args.pick_strategies:
        ni = [results[(strategy, i)] for i in args.indices]
        best = [np.max(x) for x in ni]
        top5 = [np.sort(x)[-5:].mean() for x in ni]
        chosen = {n: np.mean([results[(strategy, i)][np.argmax(rewards[(strategy, i)][n])] for i in args.indices])
                  for n in names}
        rho = {n: np.mean([spearmanr(rewards[(strategy, i)][n], results[(strategy, i)]).statistic
                           for i in args.indices]) for n in names}
        print(f"| {strategy} | {np.mean(np.concatenate(ni)):+.3f} | {np.mean(np.concatenate(ni) > 0.01):.0%} | "
              f"{np.mean(best):+.3f} | {np.mean(top5):+.3f} | "
              + " | ".join(f"{chosen[n]:+.3f} ({rho[n]:.2f})" for n in names) + " |")
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"args": vars(args), "ni": {f"{s}/{i}": v.tolist() for (s, i), v in results.items()},
                       "rewards": {f"{s}/{i}": {n: r.tolist() for n, r in v.items()} for (s, i), v in rewards.items()}},
                      out)


if __name__ == "__main__":
    main()
