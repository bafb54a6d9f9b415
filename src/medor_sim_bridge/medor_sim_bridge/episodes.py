"""Episode initial states, flat coverage C_max, canonical goal sets and saved test-state sets.

Protocol (paper and MEDOR's SoftGym fork, DESIGN.md section 6):

- initial state: with equal probability a random drop (the canonical pose under a random 3D
  rotation, dropped from ``drop_height``) or the flattened pose, then ``num_random_actions``
  random pick-and-places whose pick points are Harris corners of the cloth mask (OpenCV) 90% of
  the time and uniform cloth pixels otherwise, pick-to-place distance uniform in [25, 150] pixels
  of the 200 x 200 model image (0.067-0.40 m at 45 degrees and 0.65 m; counted in the reference
  code's 720 px image, 0.019-0.11 m, the crumpled states kept C_0 / C_max near 0.8, too flat for
  the 0.7 test-state filter), random horizontal direction, place ``place_lift`` above the pick and
  inside the workspace; the cloth settled until at rest (``settle_until_rest``) and recentred in
  the workspace;
- flattened pose: the canonical pose laid front up (its top towards +y) and dropped at 10 g
  (paper); C_max is its coverage;
- canonical goal set: the canonical pose rotated about its vertical axis by k 360 / order
  (Table 6), laid down and dropped at 10 g (ref code: 20 g, which pushes MuJoCo's soft contacts
  2 cm into the table);
- flattening test states keep C_0 / C_max < 0.7 (ref code), from random drops (the flattened
  pose with random pulls passes that filter once in six attempts);
- coverage, for C_0, C_t and C_max alike, is ``medor_core.metrics.projected_area`` of the sim mesh:
  the table area its triangles cover seen from above (README: "Coverage").

Test-state sets are generated once per (category, task, seed) and saved (``save_test_states``),
so that every method is evaluated on the same states.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose, symmetry_yaws
from medor_core.corners import harris_corner_pixels
from medor_core.metrics import projected_area
from medor_core.raycast import render
from medor_sim_bridge.garments import DEFAULT_RESOLUTION_M, Garment, make_garment
from medor_sim_bridge.world import (
    BENDING_STIFFNESS_OF_OLDER_FILES,
    PHYSICS_OF_OLDER_FILES,
    ClothWorld,
    NothingToGrabError,
    PrimitiveParams,
    SimulationDivergedError,
    WorldConfig,
    make_world,
)


class ClothOutOfViewError(RuntimeError):
    """The camera sees no cloth (a pull took the garment out of its view): nothing to pick from."""


@dataclass(frozen=True)
class EpisodeParams:
    drop_height: float = 0.05  # m, lowest point above the table before a random drop
    drop_settle_s: float = 1.0
    flat_probability: float = 0.5
    num_random_actions: int = 3
    workspace_half_extent: float = 0.2  # m, random places stay this close to the centre
    corner_probability: float = 0.9
    pixel_distance_range: tuple[float, float] = (25.0, 150.0)
    reference_image_size: int = 200  # pixels above are of the model's 200 x 200 image (0.067-0.40 m)
    reference_fov_deg: float = 45.0
    place_lift: float = 0.03  # m above the pick point
    flatten_gravity_scale: float = 10.0  # C_max (paper)
    goal_gravity_scale: float = 10.0  # goal set (ref code: 20 g; MuJoCo's contacts let 20 g sink 2 cm)
    flatten_settle_s: float = 0.6
    max_coverage_ratio: float = 0.7  # flattening test states: C_0 / C_max below this
    max_attempts: int = 20  # per test state, to find one that passes the ratio
    # an initial state is settled until no vertex moves faster than ``rest_speed`` (checked every
    # 0.1 s, at most ``rest_max_s``) before it is recentred. Measured on the table's 10 Shirt test
    # states, loaded again and left alone 3 s: as saved before (the primitive's 0.3 s settle, then the
    # recentring, which zeroes the velocities) they moved 10.5 mm a vertex and gained NI +0.069 on
    # average with no action (two of them +0.25, +0.26); settled to 5 mm/s (3 s at most) 2.4 mm and
    # +0.012; to 2 mm/s (5 s at most; 0.9-5 s taken) 0.6 mm and +0.000
    rest_speed: float = 0.002  # m/s
    rest_max_s: float = 5.0

    @property
    def metres_per_reference_pixel(self) -> float:
        return 2 * 0.65 * math.tan(math.radians(self.reference_fov_deg) / 2) / self.reference_image_size


def drop(world: ClothWorld, positions: np.ndarray, gravity_scale: float, seconds: float,
         control_dt: float = PrimitiveParams.control_dt) -> np.ndarray:
    """Release the cloth at ``positions`` under scaled gravity; returns the settled positions."""
    world.set_positions(positions)
    world.set_gravity_scale(gravity_scale)
    try:
        world.settle(seconds, control_dt)
    finally:
        world.set_gravity_scale(1.0)
    world.settle(0.05, control_dt)
    return world.positions()


def settle_until_rest(world: ClothWorld, speed: float, max_seconds: float, interval: float = 0.1,
                      control_dt: float = PrimitiveParams.control_dt) -> float:
    """Let the cloth settle until no vertex moved faster than ``speed`` (m/s) over the last
    ``interval`` s, or for ``max_seconds``; returns the seconds settled."""
    settled, before = 0.0, world.positions()
    while settled < max_seconds - 1e-9:
        world.settle(interval, control_dt)
        settled += interval
        after = world.positions()
        if np.abs(after - before).max() <= speed * interval:
            break
        before = after
    return settled


def flattened_pose(world: ClothWorld, garment: Garment, params: EpisodeParams, yaw: float = 0.0,
                   gravity_scale: float | None = None) -> np.ndarray:
    scale = params.flatten_gravity_scale if gravity_scale is None else gravity_scale
    return drop(world, lying_pose(garment.rest_positions, yaw), scale, params.flatten_settle_s)


def folded_in_half(world: ClothWorld, flat: np.ndarray, settle_s: float = 0.3) -> np.ndarray:
    """The flat pose folded about x = its centre: the right half laid over the left, then settled.

    The right half is mirrored (x -> -x, lifted 8 mm), not turned over: right for a single-layer
    sheet, but a two-layer garment's layers then pass through each other at the fold and stay
    interlocked: pulling the top half's far corner back to its flat place, 8 cm up, gave NI -0.03 on
    a Shirt and 0.00 on Trousers, +0.60 on the sheet; after a fold made by the primitive itself the
    pull (5 cm up) gives +0.73 (Shirt) and +0.71 (Trousers). Turning the half over instead (z
    mirrored too) stretches the fold's edges past the divergence limit on garments whose flattened
    pose keeps 3-5 cm bulges. Garment episodes use ``drop`` or ``random``."""
    folded = np.asarray(flat, np.float64).copy()
    centre = (folded[:, 0].max() + folded[:, 0].min()) / 2
    right = folded[:, 0] > centre
    folded[right, 0] = 2 * centre - folded[right, 0]
    folded[right, 2] += 0.008
    world.set_positions(folded)
    world.settle(settle_s)
    return world.positions()


def goal_set(world: ClothWorld, garment: Garment, params: EpisodeParams) -> np.ndarray:
    """(order, V, 3) float32 canonical goals, one per symmetry rotation."""
    return np.stack([flattened_pose(world, garment, params, yaw, params.goal_gravity_scale)
                     for yaw in symmetry_yaws(garment.category)]).astype(np.float32)


def random_pick(positions: np.ndarray, mask: np.ndarray, depth: np.ndarray, camera: PinholeCamera,
                rng: np.random.Generator, corner_probability: float) -> np.ndarray:
    """(3,) a cloth vertex of (V, 3) ``positions``: the one nearest the back-projection of a Harris
    corner of the cloth ``mask`` (probability ``corner_probability``) or of a uniform cloth pixel.
    Raises ``ClothOutOfViewError`` when the mask is empty."""
    if not np.any(mask):
        raise ClothOutOfViewError("the camera sees no cloth: no pixel to pick")
    corners = harris_corner_pixels(mask)
    pool = corners if len(corners) and rng.random() < corner_probability else np.argwhere(mask)
    row, column = pool[rng.integers(len(pool))]
    single = np.full(depth.shape, np.nan, np.float32)
    single[row, column] = depth[row, column]
    point, _ = camera.back_project(single)
    return positions[np.argmin(np.linalg.norm(positions - point[0], axis=1))]


def random_action(world: ClothWorld, camera: PinholeCamera, rng: np.random.Generator,
                  params: EpisodeParams) -> tuple[np.ndarray, np.ndarray]:
    """A random pick (``random_pick``) and a place point in the table plane (protocol above)."""
    positions = world.positions()
    frame = render(camera, positions, world.garment.faces)
    pick = random_pick(positions, frame.mask, frame.depth, camera, rng, params.corner_probability)
    distance = rng.uniform(*params.pixel_distance_range) * params.metres_per_reference_pixel
    angle = rng.uniform(0, 2 * math.pi)
    place = pick + np.array([distance * math.cos(angle), distance * math.sin(angle), params.place_lift])
    place[:2] = np.clip(place[:2], -params.workspace_half_extent, params.workspace_half_extent)
    return pick, place


def random_initial_state(world: ClothWorld, garment: Garment, camera: PinholeCamera, rng: np.random.Generator,
                         params: EpisodeParams, primitive: PrimitiveParams = PrimitiveParams(),
                         flat_pose: np.ndarray | None = None) -> np.ndarray:
    """Bring ``garment`` (loaded unless the world holds it already) to a random initial state
    (protocol above); returns the positions."""
    if world.garment is not garment:
        world.load(garment)
    if rng.random() < params.flat_probability:
        start = flat_pose if flat_pose is not None else flattened_pose(world, garment, params)
        world.set_positions(start)
    else:
        rotated = Rotation.random(random_state=int(rng.integers(2**31))).apply(garment.rest_positions.astype(float))
        rotated[:, :2] -= rotated[:, :2].mean(axis=0)
        rotated[:, 2] += params.drop_height - rotated[:, 2].min()
        drop(world, rotated, 1.0, params.drop_settle_s, primitive.control_dt)
    for _ in range(params.num_random_actions):
        pick, place = random_action(world, camera, rng, params)
        try:
            world.pick_and_place(pick, place, primitive)
        except NothingToGrabError:
            continue
    settle_until_rest(world, params.rest_speed, params.rest_max_s, control_dt=primitive.control_dt)
    # slide the cloth back to the centre of the workspace (a rigid shift in the table plane, at rest),
    # so that drops and drags never leave it half outside the camera's view
    positions = world.positions()
    positions[:, :2] -= (positions[:, :2].max(axis=0) + positions[:, :2].min(axis=0)) / 2
    world.set_positions(positions)
    return positions


GARMENT_SEEDS_PER_TEST_SEED = 100_000  # garment seed = test seed * this + state index


@dataclass(frozen=True, eq=False)
class TestState:
    """A saved initial state. positions: (V, 3) float32; goals: (order, V, 3) float32."""

    __test__ = False  # not a pytest class

    category: str
    garment_seed: int
    resolution: float
    positions: np.ndarray
    coverage_0: float
    coverage_max: float
    goals: np.ndarray
    bending_stiffness: float = BENDING_STIFFNESS_OF_OLDER_FILES  # MuJoCo bending springs of the world that made it, N/m
    bending_rigidity: float = PHYSICS_OF_OLDER_FILES["bending_rigidity"]  # its MuJoCo linear bending, N m

    def garment(self) -> Garment:
        return make_garment(self.category, self.garment_seed, self.resolution)


class TestStateNotFoundError(RuntimeError):
    """A state index of a spec yields no test state (deterministic: trying it again fails again)."""


@dataclass(frozen=True)
class TestStateSpec:
    """Which test states to generate."""

    __test__ = False  # not a pytest class
    category: str
    task: str
    count: int
    seed: int = 0
    resolution: float = DEFAULT_RESOLUTION_M
    params: EpisodeParams = field(default_factory=EpisodeParams)
    max_skipped: int | None = None  # indices that yield no state passed over for later ones (None: count)

    @property
    def skip_limit(self) -> int:
        return self.count if self.max_skipped is None else self.max_skipped

    def garment_seed(self, index: int) -> int:
        """The garment seed of state ``index``."""
        return self.seed * GARMENT_SEEDS_PER_TEST_SEED + index

    @staticmethod
    def split_garment_seed(garment_seed: int) -> tuple[int, int]:
        """(test seed, state index) of a saved state's garment seed: the inverse of ``garment_seed``."""
        return divmod(garment_seed, GARMENT_SEEDS_PER_TEST_SEED)


