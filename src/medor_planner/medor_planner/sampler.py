"""Random-shooting action sampler (DESIGN.md section 9, MEDOR reference code).

Pick, ``pick_strategy`` (default ``"corners"``: on 10 unseen flattening states each, the Oracle's
NI after 3 actions 0.15 against bbox's 0.09 on Shirt, 0.25 against 0.27 on Trousers, within the
spread; README "Dynamics and planner"):

- ``"bbox"`` (reference code): a pixel drawn uniformly in the bounding box of the mesh's projection,
  expanded by ``bbox_margin_px`` pixels of a ``margin_reference_width``-pixel image (30 px of a
  720 px image, scaled to the camera's width), back-projected onto the plane at the mesh's mean
  visible height;
- ``"corners"`` (as the data collection picks): with probability ``corner_probability`` a Harris
  corner of the mesh's rendered silhouette, otherwise a uniform pixel of it, back-projected with its
  rendered depth (meshes without faces fall back to ``"bbox"``);

then mapped to the nearest VISIBLE vertex. Place: a direction with x, y ~ U(-0.5, 0.5) and vertical
z ~ U(0, 0.5), normalised, times a distance ~ ``distance_range`` (U[0.05, 0.2] m, the paper's;
U[0.05, 0.3] raised the Oracle's flattening NI after 3 in 8 of 10 runs on the states it was chosen
on, but not on 5 fresh Shirt states: docs/planning.md "Longer pulls"). Places are clipped into the
workspace, which the executor would otherwise reject (redrawing them instead, up to 20 times, did
not help: best of 30 simulated candidates on 5 Trousers states NI +0.26 against +0.29 clipped). A
no-op (place = pick) is appended when ``include_noop``. ``outward_probability`` (0 by default, the
paper's) turns that share of the place directions away from the cloth's centre (offered: docs/planning.md,
"Outward pulls" in the section "Paired on fresh states"). ``fold_probability`` (0 by default)
picks that share at fold edges of the mesh's rendered depth (``fold_edge_pixels``: the free edge of
a layer lying on other cloth) and pulls each back over its layer (the heading from the drop
towards the upper layer, turned by up to ``fold_spread_deg``: a flap folded over turns back over its
fold line), keeping its pull length and lift; a mesh with no fold edge keeps the picks of
``pick_strategy`` (docs/planning.md "Picks at fold edges"). ``goal_probability`` (0 by default;
given a goal set: canonicalization's, or for flattening the flat pose laid where the cloth lies)
turns that share of the pulls towards where the picked vertex lies in the goal nearest the mesh (for
canonicalization the one the reward's minimum would take now): the heading straight at it, the
horizontal length the distance to it up to ``distance_range``'s upper end, the lift drawn as for
the others (docs/planning.md "Pulls towards the goal"). ``goal_pick_probability`` (0 by default)
moves that share of those pulls' picks to a visible vertex drawn with probability proportional to
its horizontal distance from its place in that goal (a flap folded over, a leg lying across the
other), so the pull puts back what lies most wrong (offered, not adopted: docs/planning.md,
"Picks out of place").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.corners import fold_edge_pixels, harris_corner_pixels
from medor_core.raycast import RenderedFrame, render
from medor_core.types import ClothMesh, InvalidDataError
from medor_core.workspace import WORKSPACE_HALF_EXTENT_M

PICK_STRATEGIES = ("bbox", "corners")


@dataclass(frozen=True)
class SamplerConfig:
    num_candidates: int = 500  # paper
    include_noop: bool = True
    pick_strategy: str = "corners"  # measured: README "Dynamics and planner"
    corner_probability: float = 0.9  # "corners": share of picks at Harris corners (data collection)
    bbox_margin_px: float = 30.0
    margin_reference_width: int = 720
    distance_range: tuple[float, float] = (0.05, 0.2)  # m (paper; see the module docstring)
    # the place direction's vertical component before normalising (the horizontal ones: U(-0.5, 0.5));
    # reference code: U(0, 0.5), the only source of lift
    vertical_range: tuple[float, float] = (0.0, 0.5)
    workspace_half_extent: float = WORKSPACE_HALF_EXTENT_M  # places are clipped into the workspace
    # share of places pulled away from the cloth's centre (the horizontal direction from the visible
    # vertices' mean through the pick, turned by U(-outward_spread_deg, +outward_spread_deg)); 0 = the
    # paper's uniform directions (and the same draws as before the option); meant for flattening
    outward_probability: float = 0.0
    outward_spread_deg: float = 45.0
    # share of picks at fold edges, each pulled back over its layer (heading turned by
    # U(-fold_spread_deg, +fold_spread_deg)); 0 = none (and the same draws as before the option)
    fold_probability: float = 0.0
    fold_spread_deg: float = 45.0
    # share of pulls towards the picked vertex's place in the nearest goal (sample_actions' goals); 0 = none
    # (and the same draws as before the option)
    goal_probability: float = 0.0
    # share of those pulls picking a visible vertex drawn by its horizontal distance from its place in the goal
    # (instead of pick_strategy's pick); 0 = none (and the same draws as before the option)
    goal_pick_probability: float = 0.0

    def __post_init__(self) -> None:
        if self.pick_strategy not in PICK_STRATEGIES:
            raise InvalidDataError(f"pick_strategy: {self.pick_strategy!r} is not one of {PICK_STRATEGIES}")
        if not 0.0 <= self.outward_probability <= 1.0:
            raise InvalidDataError(f"outward_probability: {self.outward_probability} is not in [0, 1]")
        if not 0.0 <= self.fold_probability <= 1.0:
            raise InvalidDataError(f"fold_probability: {self.fold_probability} is not in [0, 1]")
        if not 0.0 <= self.goal_probability <= 1.0:
            raise InvalidDataError(f"goal_probability: {self.goal_probability} is not in [0, 1]")
        if not 0.0 <= self.goal_pick_probability <= 1.0:
            raise InvalidDataError(f"goal_pick_probability: {self.goal_pick_probability} is not in [0, 1]")


@dataclass(frozen=True, eq=False)
class Candidates:
    """picks, places: (K, 3) float64 metres; pick_vertices: (K,) int64; the last is the no-op when present."""

    picks: np.ndarray
    places: np.ndarray
    pick_vertices: np.ndarray
    has_noop: bool


def _bbox_pick_points(positions: np.ndarray, candidates: np.ndarray, camera: PinholeCamera, k: int,
                      rng: np.random.Generator, config: SamplerConfig) -> np.ndarray:
    """(k, 3) points: uniform pixels of the expanded projected bounding box on the mean-height plane."""
    pixels, _ = camera.project(positions)
    margin = config.bbox_margin_px * camera.intrinsics.width / config.margin_reference_width
    low, high = np.nanmin(pixels, axis=0) - margin, np.nanmax(pixels, axis=0) + margin
    uv = rng.uniform(low, high, size=(k, 2))
    height = positions[candidates, 2].mean()
    rays = _world_rays(camera, uv)
    origin = camera.world_from_camera[:3, 3]
    return origin + rays * ((height - origin[2]) / rays[:, 2])[:, None]


def _corner_pick_points(frame: RenderedFrame, camera: PinholeCamera, k: int, rng: np.random.Generator,
                        config: SamplerConfig) -> np.ndarray | None:
    """(k, 3) points on the rendered mesh ``frame`` at Harris corners of its silhouette (or uniform
    silhouette pixels); None when the mesh covers no pixel."""
    cloth = np.argwhere(frame.mask)
    if not len(cloth):
        return None
    corners = harris_corner_pixels(frame.mask)
    pool = corners if len(corners) else cloth
    at_corner = rng.random(k) < config.corner_probability
    rows_cols = np.where(at_corner[:, None], pool[rng.integers(len(pool), size=k)], cloth[rng.integers(len(cloth), size=k)])
    rows, columns = rows_cols[:, 0], rows_cols[:, 1]
    return _surface_points(frame, camera, rows, columns)


def _surface_points(frame: RenderedFrame, camera: PinholeCamera, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(n, 3) world points of the rendered surface at pixels (rows, columns), each (n,) int."""
    depth = frame.depth[rows, columns].astype(np.float64)
    return camera.camera_to_world(camera.pixel_rays()[rows, columns] * depth[:, None])


