"""Oracle dynamics: roll candidate pick-and-places forward in the simulator itself.

The evaluation's ceiling. ``SimulatedRollouts`` answers the planner's ``RolloutRequest`` the way
the dynamics model does (``RolloutResult.final_positions`` (K, M, 3) on the planning mesh), but by
executing every candidate with the real primitive in a second cloth world of its own, from the
current sim-mesh state: the running episode's world is never touched. Scoring these outcomes
separates what the learned dynamics costs from what the action space, the primitive and the
simulator allow. It is slow (one full simulated pick-and-place per candidate, see below), so it is
meant for small K (20-50).

Per candidate: the garment is loaded afresh at the given positions with zero velocities (as after
a settle), the pick-and-place runs with the primitive's parameters, and the planning-mesh positions
are read as ``sim_positions[registration]``. A pick that misses the cloth
(``NothingToGrabError``), a diverged simulation (``SimulationDivergedError``), a goal the executor
would refuse (``refused``) and an outcome it would undo (``keep`` false, e.g. out of view) all
give the unchanged positions, as executing them would; a no-op (place == pick) is not simulated.
What happened to each candidate is in ``last_stats``. ``should_stop()``, asked before each candidate
and after each control step, ends the call with ``RolloutsStopped`` (a node shutting down does not
wait for the remaining candidates: 20 Shirt candidates take about a minute).

Reload, not ``set_positions``: MuJoCo keeps solver warm starts (``qacc_warmstart``), the clock and
the picker's state in its ``MjData``; ``set_positions`` only resets the cloth's qpos and qvel, so
reusing one loaded world gives outcomes that differ from a fresh world's (measured on a Shirt at
0.018 m with the default primitive: up to 1.8 cm after one earlier candidate; the first candidate
after a load is identical). A load costs ~13 ms for a Shirt at 0.018 m against ~0.9 s for the
pick-and-place itself (~1.5 %), so every candidate is run in a freshly loaded world: bit-identical
to executing the same action in a fresh world loaded at the same state.

Not the same as executing the action in the episode's own world: that world continues from its
live state (residual velocities, warm starts), which a reload at the positions drops; the cloth is
chaotic enough for the two to differ by millimetres to centimetres.

No ROS here; ``simulated_rollouts_from_session`` reads the state of a ``SimSession``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from medor_core.types import InvalidDataError, PickPlaceAction, RolloutRequest, RolloutResult
from medor_sim_bridge.garments import Garment
from medor_sim_bridge.world import (
    NothingToGrabError,
    PrimitiveParams,
    SimulationDivergedError,
    WorldConfig,
    make_world,
)

#: What happened to a candidate (``RolloutStats.status``).
SIMULATED, NOOP, MISSED, DIVERGED, INVALID, UNDONE = "simulated", "noop", "missed", "diverged", "invalid", "undone"


@dataclass(frozen=True, eq=False)
class RolloutStats:
    """One call's account. status: (K,) one of SIMULATED, NOOP, MISSED (nothing to grab), DIVERGED,
    INVALID (refused: the executor would reject the goal), UNDONE (``keep`` rejected the outcome); candidate_s: (K,)
    wall seconds spent on each candidate (load + primitive); load_s: total seconds of world loads."""

    status: tuple[str, ...]
    candidate_s: np.ndarray
    load_s: float

    def count(self, status: str) -> int:
        return sum(s == status for s in self.status)

    @property
    def num_diverged(self) -> int:
        return self.count(DIVERGED)

    @property
    def num_simulated(self) -> int:
        """Candidates whose primitive ran (to the end or to a divergence)."""
        return self.count(SIMULATED) + self.count(DIVERGED) + self.count(UNDONE)


class RolloutsStopped(Exception):
    """``should_stop()`` said so: the call ended before its last candidate."""


class SimulatedRollouts:
    """Oracle dynamics in a world of its own. Calls are serialised (one world). ``close()`` frees it."""

    def __init__(self, world_config: WorldConfig = WorldConfig(), params: PrimitiveParams = PrimitiveParams()):
        self.world_config = world_config
        self.params = params
        self.world = make_world(world_config)
        self.last_stats: RolloutStats | None = None
        self._lock = threading.Lock()

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> SimulatedRollouts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __call__(self, garment: Garment, positions: np.ndarray, registration: np.ndarray, request: RolloutRequest,
                 refused: np.ndarray | None = None, keep=None,
                 should_stop: Callable[[], bool] | None = None) -> RolloutResult:
        """Final planning-mesh positions of every candidate of ``request``.

        positions: (V, 3) the current sim-mesh state; registration: (M,) sim-vertex index of each
        planning vertex (M must be the request mesh's vertex count). Picks and places are used as
        the executor would get them (the nearest cloth vertex within reach is grabbed);
        ``pick_vertices`` and the model step counts of the request are not used.
        ``refused`` (K,) bool (optional): candidates the executor would refuse; they are not run.
        ``keep(final_sim_positions (V, 3)) -> bool`` (optional): an outcome it rejects is undone.
        ``should_stop() -> bool`` (optional): when true before a candidate or after a control step,
        raises ``RolloutsStopped``."""
        start = time.perf_counter()
        positions = np.asarray(positions, np.float64)
        registration = np.asarray(registration, np.int64)
        if positions.shape != (garment.num_vertices, 3):
            raise InvalidDataError(f"positions: expected shape {(garment.num_vertices, 3)}, got {positions.shape}")
        if registration.ndim != 1 or (registration.size and (registration.min() < 0
                                                             or registration.max() >= garment.num_vertices)):
            raise InvalidDataError(f"registration: expected (M,) indices in [0, {garment.num_vertices})")
        if len(registration) != request.mesh.num_vertices:
            raise InvalidDataError(f"registration: {len(registration)} planning vertices, the request's mesh has "
                                   f"{request.mesh.num_vertices} (oracle rollouts need the ground-truth planning mesh)")
        unchanged = positions[registration].astype(np.float32)
        k = request.num_actions
        refused = np.zeros(k, bool) if refused is None else np.asarray(refused, bool)
        if refused.shape != (k,):
            raise InvalidDataError(f"refused: expected shape {(k,)}, got {refused.shape}")
        final = np.repeat(unchanged[None], k, axis=0)
        status, candidate_s, load_s = [], np.zeros(k), 0.0

        def check(*_step) -> None:
            if should_stop is not None and should_stop():
                raise RolloutsStopped(f"stopped after {len(status)} of {k} candidates")

        with self._lock:
            for i in range(k):
                check()
                t0 = time.perf_counter()
                pick, place = request.picks[i], request.places[i]
                if np.array_equal(pick, place):
                    status.append(NOOP)
                elif refused[i]:
                    status.append(INVALID)
                else:
                    self.world.load(garment, positions)
                    load_s += time.perf_counter() - t0
                    try:
                        self.world.pick_and_place(pick, place, self.params,
                                                  on_step=check if should_stop is not None else None)
                    except NothingToGrabError:
                        status.append(MISSED)
                    except SimulationDivergedError:
                        status.append(DIVERGED)
                    else:
                        after = self.world.positions()
                        if keep is not None and not keep(after):
                            status.append(UNDONE)
                        else:
                            final[i] = after[registration]
                            status.append(SIMULATED)
                candidate_s[i] = time.perf_counter() - t0
            self.last_stats = RolloutStats(status=tuple(status), candidate_s=candidate_s, load_s=load_s)
        return RolloutResult(final_positions=final, compute_time_s=time.perf_counter() - start)


def executor_mirror(session, request: RolloutRequest) -> tuple[np.ndarray, Callable[[np.ndarray], bool]]:
    """What ``SimSession.execute`` would do with each candidate of ``request``: (K,) bool ``refused``
    (an invalid goal) and ``keep(final sim positions (V, 3))``, false for an outcome it would undo
    (less than ``min_visible_fraction`` of the cloth in view). Call with ``session.lock`` held."""
    refused = np.array([session.goal_problem(PickPlaceAction(pick=pick, place=place, frame_id=request.mesh.frame_id))
                        is not None for pick, place in zip(request.picks, request.places)], bool)
    minimum = session.config.min_visible_fraction

    def keep(after: np.ndarray) -> bool:
        return session.fraction_in_view(after) >= minimum

    return refused, keep


def simulated_rollouts_from_session(session, request: RolloutRequest, rollouts: SimulatedRollouts | None = None,
                                    mirror_execute: bool = True,
                                    should_stop: Callable[[], bool] | None = None) -> RolloutResult:
    """Oracle rollouts from a ``SimSession``'s current state (garment, sim positions, registration,
    read under its lock; the simulation runs after releasing it).

    ``rollouts``: a ``SimulatedRollouts`` to reuse (its world config and primitive are then the
    caller's choice); None makes one with the session's backend and primitive and closes it after.
    ``mirror_execute``: treat the candidates ``SimSession.execute`` would refuse (invalid goals) or
    undo (out of view) as leaving the cloth unchanged, as executing them would.
    ``should_stop``: see ``SimulatedRollouts.__call__`` (raises ``RolloutsStopped``)."""
    with session.lock:
        if session.garment is None:
            raise InvalidDataError("no episode: the session has no garment (reset it first)")
        garment = session.garment
        positions = session.world.positions()
        registration = session.planning.registration.copy()
        refused, keep = executor_mirror(session, request) if mirror_execute else (None, None)
    owned = rollouts is None
    if owned:
        rollouts = SimulatedRollouts(session.config.world_config(), session.config.primitive)
    try:
        return rollouts(garment, positions, registration, request, refused=refused, keep=keep,
                        should_stop=should_stop)
    finally:
        if owned:
            rollouts.close()


__all__ = ["DIVERGED", "INVALID", "MISSED", "NOOP", "SIMULATED", "UNDONE", "RolloutStats", "RolloutsStopped",
           "SimulatedRollouts", "executor_mirror", "simulated_rollouts_from_session"]