def generate_test_state(world: ClothWorld, camera: PinholeCamera, spec: TestStateSpec, index: int,
                        primitive: PrimitiveParams = PrimitiveParams()) -> TestState:
    """Test state ``index`` of ``spec`` (garment ``spec.garment_seed(index)``), deterministic."""
    garment_seed = spec.garment_seed(index)
    garment = make_garment(spec.category, garment_seed, spec.resolution)
    world.load(garment)
    try:
        goals = goal_set(world, garment, spec.params)
    except SimulationDivergedError as error:  # no goals, so no state of this index (deterministic)
        raise TestStateNotFoundError(f"{spec.category} state {index}: the simulator diverged making its goal set "
                                     f"(garment seed {garment_seed}: {error})") from None
    coverage_max = projected_area(goals[0], garment.faces)
    rng = np.random.default_rng([spec.seed, index])
    params = spec.params
    if spec.task == "flattening":  # a random drop: the flattened pose + random pulls rarely leaves C_0 / C_max
        params = replace(params, flat_probability=0.0)  # below 0.7 (measured: 1 in 6 attempts; drops 5 in 6)
    for _ in range(spec.params.max_attempts):
        try:
            positions = random_initial_state(world, garment, camera, rng, params, primitive, goals[0])
        except ClothOutOfViewError:
            continue  # a random pull took the garment out of view: the next attempt
        except SimulationDivergedError:  # the simulator blew up in this attempt: the next, in a fresh world
            world.load(garment)
            continue
        coverage_0 = projected_area(positions, garment.faces)
        if spec.task != "flattening" or coverage_0 < spec.params.max_coverage_ratio * coverage_max:
            return TestState(spec.category, garment_seed, spec.resolution, positions.astype(np.float32),
                             float(coverage_0), float(coverage_max), goals, float(world.bending_stiffness),
                             float(world.bending_rigidity))
    raise TestStateNotFoundError(f"{spec.category} state {index}: no initial state with C_0 / C_max < "
                                 f"{spec.params.max_coverage_ratio} in {spec.params.max_attempts} attempts")