def _fold_picks(frame: RenderedFrame, camera: PinholeCamera, k: int, rng: np.random.Generator,
                config: SamplerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Which of k picks go to fold edges ((k,) bool), their (F, 3) world points on the upper layer
    and (F,) world headings back over the layer (radians, turned by up to ``fold_spread_deg``); None
    when the rendered mesh has no fold edge."""
    pixels, towards = fold_edge_pixels(frame.mask, frame.depth)
    if not len(pixels):
        return None
    at_fold = rng.random(k) < config.fold_probability
    chosen = rng.integers(len(pixels), size=int(at_fold.sum()))
    rows, columns = pixels[chosen, 0], pixels[chosen, 1]
    # an image step (d_row, d_col) at fixed depth moves the camera-frame point by (d_col/fx, d_row/fy, 0)
    intr = camera.intrinsics
    step_camera = np.column_stack([towards[chosen, 1] / intr.fx, towards[chosen, 0] / intr.fy, np.zeros(len(chosen))])
    step_world = -step_camera @ camera.world_from_camera[:3, :3].T  # away from the drop
    spread = np.deg2rad(config.fold_spread_deg)
    headings = np.arctan2(step_world[:, 1], step_world[:, 0]) + rng.uniform(-spread, spread, len(chosen))
    return at_fold, _surface_points(frame, camera, rows, columns), headings


def _world_rays(camera: PinholeCamera, uv: np.ndarray) -> np.ndarray:
    intr = camera.intrinsics
    rays = np.column_stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))])
    return rays @ camera.world_from_camera[:3, :3].T


def _offsets(rng: np.random.Generator, picks: np.ndarray, centre: np.ndarray, config: SamplerConfig) -> np.ndarray:
    """(n, 3) place - pick for picks (n, 3); centre (2,): the cloth's centre for outward pulls."""
    n = len(picks)
    direction = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n),
                                 rng.uniform(*config.vertical_range, n)])
    direction /= np.linalg.norm(direction, axis=1, keepdims=True).clip(1e-9)
    offsets = direction * rng.uniform(*config.distance_range, size=(n, 1))
    if config.outward_probability > 0.0:
        # the same horizontal length and lift, only the heading turned away from the centre
        outward = rng.random(n) < config.outward_probability
        spread = np.deg2rad(config.outward_spread_deg)
        heading = np.arctan2(picks[:, 1] - centre[1], picks[:, 0] - centre[0]) + rng.uniform(-spread, spread, n)
        _turn_headings(offsets, outward, heading[outward])
    return offsets


