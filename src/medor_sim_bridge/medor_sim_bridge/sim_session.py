"""The simulator's pure core behind ``sim_node``: episodes, observations, goal checks, execution.

``SimSession`` owns one cloth world, the current garment and its planning mesh, and the camera.
It knows nothing of ROS: the node turns its typed results into messages.

The ground-truth mesh it reports (``/sim/cloth_state``) is the planning mesh (the 0.025 m
vertex-clustered mesh the planner and the dynamics model work on), with positions taken from the
registered sim-mesh vertices, canonical coordinates, rest positions and per-vertex visibility from
the camera. A goal whose pick or place lies outside the 0.53 m workspace, below the table or above
``max_place_height`` is rejected with a reason; one whose pick misses the cloth fails with
"nothing to pick". After a divergence the cloth is put back to its state before the action.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field

import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.types import CLOTH_KINDS, ClothMesh, DepthFrame, EpisodeRequest, EpisodeResult, PickPlaceAction
from medor_sim_bridge.camera_render import render, visible_vertices
from medor_sim_bridge.episodes import (
    EpisodeParams,
    flattened_pose,
    folded_in_half,
    load_test_states,
    random_initial_state,
)
from medor_sim_bridge.garments import DEFAULT_RESOLUTION_M, Garment, PlanningMesh, downsample, make_garment
from medor_sim_bridge.world import (
    BACKENDS,
    DEFAULT_BACKEND,
    NothingToGrabError,
    PickPlaceResult,
    PrimitiveParams,
    SimulationDivergedError,
    WorldConfig,
    make_world,
)


@dataclass(frozen=True)
class SimConfig:
    """Defaults of every sim_node parameter (config/sim.yaml overrides them)."""

    backend: str = DEFAULT_BACKEND
    category: str = "Shirt"
    seed: int = 0
    task: str = "flattening"
    initial_state_mode: str = "random"
    resolution: float = DEFAULT_RESOLUTION_M
    image_width: int = 200
    image_height: int = 200
    fov_deg: float = 45.0
    camera_height: float = 0.65
    workspace_half_extent: float = 0.265  # m: the paper's 0.53 m x 0.53 m workspace
    max_place_height: float = 0.3  # m
    test_state_file: str = ""
    primitive: PrimitiveParams = field(default_factory=PrimitiveParams)
    episode: EpisodeParams = field(default_factory=EpisodeParams)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: {self.backend!r} is not one of {BACKENDS}")
        if self.category not in CLOTH_KINDS:
            raise ValueError(f"category: {self.category!r} is not one of {CLOTH_KINDS}")


@dataclass(frozen=True, eq=False)
class Observation:
    depth: DepthFrame
    cloth: ClothMesh  # planning mesh, ground truth
    sim_positions: np.ndarray  # (V, 3) float32, the dense sim mesh


class SimSession:
    """Thread-safe: every public method holds the session lock."""

    def __init__(self, config: SimConfig = SimConfig()):
        self.config = config
        self.camera = PinholeCamera.top_down(config.image_width, config.image_height, config.fov_deg,
                                             config.camera_height)
        self.world = make_world(WorldConfig(backend=config.backend))
        self.lock = threading.Lock()
        self.garment: Garment | None = None
        self.planning: PlanningMesh | None = None
        self.episode: EpisodeRequest | None = None

    def close(self) -> None:
        self.world.close()

    def reset(self, request: EpisodeRequest) -> EpisodeResult:
        """Start an episode; returns the ground-truth initial mesh."""
        with self.lock:
            category = request.category or self.config.category
            mode = request.initial_state_mode
            try:
                if mode == "test_set":
                    if not self.config.test_state_file:
                        return EpisodeResult(False, "initial_state_mode 'test_set' needs the test_state_file parameter")
                    states = load_test_states(self.config.test_state_file)
                    if request.test_state_index >= len(states):
                        return EpisodeResult(False, f"test_state_index {request.test_state_index} >= {len(states)} states")
                    state = states[request.test_state_index]
                    self._load(state.garment())
                    self.world.set_positions(state.positions)
                else:
                    garment = make_garment(category, request.seed, self.config.resolution)
                    self._load(garment)
                    rng = np.random.default_rng([request.seed, 1])
                    params = self.config.episode
                    if mode == "flat":
                        self.world.set_positions(flattened_pose(self.world, garment, params))
                    elif mode == "folded":
                        folded_in_half(self.world, flattened_pose(self.world, garment, params))
                    else:
                        if mode == "drop":
                            params = dataclasses.replace(params, flat_probability=0.0)
                        random_initial_state(self.world, garment, self.camera, rng, params, self.config.primitive)
            except SimulationDivergedError as error:
                return EpisodeResult(False, f"the initial state diverged: {error}")
            self.episode = request
            return EpisodeResult(True, f"{self.garment.category} seed {self.garment.seed}, "
                                       f"{self.garment.num_vertices} vertices", self._cloth_mesh())

    def _load(self, garment: Garment) -> None:
        self.garment = garment
        self.planning = downsample(garment)
        self.world.load(garment)

    def observe(self, stamp_ns: int = 0) -> Observation:
        with self.lock:
            positions = self.world.positions()
            frame = render(self.camera, positions, self.garment.faces)
            depth = DepthFrame(frame.depth, self.camera.intrinsics, stamp_ns=stamp_ns)
            return Observation(depth=depth, cloth=self._cloth_mesh(stamp_ns, positions),
                               sim_positions=positions.astype(np.float32))

    def _cloth_mesh(self, stamp_ns: int = 0, positions: np.ndarray | None = None) -> ClothMesh:
        positions = self.world.positions() if positions is None else positions
        visible = visible_vertices(self.camera, positions, self.garment.faces)
        registration = self.planning.registration
        return ClothMesh(positions=positions[registration], faces=self.planning.faces,
                         canonical_coords=self.garment.canonical_coords[registration],
                         rest_positions=self.planning.rest_positions, visibility=visible[registration],
                         category=self.garment.category, source="sim_ground_truth", stamp_ns=stamp_ns)

    def goal_problem(self, action: PickPlaceAction) -> str | None:
        """Why ``action`` cannot be executed, or None."""
        if self.garment is None:
            return "no episode: call /sim/reset first"
        limit = self.config.workspace_half_extent
        for name, point in (("pick", action.pick), ("place", action.place)):
            if np.abs(point[:2]).max() > limit:
                return f"{name} ({point[0]:.3f}, {point[1]:.3f}) is outside the {2 * limit:.2f} m workspace"
            if point[2] < -0.005:
                return f"{name} z = {point[2]:.3f} m is below the table"
            if point[2] > self.config.max_place_height:
                return f"{name} z = {point[2]:.3f} m is above the {self.config.max_place_height} m limit"
        return None

    def execute(self, action: PickPlaceAction) -> PickPlaceResult:
        """Run the primitive. Raises NothingToGrabError, or SimulationDivergedError after restoring
        the state before the action."""
        with self.lock:
            params = self.config.primitive
            if action.num_move_steps or action.num_settle_steps:
                params = dataclasses.replace(params, move_steps=action.num_move_steps or params.move_steps,
                                             settle_steps=action.num_settle_steps or params.settle_steps)
            before = self.world.positions()
            try:
                return self.world.pick_and_place(action.pick, action.place, params)
            except SimulationDivergedError:
                self.world.load(self.garment, before)
                raise


__all__ = ["NothingToGrabError", "Observation", "SimConfig", "SimSession", "SimulationDivergedError"]