_worker_world: tuple[WorldConfig, ClothWorld] | None = None  # one world per pool process, reused


def _indexed_test_state_in_worker(job: tuple) -> tuple[int, TestState | None, str]:
    """(index, ``generate_test_state`` or None, why not) in a pool process (module level, so that the
    pool can pickle it; the reason travels as text, not as an exception, to come back whole)."""
    global _worker_world
    world_config, camera, spec, primitive, index = job
    if _worker_world is None or _worker_world[0] != world_config:
        if _worker_world is not None:
            _worker_world[1].close()
        _worker_world = (world_config, make_world(world_config))
    return _attempt(_worker_world[1], camera, spec, index, primitive)


def _attempt(world: ClothWorld, camera: PinholeCamera, spec: TestStateSpec, index: int,
             primitive: PrimitiveParams) -> tuple[int, TestState | None, str]:
    """(index, ``generate_test_state`` or None, why not): one index's answer, in this process or a pool's."""
    try:
        return index, generate_test_state(world, camera, spec, index, primitive), ""
    except TestStateNotFoundError as error:
        return index, None, str(error)


def _kept_identity(world_config: WorldConfig, spec: TestStateSpec, index: int) -> dict:
    """What a kept state or skip of ``keep_dir`` must match to be taken again."""
    return {"category": spec.category, "task": spec.task, "garment_seed": spec.garment_seed(index),
            "resolution": spec.resolution, "bending_stiffness": world_config.bending_stiffness,
            "bending_rigidity": world_config.bending_rigidity}


