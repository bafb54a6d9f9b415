"""Plot the fold edges the sampler finds on saved test states, and some fold picks on each.

For each chosen test state, the ground-truth planning mesh is rendered as the planner's sampler
renders it; the figure shows its depth, the fold-edge pixels (``medor_core.corners.fold_edge_pixels``:
the upper side of a layer's free edge lying on other cloth) in red and ``--picks`` candidates drawn
with ``fold_probability`` 1 (each pick pulled back over its layer) as white arrows from pick to place.

Usage: .venv/bin/python bench/plot_fold_edges.py --states runs/t31/trousers-31.npz
[--indices 0 1 2 3] [--picks 12] --out docs/images/fold-edges-trousers.png
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from medor_core.corners import fold_edge_pixels  # noqa: E402
from medor_core.raycast import render  # noqa: E402
from medor_core.types import EpisodeRequest  # noqa: E402
from medor_planner.sampler import SamplerConfig, sample_actions  # noqa: E402
from medor_sim_bridge.episodes import load_test_states  # noqa: E402
from medor_sim_bridge.sim_session import SimConfig, SimSession  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="a flattening test-state file (medor-test-states)")
    parser.add_argument("--indices", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--picks", type=int, default=12, help="fold picks drawn per state")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args()
    states = load_test_states(args.states)
    session = SimSession(SimConfig(category=states[0].category, test_state_file=args.states,
                                   bending_stiffness=states[args.indices[0]].bending_stiffness))
    figure, axes = plt.subplots(1, len(args.indices), figsize=(4 * len(args.indices), 4.4), squeeze=False)
    try:
        for axis, index in zip(axes[0], args.indices):
            session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=index))
            mesh = session.observe().cloth
            frame = render(session.camera, mesh.positions, mesh.faces, table=False)
            pixels, _ = fold_edge_pixels(frame.mask, frame.depth)
            axis.imshow(np.where(frame.mask, frame.depth, np.nan), cmap="viridis")
            axis.scatter(pixels[:, 1], pixels[:, 0], s=1, c="red")
            candidates = sample_actions(mesh, session.camera, np.random.default_rng(index), SamplerConfig(
                num_candidates=args.picks, include_noop=False, fold_probability=1.0))
            for pick, place in zip(candidates.picks, candidates.places):
                (start, end), _ = session.camera.project(np.stack([pick, place]))
                axis.annotate("", xy=end, xytext=start, arrowprops=dict(arrowstyle="->", color="white", lw=1))
            axis.set_title(f"state {index}: {len(pixels)} fold-edge pixels", fontsize=10)
            axis.axis("off")
    finally:
        session.close()
    figure.suptitle(f"Fold edges (red) of {states[0].category} test states and {args.picks} fold picks each, "
                    "pulled back over their layer (white)", y=0.99)
    figure.tight_layout(rect=(0, 0, 1, 0.93))
    figure.savefig(args.out, dpi=80)
    print(f"plot_fold_edges: {args.out}")


if __name__ == "__main__":
    main()
