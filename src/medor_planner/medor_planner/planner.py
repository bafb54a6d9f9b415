"""Random-shooting planner (paper Algorithm 1): sample K actions + a no-op, roll them all forward
with the dynamics model, score the predicted final meshes, take the best.

``predict`` is any callable from a ``RolloutRequest`` to a ``RolloutResult``: the dynamics
service (planner_node) or the rollout engine in-process. Canonicalization goals are built from
the mesh's rest (canonical) pose: rotated by each symmetry yaw, laid front up and pressed flat onto
the table (the reference code drops them in the dynamics model at 10 g; pressing flat is the limit
of that drop, without its cost). ``PlannerConfig.category_models`` gives a garment category its own
dynamics model and candidate count, for flattening its reward, and its shares of outward pulls and
of picks at fold edges (``parse_model_choices``: planner_node's ``flattening_models``), and the share
of pulls towards the goal (``sample_candidates`` gives the sampler the goal: for canonicalization the
goal set, for flattening the flat pose laid where the cloth lies, ``flat_pose_goal``). An entry's
``rerank=MODEL/K`` makes the decision a cascade: the category's model rolls out every candidate, and
a second model rolls out again the K it rates best (``shortlist``), whose rating then chooses.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose, symmetry_yaws
from medor_core.metrics import COVERAGE_RADIUS_M
from medor_core.types import (
    CATEGORIES,
    DYNAMICS_MODELS,
    ClothMesh,
    InvalidDataError,
    PickPlaceAction,
    RolloutRequest,
    RolloutResult,
)
from medor_core.workspace import WORKSPACE_HALF_EXTENT_M
from medor_planner.rewards import batched_coverage, batched_projected_area, canonicalization_reward
from medor_planner.sampler import Candidates, SamplerConfig, sample_actions

#: flattening rewards: "discs" (paper: each vertex a disc of coverage_radius), "area" (the area the
#: predicted mesh's triangles cover, the evaluation's own metric)
FLATTENING_REWARDS = ("discs", "area")
GOAL_HEIGHT_M = 0.003  # pressed-flat goal vertices rest this high (half the cloth thickness)


@dataclass(frozen=True)
class ModelChoice:
    """The dynamics model (one of ``DYNAMICS_MODELS``) and the candidates per decision for a category, its
    flattening reward (one of ``FLATTENING_REWARDS``; "" = ``PlannerConfig.flattening_reward``) and the
    share of its places pulled outward (``SamplerConfig.outward_probability``) and of its picks at fold
    edges (``SamplerConfig.fold_probability``; None = the sampler's)."""

    model: str
    candidates: int
    reward: str = ""
    outward_probability: float | None = None
    fold_probability: float | None = None
    goal_probability: float | None = None
    rerank_model: str = ""  # a second dynamics model rolling out the rerank_top best candidates again ("" = none)
    rerank_top: int = 0


#: a table entry's options that set a share of the sampler's draws: option name -> ModelChoice field
SHARE_OPTIONS = {"outward": "outward_probability", "folds": "fold_probability", "goals": "goal_probability"}


def parse_model_choices(text: str, field_name: str, rewards: bool = True) -> dict[str, ModelChoice]:
    """``"Shirt=mujoco:40:area:outward=1, Trousers=xpbd:500:folds=0.5"`` (comma-separated
    ``CATEGORY=MODEL:CANDIDATES[:REWARD][:outward=P][:folds=P][:goals=P][:rerank=MODEL/K]``; "" = none) as
    {category: ModelChoice}.
    REWARD (one of ``FLATTENING_REWARDS``) is allowed only with ``rewards`` (the flattening table: a model
    that ranks is planned with ``area``, one that does not with ``discs``, docs/planning.md);
    ``outward=P`` (P in [0, 1]) pulls that share of the category's places away from the cloth's centre,
    ``folds=P`` picks that share at fold edges, ``goals=P`` pulls that share towards the goal
    (``sample_candidates``), ``rerank=MODEL/K`` rolls out the K best-rated candidates again with MODEL,
    whose rating chooses among them (K at most CANDIDATES). Raises ValueError naming ``field_name`` and the bad
    entry. (A string rather than a string array: ROS 2 cannot type an empty array given in a parameters
    file.)"""
    form = ("CATEGORY=MODEL:CANDIDATES" + ("[:REWARD]" if rewards else "")
            + "[:outward=P][:folds=P][:goals=P][:rerank=MODEL/K]")
    choices = {}
    for entry in (item.strip() for item in text.split(",")):
        if not entry:
            continue
        category, _, rest = entry.partition("=")
        model, _, rest = rest.partition(":")
        count, has_options, rest = rest.partition(":")
        category, model, count = category.strip(), model.strip(), count.strip()
        if category not in CATEGORIES:
            raise ValueError(f"{field_name}: entry {entry!r}: expected {form}, CATEGORY one of "
                             f"{', '.join(CATEGORIES)}")
        if model not in DYNAMICS_MODELS:
            raise ValueError(f"{field_name}: entry {entry!r}: model {model!r} is not one of {', '.join(DYNAMICS_MODELS)}")
        if not count.isdigit() or not 1 <= int(count) <= 4096:
            raise ValueError(f"{field_name}: entry {entry!r}: candidates {count!r} is not a number in [1, 4096]")
        reward, shares, rerank = "", {}, {}
        for option in (part.strip() for part in rest.split(":")) if has_options else ():
            name, is_share, value = option.partition("=")
            if is_share and name.strip() == "rerank":
                second, _, top = (part.strip() for part in value.partition("/"))
                if second not in DYNAMICS_MODELS:
                    raise ValueError(f"{field_name}: entry {entry!r}: rerank model {second!r} is not one of "
                                     f"{', '.join(DYNAMICS_MODELS)} (rerank=MODEL/K)")
                if not top.isdigit() or not 1 <= int(top) <= int(count):
                    raise ValueError(f"{field_name}: entry {entry!r}: rerank's K {top!r} is not a number "
                                     f"in [1, {count}] (rerank=MODEL/K)")
                rerank = {"rerank_model": second, "rerank_top": int(top)}
            elif is_share and name.strip() in SHARE_OPTIONS:
                name, value = name.strip(), value.strip()
                try:
                    share = float(value)
                except ValueError:
                    share = -1.0
                if not 0.0 <= share <= 1.0:
                    raise ValueError(f"{field_name}: entry {entry!r}: {name} {value!r} is not a number in [0, 1]")
                shares[SHARE_OPTIONS[name]] = share
            elif not rewards:
                raise ValueError(f"{field_name}: entry {entry!r}: expected {form} (a reward is chosen for flattening only)")
            elif option not in FLATTENING_REWARDS or reward:
                raise ValueError(f"{field_name}: entry {entry!r}: reward {option!r} is not one of "
                                 f"{', '.join(FLATTENING_REWARDS)}" + (" (given once)" if reward else ""))
            else:
                reward = option
        if category in choices:
            raise ValueError(f"{field_name}: {category} is named twice")
        choices[category] = ModelChoice(model, int(count), reward, **shares, **rerank)
    return choices


@dataclass(frozen=True)
class PlannerConfig:
    task: str = "flattening"
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    coverage_radius: float = COVERAGE_RADIUS_M
    workspace_half_extent: float = WORKSPACE_HALF_EXTENT_M  # flattening counts coverage inside it only
    # flattening reward: "discs" (paper: each vertex a disc of coverage_radius) or "area" (the area the
    # predicted mesh's triangles cover, the evaluation's own metric)
    flattening_reward: str = "discs"
    # category -> the dynamics model, candidate count and flattening reward its meshes are planned with;
    # other categories get the dynamics service's default model, ``sampler.num_candidates`` and
    # ``flattening_reward``
    category_models: Mapping[str, ModelChoice] = field(default_factory=dict)

    def sampler_for(self, category: str) -> SamplerConfig:
        choice = self.category_models.get(category)
        if choice is None:
            return self.sampler
        shares = {name: getattr(choice, name) for name in SHARE_OPTIONS.values() if getattr(choice, name) is not None}
        return replace(self.sampler, num_candidates=choice.candidates, **shares)

    def model_for(self, category: str) -> str:
        """The dynamics model to ask for ("" = the service's default)."""
        choice = self.category_models.get(category)
        return "" if choice is None else choice.model

    def rerank_for(self, category: str) -> tuple[str, int] | None:
        """The second model and how many of the first's best candidates it rolls out again (None = no
        second stage)."""
        choice = self.category_models.get(category)
        if choice is None or not choice.rerank_model:
            return None
        return choice.rerank_model, choice.rerank_top

    def reward_for(self, category: str) -> str:
        """The flattening reward of the category's meshes."""
        choice = self.category_models.get(category)
        return choice.reward if choice is not None and choice.reward else self.flattening_reward


@dataclass(frozen=True, eq=False)
class Plan:
    """The chosen action, its predicted final mesh (N, 3) and reward, and every candidate's reward (K,)."""

    action: PickPlaceAction
    predicted_final: np.ndarray
    reward: float
    rewards: np.ndarray
    candidates: Candidates


def canonical_goals(mesh: ClothMesh) -> np.ndarray:
    """(order, N, 3) goal set from the mesh's rest pose and category (symmetry order, paper Table 6)."""
    if mesh.rest_positions is None or not mesh.category:
        raise InvalidDataError("canonicalization needs the mesh's rest_positions and category")
    return np.stack([_pressed_flat(mesh.rest_positions, yaw) for yaw in symmetry_yaws(mesh.category)])


def _pressed_flat(rest_positions: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """(N, 3): the rest pose turned by ``yaw``, laid front up at the table's origin and pressed flat."""
    laid = lying_pose(rest_positions, yaw)
    laid[:, 2] = GOAL_HEIGHT_M
    return laid


def flat_pose_goal(mesh: ClothMesh) -> np.ndarray:
    """(1, N, 3): the garment's flat pose (its rest pose laid front up and pressed flat, as a goal of
    ``canonical_goals``) turned about the vertical, or turned over, and moved to fit the mesh's present
    horizontal positions best (least squares; the face-down fit counts as well: flattening does not
    care which side is up). Needs ``rest_positions`` in the garment's rest pose (``sample_candidates``
    asks for canonical coordinates too)."""
    if mesh.rest_positions is None:
        raise InvalidDataError("a flat pose to pull towards needs the mesh's rest_positions")
    flat = _pressed_flat(mesh.rest_positions)
    present = mesh.positions.astype(np.float64)
    centre = present[:, :2].mean(axis=0)
    present_xy, flat_xy = np.zeros_like(present), np.zeros_like(flat)  # centred, in the plane z = 0
    present_xy[:, :2] = present[:, :2] - centre
    flat_xy[:, :2] = flat[:, :2] - flat[:, :2].mean(axis=0)
    # the best rotation of the horizontal plane onto itself: about the vertical, or by half a turn about a
    # horizontal axis (the garment turned over)
    rotation, _ = Rotation.align_vectors(present_xy, flat_xy)
    fitted = flat.copy()
    fitted[:, :2] = (flat_xy @ rotation.as_matrix().T)[:, :2] + centre
    return fitted[None]


def score(final_positions: np.ndarray, task: str, mesh: ClothMesh, config: PlannerConfig) -> np.ndarray:
    """(K,) rewards of (K, N, 3) predicted final meshes."""
    if task == "flattening":
        if config.reward_for(mesh.category) == "area" and mesh.num_faces:
            return batched_projected_area(final_positions, mesh.faces, config.workspace_half_extent)
        return batched_coverage(final_positions, config.coverage_radius, half_extent=config.workspace_half_extent)
    if task == "canonicalization":
        return canonicalization_reward(final_positions, canonical_goals(mesh))
    raise InvalidDataError(f"task: {task!r} is not flattening or canonicalization")


def best_plan(mesh: ClothMesh, candidates: Candidates, result: RolloutResult, config: PlannerConfig,
              method: str = "medor") -> Plan:
    rewards = score(result.final_positions, config.task, mesh, config)
    best = int(np.argmax(rewards))
    action = PickPlaceAction(pick=candidates.picks[best], place=candidates.places[best],
                             pick_vertex=int(candidates.pick_vertices[best]), predicted_reward=float(rewards[best]),
                             method=method, frame_id=mesh.frame_id)
    return Plan(action=action, predicted_final=result.final_positions[best], reward=float(rewards[best]),
                rewards=rewards, candidates=candidates)


def shortlist_indices(rewards: np.ndarray, top: int, has_noop: bool = False) -> np.ndarray:
    """(at most top,) indices of the highest ``rewards`` ((K,), one per candidate), best first (ties: the
    earlier), without the no-op (the last) when ``has_noop``."""
    rated = np.argsort(-np.asarray(rewards), kind="stable")
    if has_noop:
        rated = rated[rated != len(rewards) - 1]
    return rated[:top]


def shortlist(candidates: Candidates, rewards: np.ndarray, top: int) -> Candidates:
    """The ``top`` candidates of the highest ``rewards`` ((K,), one per candidate), best first, without
    the no-op: the second stage of a cascade rolls them out again."""
    chosen = shortlist_indices(rewards, top, candidates.has_noop)
    return Candidates(picks=candidates.picks[chosen], places=candidates.places[chosen],
                      pick_vertices=candidates.pick_vertices[chosen], has_noop=False)


def rollout_request(mesh: ClothMesh, candidates: Candidates, model: str = "") -> RolloutRequest:
    return RolloutRequest(mesh=mesh, picks=candidates.picks, places=candidates.places,
                          pick_vertices=candidates.pick_vertices, model=model)


def sample_candidates(mesh: ClothMesh, camera: PinholeCamera, rng: np.random.Generator,
                      config: PlannerConfig) -> Candidates:
    """The candidates of one decision on ``mesh`` with its category's sampler. Pulls towards the goal head
    for the canonicalization goal set, or for flattening the flat pose fitted to where the cloth lies
    (``flat_pose_goal``); a flattening mesh without canonical coordinates (the VCD-style point-cloud mesh,
    whose rest pose is only its present shape) or rest positions gets the sampler's other pulls instead."""
    sampler = config.sampler_for(mesh.category)
    goals = None
    if sampler.goal_probability > 0.0:
        if config.task == "canonicalization":
            goals = canonical_goals(mesh)
        elif mesh.rest_positions is not None and mesh.canonical_coords is not None:
            goals = flat_pose_goal(mesh)
        else:
            sampler = replace(sampler, goal_probability=0.0)
    return sample_actions(mesh, camera, rng, sampler, goals)


def plan(mesh: ClothMesh, camera: PinholeCamera, predict: Callable[[RolloutRequest], RolloutResult],
         rng: np.random.Generator, config: PlannerConfig = PlannerConfig()) -> Plan:
    """One decision: the best of the sampled candidates, or with a cascade (``PlannerConfig.rerank_for``)
    the best by the second model among the first model's best."""
    candidates = sample_candidates(mesh, camera, rng, config)
    first = best_plan(mesh, candidates, predict(rollout_request(mesh, candidates, config.model_for(mesh.category))),
                      config)
    rerank = config.rerank_for(mesh.category)
    if rerank is None:
        return first
    second_model, top = rerank
    finalists = shortlist(candidates, first.rewards, top)
    return best_plan(mesh, finalists, predict(rollout_request(mesh, finalists, second_model)), config)