def _turn_headings(offsets: np.ndarray, which: np.ndarray, headings: np.ndarray) -> None:
    """Turn the horizontal part of ``offsets[which]`` ((n, 3), in place; which: (n,) bool) to
    ``headings`` ((which.sum(),) radians), keeping each pull's horizontal length and its lift."""
    horizontal = np.linalg.norm(offsets[which, :2], axis=1)
    offsets[which, 0] = horizontal * np.cos(headings)
    offsets[which, 1] = horizontal * np.sin(headings)


def _pull_towards_goal(offsets: np.ndarray, picks: np.ndarray, pick_vertices: np.ndarray, positions: np.ndarray,
                       visible: np.ndarray, goals: np.ndarray, rng: np.random.Generator, config: SamplerConfig) -> None:
    """Turn ``goal_probability`` of ``offsets`` ((n, 3), in place; picks (n, 3) at pick_vertices (n,)) straight
    at their vertex's place in the goal of ``goals`` ((G, N, 3)) nearest ``positions`` ((N, 3)), the
    horizontal length the distance to it up to ``distance_range``'s upper end, the lift kept;
    ``goal_pick_probability`` of them first move their pick (in place in ``picks`` and ``pick_vertices``)
    to a vertex of ``visible`` ((V,) indices) drawn by its distance from its place in that goal."""
    towards = rng.random(len(offsets)) < config.goal_probability
    nearest = int(np.argmin(np.linalg.norm(goals - positions[None], axis=-1).mean(axis=-1)))
    if config.goal_pick_probability > 0.0:
        moved = np.flatnonzero(towards)[rng.random(int(towards.sum())) < config.goal_pick_probability]
        out_of_place = np.linalg.norm(goals[nearest, visible, :2] - positions[visible, :2], axis=1)
        weights = out_of_place / out_of_place.sum() if out_of_place.sum() > 0 else None  # all in place: uniform
        pick_vertices[moved] = rng.choice(visible, size=len(moved), p=weights)
        picks[moved] = positions[pick_vertices[moved]]
    to_goal = goals[nearest, pick_vertices[towards], :2] - picks[towards, :2]
    length = np.linalg.norm(to_goal, axis=1)
    offsets[towards, :2] = to_goal * (np.minimum(length, config.distance_range[1]) / length.clip(1e-9))[:, None]


