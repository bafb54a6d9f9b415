"""The ``mujoco`` dynamics model: every candidate executed by MuJoCo flex cloth on the planning mesh.

XPBD and the learned GNN rank the candidates of a stiff crumpled garment no better than chance
(``docs/planning.md``). This model runs the simulator's own physics (``medor_core.cloth_physics``:
flex stretch equalities, bending springs, self-collision, the same picker and primitive) on the
mesh the planner plans on, one candidate at a time in a freshly loaded world, as
``SimulatedRollouts`` does on the simulator's dense mesh. It needs no weights and no simulator
state: only the request's ``ClothMesh`` (positions, faces, rest pose).

Two choices make a planning mesh a cloth at rest, measured on the 6 Shirt tuning states of
``make xpbd-ranking`` (mean no-op drift over 0.8 s; Spearman rho of the ``area`` reward against
the simulated NI of 40 candidates each):

- **layers from the rest pose** (``ClothBody.from_mesh``): a garment's rest pose has its front
  layer at +y and its back layer at -y, sewn at y = 0, so ``layer = sign(rest y)`` (0 within
  ``seam_tolerance``); the bending springs then skip the seams as the simulator's do. Bending
  springs across the seams, resting unfolded flat, push the sewn layers apart: drift 20-91 mm a
  vertex, rho -0.10. On the Oracle's planning meshes the derived layers equal the simulator's;
- **stretch at rest in the start pose** (``edge_rest="start"``): each flex edge rests at its
  length in the start state. A planning edge spans a curved stretch of the dense cloth, so its
  chord is shorter than its rest length, and the stretch equalities would push the cloth out:
  with the rest pose's lengths drift 15-58 mm, rho +0.14; with the start's, 3-10 mm (one state
  51), rho +0.30. The bending springs keep their flat rest lengths, so the energy a crumpled
  garment stores (and releases when it lands open) stays.

Cost: one simulated pick-and-place per candidate (0.3-0.5 s for a 120-200-vertex Shirt planning
mesh on one core), so it is meant for tens of candidates, not 500 (``max_candidates``). With
``workers`` > 1 the candidates are shared among that many threads, each with a MuJoCo world of its
own: MuJoCo's Python bindings release the GIL in ``mj_step``, where the time goes. Each candidate
starts from a freshly loaded world, so the result does not depend on ``workers``.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields

import numpy as np

from medor_core.cloth_physics import (
    MujocoClothWorld,
    MujocoParams,
    NothingToGrabError,
    PrimitiveParams,
    SimulationDivergedError,
)
from medor_core.types import ClothMesh, InvalidDataError, RequestRefusedError, RolloutRequest, RolloutResult

EDGE_REST = ("start", "rest")
#: The model's physics timestep, s (the simulator's is 0.002): on the 6 tuning states ``area`` rho
#: +0.25 against +0.31 and the NI of its pick +0.61 against +0.28, at 0.50 s a candidate against
#: 0.92 (``bench/rank_dynamics.py --model mujoco --mujoco timestep=0.002``); Newton converges within
#: 30 iterations at either.
MODEL_TIMESTEP_S = 0.004
#: |rest y| below this is a seam vertex (m): the simulator's garments have their seams at y = 0.
SEAM_TOLERANCE_M = 1e-3


@dataclass(frozen=True, eq=False)
class ClothBody:
    """A planning mesh as a cloth for ``MujocoClothWorld`` (a ``cloth_physics.ClothPattern``).

    rest_positions: (V, 3) float64, the rest (as-worn) pose; faces: (F, 3) int64; layer: (V,) int8,
    +1 front, -1 back, 0 on a seam; vertices: (V,) int64, the mesh vertex of each body vertex. Only
    the vertices of some face are in the body: MuJoCo's mesh loader drops the others (perception's
    planning meshes have a few, where voxel clustering collapsed all their faces), and a grasp of a
    dropped one would name a body that does not exist."""

    rest_positions: np.ndarray
    faces: np.ndarray
    layer: np.ndarray
    vertices: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.rest_positions.shape[0])

    @classmethod
    def from_mesh(cls, mesh: ClothMesh, seam_tolerance: float = SEAM_TOLERANCE_M) -> ClothBody:
        """Layers from the sign of the rest pose's y (see the module docstring); a mesh without a
        rest pose uses its positions (then every vertex of a cloth lying flat is a seam vertex, and
        every hinge gets a spring)."""
        rest = (mesh.rest_positions if mesh.rest_positions is not None else mesh.positions).astype(np.float64)
        used, faces = np.unique(mesh.faces.astype(np.int64), return_inverse=True)
        rest = rest[used]
        y = rest[:, 1]
        layer = np.where(np.abs(y) < seam_tolerance, 0, np.sign(y)).astype(np.int8)
        return cls(rest_positions=rest, faces=faces.reshape(-1, 3), layer=layer, vertices=used)


def model_params(bending_stiffness: float = MujocoParams.bending_stiffness,
                 bending_rigidity: float = MujocoParams.bending_rigidity) -> MujocoParams:
    """The model's physics with the simulator's bending of that name (springs in N/m, linear bending
    in N m), so the model runs the cloth sim_node runs; the rest the simulator's defaults but the
    timestep (``MODEL_TIMESTEP_S``)."""
    return MujocoParams(timestep=MODEL_TIMESTEP_S, bending_stiffness=float(bending_stiffness),
                        bending_rigidity=float(bending_rigidity))


@dataclass(frozen=True)
class PhysicsModelConfig:
    """params: the cloth physics (the simulator's defaults but the timestep, ``MODEL_TIMESTEP_S``;
    ``model_params`` sets its bending as sim_node's ``bending_stiffness`` and ``bending_rigidity``);
    primitive: the pick-and-place (the executor's); edge_rest: ``start`` (stretch at rest in the
    start pose) or ``rest`` (in the rest pose); max_candidates: larger requests are refused (each
    candidate is a simulation); workers: threads simulating candidates side by side (one core each)."""

    params: MujocoParams = field(default_factory=model_params)
    primitive: PrimitiveParams = field(default_factory=PrimitiveParams)
    edge_rest: str = "start"
    seam_tolerance: float = SEAM_TOLERANCE_M
    max_candidates: int = 128
    workers: int = 1

    def __post_init__(self) -> None:
        if self.edge_rest not in EDGE_REST:
            raise ValueError(f"edge_rest: {self.edge_rest!r} is not one of {EDGE_REST}")
        if self.max_candidates < 1:
            raise ValueError(f"max_candidates: must be at least 1, got {self.max_candidates}")
        if self.workers < 1:
            raise ValueError(f"workers: must be at least 1, got {self.workers}")


@dataclass(frozen=True)
class CandidateCounts:
    """What happened to the candidates of the last request: simulated to the end, no-ops (place =
    pick, not simulated), missed (no cloth within reach: unchanged) and diverged (unchanged)."""

    simulated: int = 0
    noop: int = 0
    missed: int = 0
    diverged: int = 0


class MujocoDynamics:
    """dynamics_node's ``mujoco`` model: ``predict_request(RolloutRequest) -> RolloutResult``."""

    def __init__(self, config: PhysicsModelConfig = PhysicsModelConfig()):
        self.config = config
        self.worlds = [MujocoClothWorld(config.params) for _ in range(config.workers)]
        self.pool = ThreadPoolExecutor(config.workers, "mujoco-candidates") if config.workers > 1 else None
        self.last_counts = CandidateCounts()

    @property
    def world(self) -> MujocoClothWorld:
        """The first worker's world (the only one with ``workers`` = 1)."""
        return self.worlds[0]

    def check(self, request: RolloutRequest) -> None:
        """Raises RequestRefusedError for a request beyond ``max_candidates``."""
        if request.num_actions > self.config.max_candidates:
            raise RequestRefusedError(f"num_actions: {request.num_actions} exceeds the mujoco model's max_candidates "
                                   f"{self.config.max_candidates} (one simulated pick-and-place each)")

    def predict_request(self, request: RolloutRequest, should_stop=None) -> RolloutResult:
        """(K, N, 3) final positions. Each pick is grasped as the executor grasps it (the nearest
        cloth within reach), so ``pick_vertices`` and the model step counts of the request are not
        used (the primitive's own control steps run). ``should_stop() -> bool``, asked before each
        candidate, ends the call early with the remaining candidates unchanged (a node shutting
        down)."""
        begin = time.perf_counter()
        self.check(request)
        mesh = request.mesh
        body = ClothBody.from_mesh(mesh, self.config.seam_tolerance)
        try:  # linear bending's stable range depends on the mesh (its rest pose's edge lengths)
            self.world.check_physics(body)
        except ValueError as error:
            raise InvalidDataError(f"mesh: the mujoco model cannot run it: {error}") from None
        start = mesh.positions.astype(np.float64)[body.vertices]
        final = np.repeat(mesh.positions[None], request.num_actions, axis=0)  # a vertex in no face stays put
        picks, places = request.picks.astype(np.float64), request.places.astype(np.float64)
        status = [""] * request.num_actions  # "" = not run (stopped)
        next_candidate = iter(range(request.num_actions))
        take = threading.Lock()

        def simulate(world: MujocoClothWorld) -> None:
            """Candidates in turn until none is left, in ``world`` (one thread's own)."""
            while True:
                with take:
                    i = next(next_candidate, None)
                if i is None or (should_stop is not None and should_stop()):
                    return
                if np.array_equal(picks[i], places[i]):
                    status[i] = "noop"
                    continue
                self.load(body, start, world)
                try:
                    world.pick_and_place(picks[i], places[i], self.config.primitive)
                except NothingToGrabError:
                    status[i] = "missed"
                except SimulationDivergedError:
                    status[i] = "diverged"
                else:
                    final[i, body.vertices] = world.positions()
                    status[i] = "simulated"

        if self.pool is None:
            simulate(self.world)
        else:
            for job in [self.pool.submit(simulate, world) for world in self.worlds]:
                job.result()
        self.last_counts = CandidateCounts(**{f.name: status.count(f.name) for f in fields(CandidateCounts)})
        return RolloutResult(final_positions=final, compute_time_s=time.perf_counter() - begin)

    def load(self, body: ClothBody, positions: np.ndarray, world: MujocoClothWorld | None = None) -> None:
        """A fresh ``world`` (default: the first) at ``positions`` ((V, 3): of the body's vertices, at
        rest); with ``edge_rest`` ``start`` every flex edge rests at its length there, and the
        divergence check measures stretch against the longer of that and its rest-pose length (the
        start of a reconstructed mesh squeezes some edges to 1-2 mm, and a pick that opens them
        again was refused as diverged: 160 of the 200 candidates of 5 perceived Shirt starts)."""
        world = self.world if world is None else world
        world.load(body, positions)
        if self.config.edge_rest == "start":
            world.set_edge_rest_lengths(positions, stretch_reference=body.rest_positions)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        for world in self.worlds:
            world.close()
