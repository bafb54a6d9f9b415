"""Benchmark: both cloth backends side by side over random pick-and-places on two-layer garments.

Per backend and category (garment seed 0 at the default resolution, dropped in a random pose):
wall seconds per pick-and-place, physics steps per second, divergences, pick-and-places with a
layer crossing (quality.CrossingDetector at every 0.01 s control step), stretch at rest (max edge
length / rest length after the settle), and determinism (the first actions replayed in a fresh
world give bit-identical positions). Then collection throughput (trajectories per hour per worker).

Usage: ``.venv/bin/python bench/bench_sim.py [--trials 50] [--backends mujoco pybullet] [--json out.json]
[--mujoco bending_stiffness=1.0]`` (``--mujoco NAME=VALUE`` overrides ``MujocoParams`` fields)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time

import numpy as np
from tqdm import tqdm

from medor_core.camera import PinholeCamera
from medor_core.types import CATEGORIES
from medor_sim_bridge.collect import CollectConfig, collect
from medor_sim_bridge.episodes import EpisodeParams, random_initial_state
from medor_sim_bridge.garments import DEFAULT_RESOLUTION_M, make_garment
from medor_sim_bridge.quality import CrossingDetector
from medor_sim_bridge.world import (BACKENDS, MujocoParams, PrimitiveParams, SimulationDivergedError, WorldConfig,
                                    make_world, mujoco_overrides)

PRIMITIVE = PrimitiveParams()
DROP = EpisodeParams(flat_probability=0.0, num_random_actions=0)
MUJOCO = MujocoParams()  # replaced by --mujoco overrides


def parse_overrides(items: list[str]) -> dict:
    try:
        return mujoco_overrides(items)
    except ValueError as error:
        raise SystemExit(f"--mujoco {error}") from None


def random_actions(rng: np.random.Generator, count: int) -> list[tuple[float, np.ndarray]]:
    """(vertex fraction, offset) pairs in the planner's distribution (DESIGN.md section 9)."""
    actions = []
    for _ in range(count):
        direction = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.0, 0.5)])
        actions.append((rng.random(), direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.2)))
    return actions


def start_state(backend: str, category: str, resolution: float):
    garment = make_garment(category, 0, resolution)
    world = make_world(WorldConfig(backend=backend, mujoco=MUJOCO))
    positions = random_initial_state(world, garment, PinholeCamera.top_down(), np.random.default_rng(0), DROP,
                                     PRIMITIVE)
    return garment, world, positions


def run_case(backend: str, category: str, trials: int, resolution: float) -> dict:
    garment, world, start = start_state(backend, category, resolution)
    detector = CrossingDetector(garment.faces, garment.num_vertices, radius=1.5 * resolution)
    actions = random_actions(np.random.default_rng(1), trials)
    steps_per_action = (PRIMITIVE.move_steps + PRIMITIVE.settle_steps) * round(PRIMITIVE.control_dt / world.timestep)
    walls, stretches, crossings, divergences = [], [], [], 0
    for fraction, offset in tqdm(actions, desc=f"{backend} {category}", leave=False):
        positions = world.positions()
        pick = positions[int(fraction * len(positions))]
        crossed: set[int] = set()
        previous = [positions]

        def on_step(_step, _total, _picker):
            current = world.positions()
            crossed.update(detector.crossings(previous[0], current).tolist())
            previous[0] = current

        begin = time.perf_counter()
        try:
            world.pick_and_place(pick, pick + offset, PRIMITIVE, on_step)
        except SimulationDivergedError:
            divergences += 1
            world.load(garment, start)
            continue
        walls.append(time.perf_counter() - begin)
        stretches.append(float(world.edge_stretch().max()))
        crossings.append(len(crossed))
    deterministic = replay_is_identical(backend, category, resolution, actions[:3])
    world.close()
    walls = np.array(walls)
    return {"backend": backend, "category": category, "vertices": garment.num_vertices, "trials": trials,
            "wall_s_per_pnp_mean": float(walls.mean()) if len(walls) else None,
            "wall_s_per_pnp_max": float(walls.max()) if len(walls) else None,
            "steps_per_s": float(steps_per_action / walls.mean()) if len(walls) else None,
            "divergences": divergences, "pnp_with_crossing": int(np.count_nonzero(crossings)),
            "crossing_vertices": int(np.sum(crossings)),
            "rest_stretch_max": float(np.max(stretches)) if stretches else None,
            "rest_stretch_median": float(np.median(stretches)) if stretches else None,
            "deterministic": deterministic}


def replay_is_identical(backend: str, category: str, resolution: float, actions) -> bool:
    finals = []
    for _ in range(2):
        _, world, _ = start_state(backend, category, resolution)
        try:
            for fraction, offset in actions:
                positions = world.positions()
                pick = positions[int(fraction * len(positions))]
                world.pick_and_place(pick, pick + offset, PRIMITIVE)
            finals.append(world.positions())
        except SimulationDivergedError:
            finals.append(None)
        world.close()
    return finals[0] is not None and finals[1] is not None and np.array_equal(finals[0], finals[1])


def collection_throughput(trajectories: int) -> dict:
    config = CollectConfig(categories=("Trousers",), trajectories=trajectories, shard_size=1)
    with tempfile.TemporaryDirectory() as out:
        begin = time.perf_counter()
        collect(out, config, workers=1, progress=False)
        seconds = time.perf_counter() - begin
    return {"trajectories": trajectories, "seconds": seconds, "trajectories_per_hour_per_worker": 3600 * trajectories / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=50, help="pick-and-places per backend and category")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--categories", nargs="+", default=list(CATEGORIES), choices=CATEGORIES)
    parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION_M)
    parser.add_argument("--collection-trajectories", type=int, default=3, help="0 skips the throughput run")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--mujoco", nargs="*", default=[], metavar="NAME=VALUE", help="MujocoParams overrides")
    args = parser.parse_args()
    global MUJOCO
    MUJOCO = dataclasses.replace(MujocoParams(), **parse_overrides(args.mujoco))
    rows = [run_case(b, c, args.trials, args.resolution) for c in args.categories for b in args.backends]
    header = ("backend", "category", "V", "s/PnP", "max s", "steps/s", "diverged", "PnP crossing", "stretch max",
              "stretch med", "deterministic")
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    for r in rows:
        print(f"| {r['backend']} | {r['category']} | {r['vertices']} | {fmt(r['wall_s_per_pnp_mean'], '.2f')} | "
              f"{fmt(r['wall_s_per_pnp_max'], '.2f')} | {fmt(r['steps_per_s'], '.0f')} | {r['divergences']}/{r['trials']} | "
              f"{r['pnp_with_crossing']}/{r['trials']} | {fmt(r['rest_stretch_max'], '.3f')} | "
              f"{fmt(r['rest_stretch_median'], '.3f')} | {r['deterministic']} |")
    result = {"cases": rows}
    if args.collection_trajectories:
        result["collection"] = collection_throughput(args.collection_trajectories)
        c = result["collection"]
        print(f"\ncollection (Trousers, length 5, default settings, 1 worker): {c['trajectories']} trajectories in "
              f"{c['seconds']:.0f} s = {c['trajectories_per_hour_per_worker']:.0f} trajectories / hour / worker")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(result, file, indent=1)


if __name__ == "__main__":
    main()
