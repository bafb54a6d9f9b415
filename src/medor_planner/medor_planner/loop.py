"""The planner's decision loop, pure: events in, commands out, time from an injected clock.

planner_node only turns ROS callbacks into events (:class:`CameraUpdate`, :class:`MeshUpdate`,
:class:`RolloutsDone`, goal responses, feedback and results, peer changes, a periodic
:class:`Tick`) and carries out the commands that :meth:`PlannerLoop.handle` returns
(:class:`RequestRollouts`, :class:`SendGoal`, :class:`CancelGoal`, :class:`PublishDecision`,
:class:`PublishPlan`, :class:`Log`). The loop runs on the node's worker thread: sampling and
scoring happen inside ``handle``.

One decision: on the newest valid mesh (stamp at or after ``ready_after``: the first frame the
last goal's result named), with a camera and both peers available, sample K candidates + a no-op
and request their rollouts (K and the dynamics model asked for: the mesh category's
``PlannerConfig.category_models`` entry, else ``num_candidates`` and the service's default); score the
answer, publish the decision and send the best as a goal (when the no-op is predicted best, first
sample and roll out new candidates on the same mesh, up to ``noop_resamples`` times); when the goal ends, publish how and plan again on a frame taken after it. A dry run publishes
the decision and sends nothing, then waits for a newer mesh (replaying a bag). What goes wrong is
logged and planned around, never fatal: a mesh or an answer that is malformed or beyond the
limits is dropped; rollouts that fail, time out (``rollouts_timeout_s``) or whose server vanishes
are given up and planned again after ``retry_delay_s``; a goal that is rejected, or that hears
nothing for ``goal_timeout_s``, or whose executor vanishes, is given up the same way. A cascade's
second stage only re-rates the first stage's best: when it fails (an error, a malformed answer, a
time-out, its server gone) the decision sends the first stage's choice, with a warning. Rollouts
that fail ``max_failures`` decisions in a row (a model error that repeats on this garment would
otherwise be retried forever) publish the decision as FAILED with the last reason and stop planning
(phase BLOCKED) as a refusal does. Rollouts the
service refuses for good (:class:`RolloutsDone` ``refused``: K or the mesh beyond its limits, a model
it does not serve) would be refused again on every retry: the loop publishes the decision as REFUSED
with the reason and stops planning (phase BLOCKED) until its parameters change or the dynamics
service comes back after vanishing (restarted, perhaps with other limits).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.types import (
    ClothMesh,
    DecisionState,
    InvalidDataError,
    PickPlaceAction,
    PickPlaceOutcome,
    PickPlaceResult,
    PlannerDecision,
    RolloutRequest,
    RolloutResult,
)
from medor_core.workspace import WORLD_FRAME
from medor_planner.planner import (
    Plan,
    PlannerConfig,
    best_plan,
    parse_model_choices,
    rollout_request,
    sample_candidates,
    shortlist,
)
from medor_planner.sampler import Candidates, SamplerConfig


class Phase(enum.Enum):
    WAITING_FOR_MESH = "waiting for a mesh"
    WAITING_FOR_ROLLOUTS = "waiting for rollouts"
    WAITING_FOR_GOAL_RESPONSE = "waiting for the goal response"
    EXECUTING = "executing"
    BLOCKED = "blocked: the dynamics service refuses the requests, or they failed max_failures times in a row"
    DONE = "done"


@dataclass(frozen=True)
class MeshLimits:
    """Meshes the planner takes; others are dropped with the reason logged."""

    min_vertices: int = 3
    max_vertices: int = 2000
    max_abs_coordinate: float = 1.0  # m from the table origin (the workspace is 0.265 m)
    min_height: float = -0.05  # m: under the table
    camera_clearance: float = 0.05  # m: vertices must lie this far below the camera


@dataclass(frozen=True)
class LoopConfig:
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    limits: MeshLimits = field(default_factory=MeshLimits)
    rollouts_timeout_s: float = 120.0
    goal_timeout_s: float = 300.0  # no response, feedback or result for this long: the goal is lost
    retry_delay_s: float = 1.0
    max_actions: int = 0  # finished goals (or dry-run decisions) before DONE; 0 = never
    dry_run: bool = False
    method: str = "medor"
    # when the no-op is predicted best, sample and roll out new candidates on the same mesh up to this
    # many times before sending the no-op (0: send it at once, the paper)
    noop_resamples: int = 0
    # decisions in a row whose rollouts failed (error, malformed answer, time-out, unscorable) before
    # the loop publishes a FAILED decision and stops planning; 0: retry for ever
    max_failures: int = 3


def loop_config_from_parameters(values: Mapping) -> LoopConfig:
    """The loop's configuration from planner_node's parameter values ({name: value} of its
    ``PARAMETERS``, as the node declares them or as ``medor_core.parameters.resolve_parameters`` gives
    them without a node), so the node and a runner that starts it (medor-eval says what it planned
    with) read them one way. ValueError naming ``<task>_models`` and its bad entry."""
    sampler = SamplerConfig(num_candidates=values["num_candidates"], include_noop=values["include_noop"],
                            pick_strategy=values["pick_strategy"],
                            distance_range=(SamplerConfig.distance_range[0], values["max_place_distance"]),
                            outward_probability=values["outward_probability"],
                            outward_spread_deg=values["outward_spread_deg"],
                            fold_probability=values["fold_probability"],
                            fold_spread_deg=values["fold_spread_deg"],
                            goal_probability=values["goal_probability"],
                            goal_pick_probability=values["goal_pick_probability"])
    table = f"{values['task']}_models"
    planner = PlannerConfig(task=values["task"], sampler=sampler, flattening_reward=values["flattening_reward"],
                            coverage_radius=values["coverage_radius"],
                            category_models=parse_model_choices(values[table], table,
                                                                rewards=values["task"] == "flattening"))
    limits = MeshLimits(max_vertices=values["max_vertices"], max_abs_coordinate=values["max_abs_coordinate"])
    return LoopConfig(planner=planner, limits=limits, rollouts_timeout_s=values["rollouts_timeout_s"],
                      goal_timeout_s=values["goal_timeout_s"], retry_delay_s=values["retry_delay_s"],
                      max_actions=values["max_actions"], dry_run=values["dry_run"], method=values["method"],
                      noop_resamples=values["noop_resamples"], max_failures=values["max_failures"])


# --- events ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraUpdate:
    camera: PinholeCamera


@dataclass(frozen=True)
class MeshUpdate:
    mesh: ClothMesh


@dataclass(frozen=True)
class RolloutsDone:
    """The answer to request ``request_id``: a result, or an error text; ``refused``: the service
    refused the request for good (sending it again gets the same answer)."""

    request_id: int
    result: RolloutResult | None = None
    error: str = ""
    refused: bool = False


@dataclass(frozen=True)
class GoalAccepted:
    request_id: int
    goal_id: str = ""


@dataclass(frozen=True)
class GoalRejected:
    request_id: int
    reason: str = "rejected by the executor"


@dataclass(frozen=True)
class GoalFeedback:
    request_id: int


@dataclass(frozen=True)
class GoalFinished:
    """``state``: SUCCEEDED, ABORTED or CANCELED (the action's goal status)."""

    request_id: int
    state: DecisionState
    result: PickPlaceResult


@dataclass(frozen=True)
class PeersChanged:
    dynamics_available: bool
    executor_available: bool


@dataclass(frozen=True)
class Tick:
    pass


# --- commands --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RequestRollouts:
    request_id: int
    request: RolloutRequest


@dataclass(frozen=True)
class SendGoal:
    request_id: int
    action: PickPlaceAction


@dataclass(frozen=True)
class CancelGoal:
    request_id: int


@dataclass(frozen=True)
class PublishDecision:
    decision: PlannerDecision


@dataclass(frozen=True)
class PublishPlan:
    plan: Plan
    frame_id: str


@dataclass(frozen=True)
class Log:
    level: str  # "info", "warning" or "error"
    text: str


@dataclass
class _Pending:
    """The decision in progress."""

    request_id: int
    mesh: ClothMesh
    candidates: Candidates
    sampling_s: float
    requested_at: float
    model: str = ""  # the dynamics model asked for, "" = the service's default
    resamples: int = 0  # candidate sets sampled again because the no-op was predicted best
    earlier_rollouts_s: float = 0.0  # the rollouts of those earlier sets
    screened: int = 0  # > 0: the cascade's second stage, re-rating the best of this many candidates
    screened_noop: float = math.nan  # and the no-op's reward by the first model
    first_plan: Plan | None = None  # the second stage's: the first stage's choice, sent if the second fails
    first_scoring_s: float = 0.0
    decision: PlannerDecision | None = None
    sent_at: float = 0.0
    heard_at: float = 0.0

    def rollouts_s(self, now: float) -> float:
        """The decision's rollout time so far: the earlier sets' and this request's wait."""
        return self.earlier_rollouts_s + now - self.requested_at


def _xyz(point: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in point) + ")"


def mesh_problem(mesh: ClothMesh, camera: PinholeCamera | None, limits: MeshLimits) -> str | None:
    """Why the planner cannot plan on ``mesh``, or None."""
    n = mesh.num_vertices
    if not limits.min_vertices <= n <= limits.max_vertices:
        return f"{n} vertices, outside [{limits.min_vertices}, {limits.max_vertices}]"
    if mesh.num_faces == 0:
        return "no faces"
    if mesh.frame_id != WORLD_FRAME:
        return f"frame_id {mesh.frame_id!r} is not {WORLD_FRAME!r}"
    reach = float(np.abs(mesh.positions[:, :2]).max())
    if reach > limits.max_abs_coordinate:
        return f"a vertex lies {reach:.3g} m from the table origin, beyond {limits.max_abs_coordinate} m"
    low, high = float(mesh.positions[:, 2].min()), float(mesh.positions[:, 2].max())
    if low < limits.min_height:
        return f"a vertex lies at z = {low:.3g} m, under the table"
    if camera is not None:
        ceiling = float(camera.world_from_camera[2, 3]) - limits.camera_clearance
        if high > ceiling:
            return f"a vertex lies at z = {high:.3g} m, above {ceiling:.3g} m (the camera is at " \
                   f"{camera.world_from_camera[2, 3]:.3g} m)"
    if mesh.rest_positions is not None and np.abs(mesh.rest_positions).max() > limits.max_abs_coordinate:
        return f"rest_positions reach beyond {limits.max_abs_coordinate} m"
    return None


class PlannerLoop:
    """See the module docstring. ``clock()`` returns monotonic seconds; ``rng`` seeds the sampler."""

    def __init__(self, config: LoopConfig, rng: np.random.Generator, clock: Callable[[], float],
                 dynamics_available: bool = False, executor_available: bool = False):
        self.config = config
        self.rng = rng
        self.clock = clock
        self.phase = Phase.WAITING_FOR_MESH
        self.camera: PinholeCamera | None = None
        self.mesh: ClothMesh | None = None
        self.ready_after_ns = -1  # plan on meshes stamped at or after this
        self.retry_not_before = -math.inf
        self.dynamics_available = dynamics_available
        self.executor_available = executor_available or config.dry_run
        self.pending: _Pending | None = None
        self.decisions = 0  # decisions made (the next one's index)
        self.finished = 0  # goals that ended (dry run: decisions)
        self.dropped_meshes = 0
        self.failures = 0  # decisions in a row whose rollouts failed
        self._next_request = 0
        self._waiting_said = ""

    # -- public ----------------------------------------------------------------------------------
    def handle(self, event) -> list:
        """Take one event; returns the commands to carry out, in order."""
        handler = {CameraUpdate: self._on_camera, MeshUpdate: self._on_mesh, RolloutsDone: self._on_rollouts,
                   GoalAccepted: self._on_accepted, GoalRejected: self._on_rejected, GoalFeedback: self._on_feedback,
                   GoalFinished: self._on_finished, PeersChanged: self._on_peers, Tick: self._on_tick}[type(event)]
        commands = handler(event)
        return commands + self._maybe_plan()

    def update_config(self, config: LoopConfig) -> list:
        """Parameters changed at run time: take effect from the next decision (the pending one keeps
        its own); a loop BLOCKED by refused rollouts plans again. Returns the commands to carry out."""
        self.config = config
        if self.phase != Phase.BLOCKED:
            return []
        self.phase = Phase.WAITING_FOR_MESH
        self.failures = 0
        return [Log("info", "parameters changed: planning again")] + self._maybe_plan()

    # -- events ----------------------------------------------------------------------------------
    def _on_camera(self, event: CameraUpdate) -> list:
        self.camera = event.camera
        return []

    def _on_mesh(self, event: MeshUpdate) -> list:
        problem = mesh_problem(event.mesh, self.camera, self.config.limits)
        if problem is not None:
            self.dropped_meshes += 1
            return [Log("warning", f"dropped a mesh (stamp {event.mesh.stamp_ns}): {problem}")]
        if self.mesh is None or event.mesh.stamp_ns >= self.mesh.stamp_ns:
            self.mesh = event.mesh
        return []

    def _on_rollouts(self, event: RolloutsDone) -> list:
        pending = self.pending
        if self.phase != Phase.WAITING_FOR_ROLLOUTS or pending is None or event.request_id != pending.request_id:
            return []  # an answer we gave up on
        rollouts_s = pending.rollouts_s(self.clock())
        if event.refused:
            return self._block(pending, event.error or "refused without a reason", rollouts_s)
        problem = event.error or self._result_problem(event.result, pending)
        if problem:
            return self._fail(f"rollouts failed: {problem}")
        begin = self.clock()
        try:
            plan = best_plan(pending.mesh, pending.candidates, event.result, self.config.planner, self.config.method)
        except InvalidDataError as error:  # e.g. canonicalization on a mesh without rest pose
            return self._fail(f"cannot score the rollouts: {error}")
        scoring_s = self.clock() - begin
        self.failures = 0
        noop_won = pending.candidates.has_noop and int(np.argmax(plan.rewards)) == len(plan.rewards) - 1
        if noop_won and pending.resamples < self.config.noop_resamples:
            return [Log("info", f"decision {self.decisions}: the no-op is predicted best ({plan.reward:.4f}); "
                                f"sampling new candidates ({pending.resamples + 1} of {self.config.noop_resamples})"),
                    self._request_rollouts(pending.mesh, resamples=pending.resamples + 1,
                                           earlier_rollouts_s=rollouts_s, earlier_sampling_s=pending.sampling_s)]
        rerank = self.config.planner.rerank_for(pending.mesh.category)
        if rerank is not None and not pending.screened:
            return [self._request_second_stage(pending, plan, rerank, rollouts_s, scoring_s)]
        if pending.screened:
            noop, how = pending.screened_noop, (f"by {self._first_model(pending)}), {pending.screened} candidates "
                                                f"rolled out and the best {len(pending.candidates.picks)} again "
                                                f"with {pending.model}")
        else:
            noop = float(plan.rewards[-1]) if pending.candidates.has_noop else math.nan
            how = f"), {len(pending.candidates.picks)} candidates rolled out with {pending.model or 'the default model'}"
        return self._decide(pending, plan, noop, pending.screened or len(pending.candidates.picks), how, rollouts_s,
                            scoring_s)

    def _decide(self, pending: _Pending, plan: Plan, noop: float, rolled_out: int, how: str, rollouts_s: float,
                scoring_s: float) -> list:
        """Publish the decision for ``plan`` and send its action (dry run: only publish); ``how``
        ends the log's no-op bracket and says what was rolled out with which model."""
        decision = PlannerDecision(index=self.decisions, action=plan.action, noop_reward=noop,
                                   num_candidates=rolled_out, mesh_source=pending.mesh.source,
                                   sampling_s=pending.sampling_s, rollouts_s=rollouts_s, scoring_s=scoring_s,
                                   stamp_ns=pending.mesh.stamp_ns)
        self.decisions += 1
        commands = [PublishPlan(plan, pending.mesh.frame_id),
                    Log("info", f"decision {decision.index}: pick {_xyz(plan.action.pick)} place "
                                f"{_xyz(plan.action.place)}, predicted reward {plan.reward:.4f} "
                                f"(no-op {noop:.4f}{how} in {rollouts_s:.1f} s, scoring {scoring_s:.1f} s"
                                + (f", after {pending.resamples} resample(s) of a winning no-op" if pending.resamples
                                   else "")
                                + (f" ({self.config.planner.reward_for(pending.mesh.category)} reward)"
                                   if self.config.planner.task == "flattening" else ""))]
        if self.config.dry_run:
            self.pending = None
            self.ready_after_ns = pending.mesh.stamp_ns + 1
            self.finished += 1
            self.phase = self._next_phase()
            return commands + [PublishDecision(replace(decision, state=DecisionState.NOT_SENT))]
        pending.decision = decision
        pending.sent_at = pending.heard_at = self.clock()
        self.phase = Phase.WAITING_FOR_GOAL_RESPONSE
        return commands + [PublishDecision(decision), SendGoal(pending.request_id, plan.action)]

    def _on_accepted(self, event: GoalAccepted) -> list:
        if self._is_current_goal(event.request_id) and self.phase == Phase.WAITING_FOR_GOAL_RESPONSE:
            self.phase = Phase.EXECUTING
            self.pending.heard_at = self.clock()
            self.pending.decision = replace(self.pending.decision, goal_id=event.goal_id)
        return []

    def _on_rejected(self, event: GoalRejected) -> list:
        if not self._is_current_goal(event.request_id):
            return []
        return self._end_goal(DecisionState.REJECTED, PickPlaceOutcome.SUCCEEDED, event.reason, retry=True)

    def _on_feedback(self, event: GoalFeedback) -> list:
        if self._is_current_goal(event.request_id):
            self.pending.heard_at = self.clock()
        return []

    def _on_finished(self, event: GoalFinished) -> list:
        if not self._is_current_goal(event.request_id):
            return []
        stamp = event.result.first_frame_stamp_ns
        commands = self._end_goal(event.state, event.result.outcome, event.result.reason, retry=False,
                                  first_frame_stamp_ns=stamp)
        self.finished += 1
        self.phase = self._next_phase()
        return commands

    def _on_peers(self, event: PeersChanged) -> list:
        commands = []
        if self.dynamics_available and not event.dynamics_available:
            commands.append(Log("warning", "the dynamics service vanished"))
        elif event.dynamics_available and not self.dynamics_available:
            commands.append(Log("info", "the dynamics service is available"))
            if self.phase == Phase.BLOCKED:  # restarted, perhaps with other limits or models
                self.phase = Phase.WAITING_FOR_MESH
                self.failures = 0
                commands.append(Log("info", "the dynamics service is back: planning again"))
        if not self.config.dry_run:
            if self.executor_available and not event.executor_available:
                commands.append(Log("warning", "the pick-and-place executor vanished"))
            elif event.executor_available and not self.executor_available:
                commands.append(Log("info", "the pick-and-place executor is available"))
        self.dynamics_available = event.dynamics_available
        self.executor_available = event.executor_available or self.config.dry_run
        if self.phase == Phase.WAITING_FOR_ROLLOUTS and not self.dynamics_available:
            if self.pending.screened:  # the first stage's choice stands; the executor may still take it
                commands += self._fall_back("the dynamics service vanished")
            else:
                commands += self._give_up("the dynamics service vanished while rolling out; planning again when it "
                                          "is back")
        elif self.phase in (Phase.WAITING_FOR_GOAL_RESPONSE, Phase.EXECUTING) and not self.executor_available:
            commands += self._end_goal(DecisionState.LOST, PickPlaceOutcome.ERROR,
                                       "the executor vanished during the goal; planning again when it is back",
                                       retry=True)
        return commands

    def _on_tick(self, _event: Tick) -> list:
        now = self.clock()
        if self.phase == Phase.WAITING_FOR_ROLLOUTS and now - self.pending.requested_at > self.config.rollouts_timeout_s:
            return self._fail(f"the dynamics service did not answer within {self.config.rollouts_timeout_s} s")
        if (self.phase in (Phase.WAITING_FOR_GOAL_RESPONSE, Phase.EXECUTING)
                and now - self.pending.heard_at > self.config.goal_timeout_s):
            request_id = self.pending.request_id
            return [CancelGoal(request_id)] + self._end_goal(
                DecisionState.LOST, PickPlaceOutcome.ERROR,
                f"nothing heard from the executor for {self.config.goal_timeout_s} s; planning again", retry=True)
        return []

    # -- helpers ---------------------------------------------------------------------------------
    def _is_current_goal(self, request_id: int) -> bool:
        return (self.pending is not None and self.pending.request_id == request_id
                and self.phase in (Phase.WAITING_FOR_GOAL_RESPONSE, Phase.EXECUTING))

    def _next_phase(self) -> Phase:
        limit = self.config.max_actions
        return Phase.DONE if limit and self.finished >= limit else Phase.WAITING_FOR_MESH

    def _result_problem(self, result: RolloutResult | None, pending: _Pending) -> str | None:
        if result is None:
            return "no result"
        expected = (len(pending.candidates.picks), pending.mesh.num_vertices, 3)
        if result.final_positions.shape != expected:
            return f"final_positions has shape {result.final_positions.shape}, expected {expected}"
        if not np.isfinite(result.final_positions).all():
            return "final_positions contains non-finite values"
        return None

    def _give_up(self, reason: str) -> list:
        """End the rollouts in progress; plan again after the retry delay."""
        self.pending = None
        self.phase = Phase.WAITING_FOR_MESH
        self.retry_not_before = self.clock() + self.config.retry_delay_s
        return [Log("error", reason)]

    def _fail(self, reason: str) -> list:
        """The rollouts in progress failed for ``reason``. A second stage falls back to the first
        stage's choice; a first stage is planned again after the retry delay, or, the
        ``max_failures``-th decision in a row to fail, published as FAILED and planning stops."""
        pending = self.pending
        if pending.screened:
            return self._fall_back(reason)
        self.failures += 1
        limit = self.config.max_failures
        if not limit or self.failures < limit:
            return self._give_up(reason + (f" ({self.failures} of {limit} in a row before planning stops)" if limit
                                           else ""))
        rollouts_s = pending.rollouts_s(self.clock())
        return self._stop(pending, DecisionState.FAILED, f"{limit} decisions in a row failed, the last: {reason}",
                          rollouts_s, "Planning stopped until the planner's parameters change or the dynamics "
                                      "service restarts (its log says why its model fails)")

    def _fall_back(self, reason: str) -> list:
        """The cascade's second stage failed: decide with the first stage's choice (its time and
        scoring kept as they were, the wait for the second stage counted into the rollouts)."""
        pending = self.pending
        first = self._first_model(pending)
        rollouts_s = pending.rollouts_s(self.clock()) - pending.first_scoring_s
        warning = Log("warning", f"decision {self.decisions}: the second stage ({pending.model} over the best "
                                 f"{len(pending.candidates.picks)}) failed: {reason}; sending {first}'s choice")
        how = f"), {pending.screened} candidates rolled out with {first} (the second stage failed)"
        return [warning] + self._decide(pending, pending.first_plan, pending.screened_noop, pending.screened, how,
                                        rollouts_s, pending.first_scoring_s)

    def _block(self, pending: _Pending, reason: str, rollouts_s: float) -> list:
        """The service refused the decision's rollouts for good: publish the decision as REFUSED and
        stop planning (retrying the same request would be refused again, forever)."""
        task = self.config.planner.task
        return self._stop(pending, DecisionState.REFUSED, f"the dynamics service refused the rollouts: {reason}",
                          rollouts_s, f"Planning stopped until the planner's parameters change (num_candidates, "
                                      f"{task}_models) or the dynamics service restarts (its max_actions, "
                                      "max_vertex_rollouts, extra_models)")

    def _stop(self, pending: _Pending, state: DecisionState, reason: str, rollouts_s: float, advice: str) -> list:
        """Publish the decision as ``state`` (no action chosen) and stop planning (phase BLOCKED)."""
        decision = PlannerDecision(index=self.decisions, action=PickPlaceAction(np.zeros(3), np.zeros(3),
                                                                                method=self.config.method),
                                   num_candidates=len(pending.candidates.picks), mesh_source=pending.mesh.source,
                                   sampling_s=pending.sampling_s, rollouts_s=rollouts_s, state=state,
                                   reason=reason, stamp_ns=pending.mesh.stamp_ns)
        self.decisions += 1
        self.pending = None
        self.phase = Phase.BLOCKED
        return [PublishDecision(decision),
                Log("error", f"decision {decision.index}: {state.name.lower()}: {decision.num_candidates} candidates "
                             f"with {pending.model or 'the default model'}: {reason}. {advice}")]

    def _end_goal(self, state: DecisionState, outcome: PickPlaceOutcome, reason: str, retry: bool,
                  first_frame_stamp_ns: int = 0) -> list:
        pending = self.pending
        decision = replace(pending.decision, state=state, outcome=outcome, reason=reason,
                           execution_s=self.clock() - pending.sent_at, first_frame_stamp_ns=first_frame_stamp_ns)
        self.pending = None
        self.phase = Phase.WAITING_FOR_MESH
        if retry:  # the same mesh may be planned on again
            self.ready_after_ns = pending.mesh.stamp_ns
            self.retry_not_before = self.clock() + self.config.retry_delay_s
        else:  # a frame taken after the goal
            self.ready_after_ns = first_frame_stamp_ns if first_frame_stamp_ns > 0 else pending.mesh.stamp_ns + 1
        level = "info" if state == DecisionState.SUCCEEDED else "warning"
        text = f"decision {decision.index}: {state.name.lower()}" + (f": {reason}" if reason else "")
        return [PublishDecision(decision), Log(level, text)]

    def _maybe_plan(self) -> list:
        if self.phase != Phase.WAITING_FOR_MESH:
            return []
        waiting = self._waiting_for()
        if waiting:
            if waiting != self._waiting_said and waiting != "a new mesh":
                self._waiting_said = waiting
                return [Log("info", f"waiting for {waiting}")]
            return []
        self._waiting_said = ""
        return [self._request_rollouts(self.mesh)]

    def _request_rollouts(self, mesh: ClothMesh, resamples: int = 0, earlier_rollouts_s: float = 0.0,
                          earlier_sampling_s: float = 0.0) -> RequestRollouts:
        """Sample candidates on ``mesh`` and ask for their rollouts (the decision's first set, or a
        resample after the no-op was predicted best)."""
        begin = self.clock()
        planner = self.config.planner
        candidates = sample_candidates(mesh, self.camera, self.rng, planner)
        request_id = self._next_request
        self._next_request += 1
        model = planner.model_for(mesh.category)
        self.pending = _Pending(request_id, mesh, candidates, sampling_s=earlier_sampling_s + self.clock() - begin,
                                requested_at=self.clock(), model=model, resamples=resamples,
                                earlier_rollouts_s=earlier_rollouts_s)
        self.phase = Phase.WAITING_FOR_ROLLOUTS
        return RequestRollouts(request_id, rollout_request(mesh, candidates, model))

    def _request_second_stage(self, pending: _Pending, plan: Plan, rerank: tuple[str, int],
                              rollouts_s: float, scoring_s: float) -> RequestRollouts:
        """A cascade's second stage: roll out the first stage's best candidates again with the second
        model (its rollouts and scoring counted into the decision's rollout time); ``plan``, the first
        stage's choice, is kept to send if the second stage fails."""
        model, top = rerank
        rewards = plan.rewards
        finalists = shortlist(pending.candidates, rewards, top)
        request_id = self._next_request
        self._next_request += 1
        self.pending = _Pending(request_id, pending.mesh, finalists, sampling_s=pending.sampling_s,
                                requested_at=self.clock(), model=model, resamples=pending.resamples,
                                earlier_rollouts_s=rollouts_s + scoring_s, screened=len(pending.candidates.picks),
                                screened_noop=float(rewards[-1]) if pending.candidates.has_noop else math.nan,
                                first_plan=plan, first_scoring_s=scoring_s)
        return RequestRollouts(request_id, rollout_request(pending.mesh, finalists, model))

    def _first_model(self, pending: _Pending) -> str:
        return self.config.planner.model_for(pending.mesh.category) or "the default model"

    def _waiting_for(self) -> str:
        if self.camera is None:
            return "the camera (CameraInfo and camera pose)"
        if self.mesh is None:
            return "a mesh"
        if self.mesh.stamp_ns < self.ready_after_ns:
            return "a new mesh"
        if self.clock() < self.retry_not_before:
            return "a new mesh"  # retry delay: quiet
        if not self.dynamics_available:
            return "the dynamics service"
        if not self.executor_available:
            return "the pick-and-place executor"
        return ""