def make_test_states_in_parallel(world_config: WorldConfig, camera: PinholeCamera, spec: TestStateSpec,
                                 workers: int = 1, primitive: PrimitiveParams = PrimitiveParams(),
                                 progress: str | None = None, keep_dir: str | Path | None = None) -> list[TestState]:
    """The ``spec.count`` states of ``spec``: those of the first ``spec.count`` indices that yield one,
    in index order, made by ``workers`` processes with a world each.

    State ``i`` depends on ``(spec, i)`` alone, so any number of workers makes the same states; under
    the bending springs a flattening state takes minutes to find (the C_0 / C_max filter), which is
    why they are spread. An index that yields no state (``TestStateNotFoundError``) is passed over,
    said on stderr, and the next unused index is tried in its place; each state keeps its own index
    in its garment seed. More than ``spec.skip_limit`` such indices raise TestStateNotFoundError
    (naming the last one) and stop the other workers. ``keep_dir``: each state found, and each index
    passed over, is saved there (``state-<i>.npz``, ``skipped-<i>.json``) as soon as it is, and a later
    call takes it from there instead of trying it again (those of another seed, task, resolution or
    bending there are tried again). ``progress``: a tqdm label, or None."""
    import multiprocessing
    import queue

    from tqdm import tqdm

    found_states: dict[int, TestState] = {}
    skipped: dict[int, str] = {}
    kept = Path(keep_dir) if keep_dir is not None else None
    if kept is not None:
        kept.mkdir(parents=True, exist_ok=True)
        for path in kept.glob("state-*.npz"):
            index = int(path.stem.split("-")[1])
            state = load_test_states(path)[0]
            if (state.category, state.garment_seed, state.resolution, state.bending_stiffness,
                    state.bending_rigidity) == tuple(_kept_identity(world_config, spec, index)[k] for k in
                                                     ("category", "garment_seed", "resolution", "bending_stiffness",
                                                      "bending_rigidity")):
                found_states[index] = state
        for path in kept.glob("skipped-*.json"):
            record = json.loads(path.read_text())
            index = int(path.stem.split("-")[1])
            if record.get("identity") == _kept_identity(world_config, spec, index):
                skipped[index] = record["reason"]

    bar = tqdm(total=spec.count, desc=progress, unit="state", disable=progress is None)

    def wanted() -> list[int]:
        """Indices still to try: those of the first count states not yet known, given what is known."""
        todo, index, have = [], 0, 0
        while have + len(todo) < spec.count:
            if index in found_states:
                have += 1
            elif index not in skipped:
                todo.append(index)
            index += 1
        return todo

    def record(index: int, state: TestState | None, reason: str) -> None:
        if state is not None:
            found_states[index] = state
            if kept is not None:
                save_test_states(kept / f"state-{index}.npz", [state])
            bar.update()
            return
        skipped[index] = reason
        tqdm.write(f"test state {index} passed over ({reason}); the next unused index takes its place",
                   file=sys.stderr)
        if kept is not None:
            _write_atomically(kept / f"skipped-{index}.json",
                              json.dumps({"identity": _kept_identity(world_config, spec, index), "reason": reason}))
        if len(skipped) > spec.skip_limit:
            raise TestStateNotFoundError(f"{reason} ({len(skipped)} indices of {spec.category} {spec.task} seed "
                                         f"{spec.seed} yield no state, more than {spec.skip_limit})")

    def known_first_states() -> list[TestState]:
        return [found_states[i] for i in sorted(found_states)][:spec.count]

    try:
        if len(skipped) > spec.skip_limit:
            raise TestStateNotFoundError(f"{len(skipped)} indices of {spec.category} {spec.task} seed {spec.seed} "
                                         f"yield no state (kept in {kept}), more than {spec.skip_limit}")
        todo = wanted()
        bar.update(spec.count - len(todo))
        if workers <= 1 or len(todo) <= 1:
            world = None
            try:
                while todo:
                    if world is None:
                        world = make_world(world_config)
                    record(*_attempt(world, camera, spec, todo[0], primitive))
                    todo = wanted()
            finally:
                if world is not None:
                    world.close()
            return known_first_states()
        # spawn, not fork: the parent may hold ROS or torch threads
        pool = multiprocessing.get_context("spawn").Pool(min(workers, len(todo)))
        answers: queue.Queue = queue.Queue()
        running: set[int] = set()
        try:
            while True:
                for index in wanted():
                    if index not in running:
                        running.add(index)
                        pool.apply_async(_indexed_test_state_in_worker,
                                         ((world_config, camera, spec, primitive, index),),
                                         callback=answers.put, error_callback=answers.put)
                if not running:
                    break
                answer = answers.get()
                if isinstance(answer, BaseException):  # not a state that cannot be found: a bug, raised as is
                    raise answer
                index, state, reason = answer
                running.discard(index)
                record(index, state, reason)
        except BaseException:
            pool.terminate()  # each other state is minutes of work: stop them now rather than at exit
            raise
        else:
            pool.close()
        finally:
            pool.join()
        return known_first_states()
    finally:
        bar.close()


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_test_states(path: str | Path, states: list[TestState]) -> None:
    """Write atomically to ``path`` (.npz)."""
    path = Path(path)
    arrays = {}
    meta = []
    for i, state in enumerate(states):
        arrays[f"positions_{i}"] = state.positions
        arrays[f"goals_{i}"] = state.goals
        meta.append({"category": state.category, "garment_seed": state.garment_seed, "resolution": state.resolution,
                     "coverage_0": state.coverage_0, "coverage_max": state.coverage_max,
                     "bending_stiffness": state.bending_stiffness, "bending_rigidity": state.bending_rigidity})
    arrays["meta"] = np.array(json.dumps(meta))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def physics_mismatch(path: str | Path, states: list[TestState], bending_stiffness: float,
                     bending_rigidity: float = 0.0) -> str | None:
    """Why ``states`` (loaded from ``path``) cannot start episodes in a simulator with MuJoCo bending
    springs of ``bending_stiffness`` N/m and linear bending of ``bending_rigidity`` N m (states made
    under other physics are not at rest there); None if they can."""
    for name, ours in (("bending_stiffness", bending_stiffness), ("bending_rigidity", bending_rigidity)):
        theirs = sorted({getattr(state, name) for state in states})
        if theirs not in ([], [ours]):
            return (f"{path}: test states made with {name} {', '.join(f'{k:g}' for k in theirs)}, this "
                    f"simulator has {ours:g} (they would not be at rest in it)")
    return None


