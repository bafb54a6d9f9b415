"""Where a dynamics model departs from the simulator: one candidate, step by step, as a picture.

From a saved test state, the planner's sampler draws ``--candidates`` actions exactly as
``bench/probe_actions.py`` does (same seed, same order), and each ``--candidate`` chosen among them
is executed in the simulator (the planning vertices of its recorded frames, every 0.05 s) and rolled
forward by a dynamics_node model (``rollout(..., frames=True)``, the same 0.05 s steps). The figure
has two rows per candidate, simulator above model: side views along the pull (horizontal: distance
along the pick-to-place direction, vertical: height, colour: the across-pull coordinate) at the
model steps ``--steps``, and the final state from above with the pull drawn in. It prints each
candidate's mean vertex error per step, its projected area change, and at the end of the pull the
share of the cloth above the picker, its lowest vertex and its edges' stretch (the planning mesh's
edge lengths over its rest lengths).

Usage: .venv/bin/python bench/compare_rollout.py --states runs/eval-bend1/test_states/shirt-flattening.npz
--index 1 --candidate 23 3 --out docs/images/rollout-shirt-1.png [--model gnn --checkpoint models/gnn_cpu.pt]
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from medor_core.metrics import projected_area  # noqa: E402
from medor_core.topology import edge_lengths, unique_edges  # noqa: E402
from medor_core.types import EpisodeRequest  # noqa: E402
from medor_dynamics.predictor import make_model  # noqa: E402
from medor_dynamics.rollout import RolloutConfig, rollout  # noqa: E402
from medor_planner.sampler import PICK_STRATEGIES, SamplerConfig, sample_actions  # noqa: E402
from medor_sim_bridge.episodes import load_test_states  # noqa: E402
from medor_sim_bridge.sim_session import SimConfig, SimSession  # noqa: E402
from medor_sim_bridge.world import WorldConfig, make_world  # noqa: E402


def along_pull(positions: np.ndarray, pick: np.ndarray, place: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance along the horizontal pick-to-place direction from the pick, (N,) across it."""
    direction = place[:2] - pick[:2]
    direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
    offset = positions[:, :2] - pick[:2]
    return offset @ direction, offset @ np.array([-direction[1], direction[0]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="a flattening test-state file (medor-test-states, medor-eval)")
    parser.add_argument("--index", type=int, default=0, help="the test state")
    parser.add_argument("--candidates", type=int, default=40, help="as probe_actions.py --candidates")
    parser.add_argument("--pick-strategy", default="corners", choices=PICK_STRATEGIES)
    parser.add_argument("--seed", type=int, default=0, help="as probe_actions.py --seed")
    parser.add_argument("--candidate", type=int, nargs="+", required=True, help="which of the sampled candidates")
    parser.add_argument("--model", default="xpbd", choices=("xpbd", "gnn"))
    parser.add_argument("--checkpoint", default="", help="GNN checkpoint (--model gnn)")
    parser.add_argument("--xpbd-params-file", default="xpbd_calibrated.yaml",
                        help="as dynamics_node's xpbd_params_file (\"\" for the XPBD defaults)")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 5, 10, 11, 13, 16], help="model steps drawn")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args()
    torch.set_num_threads(1)
    states = load_test_states(args.states)
    if not 0 <= args.index < len(states):
        raise SystemExit(f"compare_rollout: --index {args.index}: {args.states} holds {len(states)} states")
    session = SimSession(SimConfig(category=states[args.index].category, test_state_file=args.states,
                                   bending_stiffness=states[args.index].bending_stiffness))
    reset = session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=args.index))
    if not reset.success:
        raise SystemExit(f"compare_rollout: state {args.index}: {reset.message}")
    observation = session.observe()
    planning, full = observation.cloth, observation.full
    sampler = SamplerConfig(num_candidates=args.candidates, include_noop=False, pick_strategy=args.pick_strategy)
    candidates = sample_actions(planning, session.camera, np.random.default_rng([args.seed, args.index]), sampler)
    if max(args.candidate) >= len(candidates.picks):
        raise SystemExit(f"compare_rollout: --candidate {max(args.candidate)}: only {len(candidates.picks)} sampled")
    chosen = np.asarray(args.candidate)
    model = make_model(args.model, checkpoint=args.checkpoint, xpbd_params_file=args.xpbd_params_file)
    if hasattr(model, "for_category"):
        model = model.for_category(planning.category)
    config = RolloutConfig()
    predicted = rollout(model, planning, candidates.picks[chosen], candidates.places[chosen],
                        candidates.pick_vertices[chosen], config, frames=True)  # (C, T + 1, M, 3)
    world = make_world(WorldConfig.with_bending(bending_stiffness=states[args.index].bending_stiffness))
    steps = [s for s in args.steps if s < predicted.shape[1]]
    figure, axes = plt.subplots(2 * len(chosen), len(steps) + 1, figsize=(2.6 * (len(steps) + 1), 5.2 * len(chosen)),
                                squeeze=False)
    area_0 = projected_area(planning.positions, planning.faces)
    edges = unique_edges(planning.faces)
    rest_lengths = edge_lengths(planning.rest_positions, edges)
    for row, c in enumerate(chosen):
        pick, place = candidates.picks[c], candidates.places[c]
        world.load(session.garment, full.positions)
        recorded = world.pick_and_place(pick, place, session.config.primitive)
        simulated = recorded.frames[:, session.planning.registration]  # (T + 1, M, 3)
        if simulated.shape[0] != predicted.shape[1]:
            raise SystemExit(f"compare_rollout: the simulator recorded {simulated.shape[0]} frames, the model "
                             f"{predicted.shape[1]}: the primitive and RolloutConfig disagree")
        error = np.linalg.norm(simulated - predicted[row], axis=2).mean(axis=1)
        end_of_pull = config.pull_steps
        print(f"candidate {c}: pick {np.round(pick, 3).tolist()} place {np.round(place, 3).tolist()}")
        for half, (name, frames) in enumerate((("simulator", simulated), (args.model, predicted[row]))):
            area = projected_area(frames[-1], planning.faces)
            above = (frames[end_of_pull, :, 2] > place[2] + 0.005).mean()
            held = edge_lengths(frames[end_of_pull], edges) / rest_lengths
            print(f"  {name}: area {1e4 * (area - area_0):+.0f} cm^2, {above:.0%} of the vertices above the picker "
                  f"at the end of the pull, lowest vertex then {100 * frames[end_of_pull, :, 2].min():.1f} cm, "
                  f"edge length / rest then mean {held.mean():.3f} largest {held.max():.2f}")
            line = axes[2 * row + half]
            for column, step in enumerate(steps):
                along, across = along_pull(frames[step], pick, place)
                ax = line[column]
                ax.scatter(along, frames[step, :, 2], s=3, c=across, cmap="coolwarm", vmin=-0.15, vmax=0.15)
                ax.plot([0.0, along_pull(place[None], pick, place)[0][0]], [pick[2], place[2]], "k-", lw=1)
                ax.set_xlim(-0.3, 0.4)
                ax.set_ylim(-0.01, 0.32)
                ax.set_aspect("equal")
                ax.set_title(f"{name}, step {step} ({step * model.dt:.2f} s)", fontsize=8)
            ax = line[-1]
            final = frames[-1]
            ax.tripcolor(final[:, 0], final[:, 1], planning.faces, final[:, 2], cmap="viridis", vmin=0.0, vmax=0.1)
            ax.annotate("", place[:2], pick[:2], arrowprops=dict(color="r", width=1, headwidth=5))
            ax.set_xlim(-0.45, 0.45)
            ax.set_ylim(-0.45, 0.45)
            ax.set_aspect("equal")
            ax.set_title(f"{name}, final from above (candidate {c})", fontsize=8)
        print("  mean vertex error by step (mm): " + " ".join(f"{1000 * e:.0f}" for e in error))
    world.close()
    session.close()
    figure.tight_layout()
    figure.savefig(args.out, dpi=70)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