def sample_actions(mesh: ClothMesh, camera: PinholeCamera, rng: np.random.Generator,
                   config: SamplerConfig = SamplerConfig(), goals: np.ndarray | None = None) -> Candidates:
    """K candidates (+ the no-op) on ``mesh``; ``goals`` ((G, N, 3): poses of the mesh's vertices to pull
    towards, e.g. the canonicalization goal set) is needed for ``goal_probability`` > 0 and otherwise
    unused."""
    if config.goal_probability > 0.0 and (goals is None or np.shape(goals)[1:] != mesh.positions.shape):
        raise InvalidDataError(f"goal_probability {config.goal_probability}: needs the goal set of the mesh's "
                               f"{mesh.num_vertices} vertices, got "
                               f"{None if goals is None else np.shape(goals)}")
    positions = mesh.positions.astype(np.float64)
    visible = mesh.visibility if mesh.visibility is not None and mesh.visibility.any() else np.ones(len(positions), bool)
    candidates = np.flatnonzero(visible)
    k = config.num_candidates
    wants_frame = bool(mesh.num_faces) and (config.pick_strategy == "corners" or config.fold_probability > 0.0)
    frame = render(camera, mesh.positions, mesh.faces, table=False) if wants_frame else None
    points = None
    if config.pick_strategy == "corners" and frame is not None:
        points = _corner_pick_points(frame, camera, k, rng, config)
    if points is None:
        points = _bbox_pick_points(positions, candidates, camera, k, rng, config)
    folds = _fold_picks(frame, camera, k, rng, config) if config.fold_probability > 0.0 and frame is not None else None
    if folds is not None:
        points[folds[0]] = folds[1]
    nearest = candidates[np.argmin(((points[:, None, :] - positions[None, candidates]) ** 2).sum(-1), axis=1)]
    picks = positions[nearest]
    offsets = _offsets(rng, picks, positions[candidates, :2].mean(axis=0), config)
    if folds is not None:
        _turn_headings(offsets, folds[0], folds[2])  # back over the layer
    if config.goal_probability > 0.0:
        _pull_towards_goal(offsets, picks, nearest, positions, candidates, np.asarray(goals, np.float64), rng, config)
    places = picks + offsets
    places[:, :2] = np.clip(places[:, :2], -config.workspace_half_extent, config.workspace_half_extent)
    if config.include_noop:
        picks = np.vstack([picks, positions[candidates[0]]])
        places = np.vstack([places, positions[candidates[0]]])
        nearest = np.append(nearest, candidates[0])
    return Candidates(picks=picks, places=places, pick_vertices=nearest.astype(np.int64), has_noop=config.include_noop)