def load_test_states(path: str | Path) -> list[TestState]:
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        return [TestState(m["category"], m["garment_seed"], m["resolution"], data[f"positions_{i}"],
                          m["coverage_0"], m["coverage_max"], data[f"goals_{i}"],
                          **{name: m.get(name, older) for name, older in PHYSICS_OF_OLDER_FILES.items()})
                for i, m in enumerate(meta)]


def main(argv: list[str] | None = None) -> int:
    """``medor-test-states``: generate a seeded test-state set once and save it for every method."""
    import argparse
    import shutil
    import sys

    from medor_core.types import CATEGORIES, TASKS
    from medor_sim_bridge.world import DEFAULT_BENDING_STIFFNESS

    parser = argparse.ArgumentParser(description=main.__doc__.strip("`").split(": ", 1)[1])
    parser.add_argument("--category", required=True, choices=CATEGORIES)
    parser.add_argument("--task", default="flattening", choices=TASKS)
    parser.add_argument("--count", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION_M)
    parser.add_argument("--backend", default="mujoco", choices=("mujoco", "pybullet"))
    parser.add_argument("--bending-stiffness", type=float, default=DEFAULT_BENDING_STIFFNESS,
                        help="MuJoCo bending springs, N/m (0 = none)")
    parser.add_argument("--bending-rigidity", type=float, default=0.0,
                        help="MuJoCo linear bending, N m (0 = off; MujocoParams.bending_rigidity)")
    parser.add_argument("--out", required=True, help=".npz file (written atomically)")
    parser.add_argument("--workers", type=int, default=1, help="processes making states (the same states)")
    args = parser.parse_args(argv)
    spec = TestStateSpec(args.category, args.task, args.count, args.seed, args.resolution)
    out = Path(args.out)
    kept = out.with_name(out.stem + ".found")  # the states found so far, kept through a failure (as medor-eval)
    try:
        states = make_test_states_in_parallel(WorldConfig.with_bending(args.backend, args.bending_stiffness,
                                                                       args.bending_rigidity),
                                              PinholeCamera.top_down(), spec, args.workers, progress="test states",
                                              keep_dir=kept)
    except RuntimeError as error:  # more state indices that yield no state than --count
        print(f"medor-test-states: error: {error}; the states found are kept in {kept}: run again with a smaller "
              "--count or another --seed", file=sys.stderr)
        return 2
    except ValueError as error:  # physics the world refuses (a bending_rigidity beyond its stable range)
        print(f"medor-test-states: error: {error}", file=sys.stderr)
        return 2
    save_test_states(out, states)
    shutil.rmtree(kept, ignore_errors=True)
    ratios = [s.coverage_0 / s.coverage_max for s in states]
    print(f"medor-test-states: {len(states)} {args.category} {args.task} states in {args.out}, "
          f"C_0 / C_max {np.mean(ratios):.2f} +- {np.std(ratios):.2f}")
    return 0
