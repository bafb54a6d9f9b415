"""Simulated candidate sets re-based on MEDOR's reconstruction of each start: ranking from what a deployed planner sees.

``probe_actions.py --save-outcomes`` stores, per start state, the ground-truth planning mesh, the
candidates and each one's simulated NI; ``rank_dynamics.py`` then says how well a model ranks them
from that mesh (the Oracle's view). This script swaps in the mesh MEDOR's perception makes of the
same start: it resets the simulator to each set's test state, renders the depth frame, reconstructs
it with the category's shipped perception model (perception_node's defaults, fine-tuning included)
and writes the same candidates and NI with the perceived planning mesh. Each pick moves to the
perceived vertex nearest it (``pick_vertices`` too; the places stay): in the loop the planner picks
perceived vertices, and a model that grasps as the gripper does (the cloth within reach, ``mujoco``)
would find no perceived cloth within reach of many ground-truth pick points. ``--method vcd`` takes
the visible point cloud's mesh instead (the VCD-style baseline's), ``--finetune-iterations`` changes
the test-time fine-tuning. ``rank_dynamics.py --outcomes`` on the output then measures a model's
ranking from perceived meshes in seconds, where a loop evaluation of MEDOR takes tens of minutes.

Usage: ``.venv/bin/python bench/perceived_outcomes.py --outcomes runs/probe-test-shirt-outcomes.npz
--states runs/eval-bend1/test_states/shirt-flattening.npz --out runs/probe-test-shirt-perceived.npz``
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
from tqdm import tqdm

from fit_xpbd_ranking import CandidateSet, load_outcomes, save_outcomes
from medor_core.types import EpisodeRequest
from medor_perception.finetune import FinetuneConfig
from medor_perception.perception_node import configured_checkpoint
from medor_perception.point_cloud_mesh import point_cloud_mesh
from medor_perception.reconstruct import ReconstructionConfig, Reconstructor
from medor_sim_bridge.episodes import load_test_states
from medor_sim_bridge.sim_session import SimConfig, SimSession


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outcomes", required=True, help="a probe_actions.py --save-outcomes file")
    parser.add_argument("--states", required=True, help="the test-state file the probe was made from")
    parser.add_argument("--checkpoint", help="a perception model.pt (default: the shipped one of the category)")
    parser.add_argument("--method", default="medor", choices=("medor", "vcd"),
                        help="medor: the reconstruction; vcd: the visible point cloud as the mesh (perception_node's)")
    parser.add_argument("--finetune-iterations", type=int, default=FinetuneConfig.iterations,
                        help="medor: test-time fine-tuning iterations (perception_node's finetune_iterations)")
    parser.add_argument("--out", required=True, help="the re-based candidate sets (.npz, rank_dynamics.py --outcomes)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sets = load_outcomes(args.outcomes)
    with np.load(args.outcomes) as data:
        labels = json.loads(str(data["meta"]))["probes"]
    states = load_test_states(args.states)
    category = sets[0].mesh.category
    reconstruct = None
    if args.method == "medor":
        checkpoint = args.checkpoint or configured_checkpoint(category)
        if checkpoint is None:
            raise SystemExit(f"perceived_outcomes: no perception model of {category} is installed (--checkpoint)")
        config = ReconstructionConfig(finetune=FinetuneConfig(iterations=args.finetune_iterations))
        reconstruct = Reconstructor(str(checkpoint), config)
    session = SimSession(SimConfig(category=category, test_state_file=args.states,
                                   bending_stiffness=states[labels[0]["state"]].bending_stiffness))
    perceived: list[CandidateSet] = []
    for candidates, label in tqdm(list(zip(sets, labels)), desc="states", unit="state"):
        reset = session.reset(EpisodeRequest(initial_state_mode="test_set", test_state_index=label["state"]))
        if not reset.success:
            raise SystemExit(f"perceived_outcomes: state {label['state']}: {reset.message}")
        observation = session.observe()
        truth = observation.cloth.positions
        if not np.allclose(truth, candidates.mesh.positions, atol=1e-4):
            raise SystemExit(f"perceived_outcomes: state {label['state']} of {args.states} is not the start of the "
                             f"probe's set (planning mesh differs): the wrong --states?")
        if reconstruct is None:
            mesh = point_cloud_mesh(observation.depth, session.camera, category=category)
        else:
            mesh = reconstruct(observation.depth, session.camera).mesh
        distance = np.linalg.norm(mesh.positions[None].astype(np.float64) - candidates.picks[:, None], axis=2)
        nearest = distance.argmin(axis=1)
        perceived.append(dataclasses.replace(candidates, mesh=mesh, picks=mesh.positions[nearest].astype(np.float64),
                                             pick_vertices=nearest))
        unused = mesh.num_vertices - len(np.unique(mesh.faces))
        tqdm.write(f"state {label['state']}: perceived planning mesh {mesh.num_vertices} vertices ({unused} in no "
                   f"face; ground truth {len(truth)}), picks moved {1000 * distance.min(axis=1).mean():.1f} mm on "
                   f"average, lowest vertex z {1000 * mesh.positions[:, 2].min():+.1f} mm")
    session.close()
    save_outcomes(args.out, perceived, labels)
    print(f"perceived_outcomes: wrote {args.out}")


if __name__ == "__main__":
    main()
