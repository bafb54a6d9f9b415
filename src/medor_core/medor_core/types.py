"""Typed data that crosses node and module boundaries, independent of ROS.

Every class validates and normalises its arrays on construction (dtype, shape, finiteness), so a
value that exists is well-formed; a malformed one raises :class:`InvalidDataError` naming the field.
Codecs to and from ROS messages live in :mod:`medor_core.codecs`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from medor_core.workspace import CAMERA_OPTICAL_FRAME, WORLD_FRAME

#: Garment categories, as in the paper (CLOTH3D subsets); ``ClothMesh.category`` is one of them or "".
CATEGORIES = ("Trousers", "Shirt", "Dress", "Skirt", "Jumpsuit")
#: A square single-layer test cloth of the simulator (the folded-sheet sanity check of cloth
#: manipulation), not a garment: no learned model knows it.
SHEET = "Sheet"
#: What ``ClothMesh.category`` and a reset's category may name ("" too: unknown / default).
CLOTH_KINDS = CATEGORIES + (SHEET,)
#: Tasks of the paper.
TASKS = ("flattening", "canonicalization")
#: The dynamics models dynamics_node serves (medor_dynamics.predictor.make_model).
DYNAMICS_MODELS = ("xpbd", "gnn", "mujoco")
#: Initial-state modes of an episode reset (see ``medor_msgs/srv/ResetEpisode``).
INITIAL_STATE_MODES = ("random", "drop", "flat", "test_set", "folded")
#: Where a mesh came from (``medor_msgs/msg/ClothMesh`` SOURCE_* constants), or "".
MESH_SOURCES = ("sim_ground_truth", "perception", "perception_raw")



class InvalidDataError(ValueError):
    """A value does not have the documented shape, dtype, range or finiteness."""


class RequestRefusedError(InvalidDataError):
    """A well-formed request beyond what its server takes (a size over one of its limits, a model it
    does not serve): the same request is refused again until it or the server's parameters change."""


def _array(name: str, value, dtype, shape: tuple, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a C-contiguous array of ``dtype``; ``None`` in ``shape`` matches any size."""
    try:
        array = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise InvalidDataError(f"{name}: cannot convert to {np.dtype(dtype).name}: {error}") from None
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        pretty = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InvalidDataError(f"{name}: expected shape {pretty}, got {array.shape}")
    if finite and array.dtype.kind == "f" and not np.isfinite(array).all():
        raise InvalidDataError(f"{name}: contains {int((~np.isfinite(array)).sum())} non-finite values")
    return array


def _text(name: str, value: str) -> str:
    """A string a ROS string field can carry: a C string, so a NUL would cut it short on the wire."""
    if not isinstance(value, str):
        raise InvalidDataError(f"{name}: expected a string, got {type(value).__name__}")
    if "\x00" in value:
        raise InvalidDataError(f"{name}: {value!r} contains a NUL character")
    return value


def _choice(name: str, value: str, allowed: tuple[str, ...], *, empty_ok: bool = True) -> str:
    _text(name, value)
    if (value == "" and empty_ok) or value in allowed:
        return value
    raise InvalidDataError(f"{name}: {value!r} is not one of {allowed}" + (" or ''" if empty_ok else ""))


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class ClothMesh:
    """A garment triangle mesh.

    positions: (N, 3) float32, metres, in ``frame_id`` (normally world: table z = 0, z up).
    faces: (F, 3) int64 vertex indices into positions.
    canonical_coords: (N, 3) float32 in the category's canonical box [0, 1]^3, or None.
    rest_positions: (N, 3) float32, metres, the rest (canonical, as-worn) pose, or None.
    visibility: (N,) bool, True where the camera sees the vertex, or None when unknown.
    """

    positions: np.ndarray
    faces: np.ndarray
    canonical_coords: np.ndarray | None = None
    rest_positions: np.ndarray | None = None
    visibility: np.ndarray | None = None
    category: str = ""
    source: str = ""
    frame_id: str = WORLD_FRAME
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        positions = _array("positions", self.positions, np.float32, (None, 3))
        n = positions.shape[0]
        faces = _array("faces", self.faces, np.int64, (None, 3))
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise InvalidDataError(f"faces: indices must lie in [0, {n}), got [{faces.min()}, {faces.max()}]")
        _set(self, "positions", positions)
        _set(self, "faces", faces)
        for name in ("canonical_coords", "rest_positions"):
            value = getattr(self, name)
            if value is not None:
                _set(self, name, _array(name, value, np.float32, (n, 3)))
        if self.visibility is not None:
            visibility = np.asarray(self.visibility)
            if visibility.dtype != np.bool_ and not np.isin(visibility, (0, 1)).all():
                raise InvalidDataError("visibility: values must be 0 or 1")
            _set(self, "visibility", _array("visibility", visibility, np.bool_, (n,)))
        _choice("category", self.category, CLOTH_KINDS)
        _choice("source", self.source, MESH_SOURCES)
        _text("frame_id", self.frame_id)

    @property
    def num_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted (rectified) image; pixel centres at integer (u, v)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InvalidDataError(f"image size must be positive, got {self.width} x {self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise InvalidDataError(f"{name}: must be finite, got {getattr(self, name)}")
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidDataError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, ``fov_deg`` across the image width."""
        if not 0.0 < fov_deg < 180.0:
            raise InvalidDataError(f"fov_deg must lie in (0, 180), got {fov_deg}")
        focal = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(width, height, focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image. depth: (H, W) float32, metres along the optical axis, NaN = no return."""

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    frame_id: str = CAMERA_OPTICAL_FRAME
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        shape = (self.intrinsics.height, self.intrinsics.width)
        depth = _array("depth", self.depth, np.float32, shape, finite=False)
        if np.isinf(depth).any():
            raise InvalidDataError("depth: infinite values; use NaN for pixels without a return")
        if (depth[np.isfinite(depth)] <= 0).any():
            raise InvalidDataError("depth: values must be positive (NaN = no return)")
        _set(self, "depth", depth)


@dataclass(frozen=True)
class PickPlaceAction:
    """A pick-and-place goal (``medor_msgs/action/PickPlace`` goal). pick, place: (3,) float32,
    metres, in ``frame_id`` (the executor accepts only the world frame)."""

    pick: np.ndarray
    place: np.ndarray
    pick_vertex: int = -1
    predicted_reward: float = float("nan")
    method: str = ""
    frame_id: str = WORLD_FRAME
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        _set(self, "pick", _array("pick", self.pick, np.float32, (3,)))
        _set(self, "place", _array("place", self.place, np.float32, (3,)))
        if not -1 <= self.pick_vertex < 2**31:
            raise InvalidDataError(f"pick_vertex: must lie in [-1, 2**31), got {self.pick_vertex}")
        if math.isinf(self.predicted_reward):
            raise InvalidDataError("predicted_reward: must be finite or NaN (none)")
        _text("method", self.method)
        _text("frame_id", self.frame_id)

    def __eq__(self, other) -> bool:
        if not isinstance(other, PickPlaceAction):
            return NotImplemented
        same_reward = (self.predicted_reward == other.predicted_reward
                       or (math.isnan(self.predicted_reward) and math.isnan(other.predicted_reward)))
        return (np.array_equal(self.pick, other.pick) and np.array_equal(self.place, other.place) and same_reward
                and all(getattr(self, s) == getattr(other, s) for s in ("pick_vertex", "method", "frame_id",
                                                                         "stamp_ns")))


class PickPlaceOutcome(enum.IntEnum):
    """Values of ``medor_msgs/action/PickPlace`` result ``outcome`` (see the .action file)."""

    SUCCEEDED = 0
    INVALID_GOAL = 1
    NOTHING_TO_PICK = 2
    DIVERGED = 3
    OUT_OF_VIEW = 4
    CANCELED = 5
    PREEMPTED = 6
    ERROR = 7


@dataclass(frozen=True)
class PickPlaceResult:
    """How a pick-and-place goal ended; ``first_frame_stamp_ns``: the first frame published after it
    (0 = none)."""

    outcome: PickPlaceOutcome
    reason: str = ""
    first_frame_stamp_ns: int = 0

    def __post_init__(self) -> None:
        try:
            _set(self, "outcome", PickPlaceOutcome(self.outcome))
        except ValueError:
            raise InvalidDataError(f"outcome: {self.outcome!r} is not a PickPlaceOutcome") from None
        _text("reason", self.reason)
        if self.first_frame_stamp_ns < 0:
            raise InvalidDataError(f"first_frame_stamp_ns: must be >= 0, got {self.first_frame_stamp_ns}")


class PickPlacePhase(enum.IntEnum):
    """Values of ``medor_msgs/action/PickPlace`` feedback ``phase``."""

    GRASPING = 0
    MOVING = 1
    SETTLING = 2


@dataclass(frozen=True)
class PickPlaceFeedback:
    """picker_position: (3,) float32 metres, world frame, NaN after the release; progress in [0, 1]."""

    phase: PickPlacePhase
    picker_position: np.ndarray
    progress: float

    def __post_init__(self) -> None:
        try:
            _set(self, "phase", PickPlacePhase(self.phase))
        except ValueError:
            raise InvalidDataError(f"phase: {self.phase!r} is not a PickPlacePhase") from None
        _set(self, "picker_position", _array("picker_position", self.picker_position, np.float32, (3,), finite=False))
        if not 0.0 <= self.progress <= 1.0:
            raise InvalidDataError(f"progress: must lie in [0, 1], got {self.progress}")


class DecisionState(enum.IntEnum):
    """Values of ``medor_msgs/msg/PlannerDecision.state``."""

    DECIDED = 0
    NOT_SENT = 1
    REJECTED = 2
    SUCCEEDED = 3
    ABORTED = 4
    CANCELED = 5
    LOST = 6
    REFUSED = 7  # the dynamics service refused the rollouts for good: no action was chosen
    FAILED = 8  # the rollouts failed max_failures decisions in a row: no action was chosen

    @property
    def is_final(self) -> bool:
        return self is not DecisionState.DECIDED


@dataclass(frozen=True)
class PlannerDecision:
    """One decision of the planner (``medor_msgs/msg/PlannerDecision``); ``stamp_ns`` is the stamp of
    the mesh it was planned on. Timings are wall seconds."""

    index: int
    action: PickPlaceAction
    noop_reward: float = float("nan")
    num_candidates: int = 0
    mesh_source: str = ""
    goal_id: str = ""
    sampling_s: float = 0.0
    rollouts_s: float = 0.0
    scoring_s: float = 0.0
    execution_s: float = 0.0
    state: DecisionState = DecisionState.DECIDED
    outcome: PickPlaceOutcome = PickPlaceOutcome.SUCCEEDED
    reason: str = ""
    first_frame_stamp_ns: int = 0
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        try:
            _set(self, "state", DecisionState(self.state))
            _set(self, "outcome", PickPlaceOutcome(self.outcome))
        except ValueError as error:
            raise InvalidDataError(f"state or outcome: {error}") from None
        if not (0 <= self.index < 2**32 and 0 <= self.num_candidates < 2**32):
            raise InvalidDataError("index and num_candidates must lie in [0, 2**32)")
        for name in ("sampling_s", "rollouts_s", "scoring_s", "execution_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InvalidDataError(f"{name}: must be finite and >= 0, got {getattr(self, name)}")
        _choice("mesh_source", self.mesh_source, MESH_SOURCES)
        _text("goal_id", self.goal_id)
        _text("reason", self.reason)


class PlanningRefusedError(RuntimeError):
    """The planner published a REFUSED or FAILED decision (``state``): it stopped planning, so
    waiting for its next action would only time out."""

    def __init__(self, message: str, state: DecisionState = DecisionState.REFUSED):
        super().__init__(message)
        self.state = state


def finished_decisions(decisions: list[PlannerDecision]) -> list[PlannerDecision]:
    """The decisions of ``decisions`` (as published on /medor/decision, in order) that ended;
    PlanningRefusedError with the planner's reason when one of them was REFUSED or FAILED."""
    finished = [d for d in decisions if d.state.is_final]
    for decision in finished:
        if decision.state in (DecisionState.REFUSED, DecisionState.FAILED):
            raise PlanningRefusedError(f"planner_node stopped planning at decision {decision.index}: {decision.reason}",
                                       decision.state)
    return finished


@dataclass(frozen=True, eq=False)
class CameraPose:
    """Where the depth camera's optical frame is: world_from_camera (4, 4) float64 rigid transform
    from ``child_frame_id`` (the CameraInfo's frame) to ``frame_id`` (the world)."""

    world_from_camera: np.ndarray
    frame_id: str = WORLD_FRAME
    child_frame_id: str = CAMERA_OPTICAL_FRAME
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        pose = _array("world_from_camera", self.world_from_camera, np.float64, (4, 4))
        rotation = pose[:3, :3]
        if (not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5) or np.linalg.det(rotation) < 0
                or not np.allclose(pose[3], [0, 0, 0, 1])):
            raise InvalidDataError("world_from_camera: must be a rigid transform (rotation, translation)")
        _set(self, "world_from_camera", pose)
        _text("frame_id", self.frame_id)
        _text("child_frame_id", self.child_frame_id)


@dataclass(frozen=True, eq=False)
class RolloutRequest:
    """K candidate pick-and-places to roll forward from ``mesh``.

    picks, places: (K, 3) float32, metres, mesh frame; K >= 1.
    pick_vertices: (K,) int64 indices into the mesh, or None (nearest vertex to each pick).
    num_pull_steps, num_settle_steps: model steps, 0 = the model's default (10 and 6).
    model: the dynamics model to roll out with, "" = the service's default.
    """

    mesh: ClothMesh
    picks: np.ndarray
    places: np.ndarray
    pick_vertices: np.ndarray | None = None
    num_pull_steps: int = 0
    num_settle_steps: int = 0
    model: str = ""

    def __post_init__(self) -> None:
        picks = _array("picks", self.picks, np.float32, (None, 3))
        k = picks.shape[0]
        if k == 0:
            raise InvalidDataError("picks: at least one action is needed (K = 0)")
        _set(self, "picks", picks)
        _set(self, "places", _array("places", self.places, np.float32, (k, 3)))
        if self.pick_vertices is not None:
            vertices = _array("pick_vertices", self.pick_vertices, np.int64, (k,))
            if vertices.min() < 0 or vertices.max() >= self.mesh.num_vertices:
                raise InvalidDataError(f"pick_vertices: indices must lie in [0, {self.mesh.num_vertices})")
            _set(self, "pick_vertices", vertices)
        if not (0 <= self.num_pull_steps < 2**32 and 0 <= self.num_settle_steps < 2**32):
            raise InvalidDataError("num_pull_steps and num_settle_steps must lie in [0, 2**32)")

    @property
    def num_actions(self) -> int:
        return int(self.picks.shape[0])


@dataclass(frozen=True, eq=False)
class RolloutResult:
    """final_positions: (K, N, 3) float32, metres, the predicted vertices after each action."""

    final_positions: np.ndarray
    compute_time_s: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "final_positions", _array("final_positions", self.final_positions, np.float32, (None, None, 3)))


@dataclass(frozen=True)
class EpisodeRequest:
    """A simulator reset (``medor_msgs/srv/ResetEpisode`` request)."""

    category: str = ""
    seed: int = 0
    task: str = "flattening"
    initial_state_mode: str = "random"
    test_state_index: int = 0

    def __post_init__(self) -> None:
        _choice("category", self.category, CLOTH_KINDS)
        _choice("task", self.task, TASKS, empty_ok=False)
        _choice("initial_state_mode", self.initial_state_mode, INITIAL_STATE_MODES, empty_ok=False)
        if not 0 <= self.seed < 2**32:
            raise InvalidDataError(f"seed: must lie in [0, 2**32), got {self.seed}")
        if not 0 <= self.test_state_index < 2**32:
            raise InvalidDataError(f"test_state_index: must lie in [0, 2**32), got {self.test_state_index}")


@dataclass(frozen=True)
class EpisodeResult:
    """A simulator reset's answer; ``initial_mesh`` is None when ``success`` is False."""

    success: bool
    message: str = ""
    initial_mesh: ClothMesh | None = field(default=None, compare=False)
