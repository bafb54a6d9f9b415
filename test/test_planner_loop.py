"""PlannerLoop without rclpy: events in, commands out, on a hand-driven clock."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from medor_core.camera import PinholeCamera
from medor_core.types import DecisionState, PickPlaceOutcome, PickPlaceResult, RolloutResult
from medor_planner import loop as L
from medor_planner.planner import PlannerConfig
from medor_planner.sampler import SamplerConfig
from test_xpbd import flat_sheet

CAMERA = PinholeCamera.top_down()
K = 8


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def make_loop(**overrides) -> tuple[L.PlannerLoop, Clock]:
    config = L.LoopConfig(planner=PlannerConfig(sampler=SamplerConfig(num_candidates=K)), rollouts_timeout_s=10.0,
                          goal_timeout_s=20.0, retry_delay_s=1.0)
    clock = Clock()
    loop = L.PlannerLoop(dataclasses.replace(config, **overrides), np.random.default_rng(0), clock,
                         dynamics_available=True, executor_available=True)
    return loop, clock


def sheet(stamp: int):
    return dataclasses.replace(flat_sheet(5, 0.1), stamp_ns=stamp)


def of(commands, kind) -> list:
    return [c for c in commands if isinstance(c, kind)]


BEST = 3


def answer(request: L.RequestRollouts) -> L.RolloutsDone:
    """Rollouts where every candidate but BEST crumples the mesh into a point (the no-op keeps it as it is)."""
    positions = request.request.mesh.positions.astype(np.float64)
    finals = np.repeat(positions.mean(axis=0, keepdims=True)[None], request.request.num_actions, axis=0)
    finals = np.broadcast_to(finals, (request.request.num_actions,) + positions.shape).copy()
    finals[BEST] = finals[-1] = positions
    return L.RolloutsDone(request.request_id, RolloutResult(finals.astype(np.float32)))


def start(loop) -> L.RequestRollouts:
    loop.handle(L.CameraUpdate(CAMERA))
    [request] = of(loop.handle(L.MeshUpdate(sheet(10))), L.RequestRollouts)
    return request


def test_a_mesh_and_a_camera_start_a_decision_with_k_candidates_and_a_noop():
    loop, _ = make_loop()
    assert of(loop.handle(L.MeshUpdate(sheet(10))), L.RequestRollouts) == []  # no camera yet
    [request] = of(loop.handle(L.CameraUpdate(CAMERA)), L.RequestRollouts)
    assert request.request.num_actions == K + 1 and loop.phase == L.Phase.WAITING_FOR_ROLLOUTS


def test_rollouts_lead_to_a_published_decision_and_a_goal_with_the_best_candidate():
    loop, clock = make_loop()
    request = start(loop)
    clock.now += 2.0
    commands = loop.handle(answer(request))
    [decision] = [c.decision for c in of(commands, L.PublishDecision)]
    [goal] = of(commands, L.SendGoal)
    assert decision.state == DecisionState.DECIDED and decision.rollouts_s == pytest.approx(2.0)
    assert decision.num_candidates == K + 1 and decision.stamp_ns == 10
    np.testing.assert_array_equal(goal.action.pick, request.request.picks[BEST])  # ties go to the first
    assert of(commands, L.PublishPlan) and loop.phase == L.Phase.WAITING_FOR_GOAL_RESPONSE


def noop_wins(request: L.RequestRollouts) -> L.RolloutsDone:
    """Rollouts where every candidate crumples the mesh into a point and the no-op keeps it."""
    done = answer(request)
    finals = done.result.final_positions.copy()
    finals[BEST] = finals[0]
    return L.RolloutsDone(done.request_id, RolloutResult(finals))


def test_a_winning_noop_is_sampled_again_up_to_noop_resamples_times_then_sent():
    loop, clock = make_loop(noop_resamples=2)
    first = start(loop)
    clock.now += 2.0
    commands = loop.handle(noop_wins(first))
    [second] = of(commands, L.RequestRollouts)
    assert not of(commands, L.SendGoal) and not of(commands, L.PublishDecision)
    assert "the no-op is predicted best" in of(commands, L.Log)[0].text and "(1 of 2)" in of(commands, L.Log)[0].text
    assert second.request_id != first.request_id and second.request.mesh is first.request.mesh
    assert not np.array_equal(second.request.picks, first.request.picks)  # new candidates on the same mesh
    assert loop.handle(answer(first)) == []  # the earlier set's answer, again: ignored
    clock.now += 3.0
    [third] = of(loop.handle(noop_wins(second)), L.RequestRollouts)
    clock.now += 4.0
    commands = loop.handle(noop_wins(third))  # the third no-op is sent
    [decision] = [c.decision for c in of(commands, L.PublishDecision)]
    [goal] = of(commands, L.SendGoal)
    np.testing.assert_array_equal(goal.action.pick, goal.action.place)  # the no-op
    assert decision.rollouts_s == pytest.approx(9.0)  # the three sets' rollouts
    assert "after 2 resample(s) of a winning no-op" in of(commands, L.Log)[0].text

    loop, _ = make_loop(noop_resamples=2)  # a candidate that beats the no-op on a resample is sent
    [second] = of(loop.handle(noop_wins(start(loop))), L.RequestRollouts)
    [goal] = of(loop.handle(answer(second)), L.SendGoal)
    np.testing.assert_array_equal(goal.action.pick, second.request.picks[BEST])
    loop, _ = make_loop()  # the paper's planner: the no-op is sent at once
    assert of(loop.handle(noop_wins(start(loop))), L.SendGoal)


def test_after_a_goal_the_loop_plans_on_the_frame_its_result_names_and_not_before():
    loop, _ = make_loop()
    request = start(loop)
    [goal] = of(loop.handle(answer(request)), L.SendGoal)
    loop.handle(L.GoalAccepted(goal.request_id, "abc"))
    assert of(loop.handle(L.MeshUpdate(sheet(20))), L.RequestRollouts) == []  # executing: no planning
    commands = loop.handle(L.GoalFinished(goal.request_id, DecisionState.SUCCEEDED,
                                          PickPlaceResult(PickPlaceOutcome.SUCCEEDED, "", first_frame_stamp_ns=30)))
    [finished] = [c.decision for c in of(commands, L.PublishDecision)]
    assert finished.state == DecisionState.SUCCEEDED and finished.goal_id == "abc" and finished.first_frame_stamp_ns == 30
    assert of(commands, L.RequestRollouts) == []  # the newest mesh (20) was taken before the action ended
    [again] = of(loop.handle(L.MeshUpdate(sheet(30))), L.RequestRollouts)
    assert again.request.mesh.stamp_ns == 30


def test_a_frame_published_before_the_result_is_planned_on_at_once():
    loop, _ = make_loop()
    [goal] = of(loop.handle(answer(start(loop))), L.SendGoal)
    loop.handle(L.GoalAccepted(goal.request_id))
    loop.handle(L.MeshUpdate(sheet(30)))  # the executor publishes the frame, then returns the result
    commands = loop.handle(L.GoalFinished(goal.request_id, DecisionState.SUCCEEDED,
                                          PickPlaceResult(PickPlaceOutcome.SUCCEEDED, first_frame_stamp_ns=30)))
    assert [c.request.mesh.stamp_ns for c in of(commands, L.RequestRollouts)] == [30]


def test_max_actions_ends_the_loop():
    loop, _ = make_loop(max_actions=1)
    [goal] = of(loop.handle(answer(start(loop))), L.SendGoal)
    loop.handle(L.GoalAccepted(goal.request_id))
    loop.handle(L.GoalFinished(goal.request_id, DecisionState.ABORTED,
                               PickPlaceResult(PickPlaceOutcome.NOTHING_TO_PICK, "nothing", 30)))
    assert loop.phase == L.Phase.DONE
    assert of(loop.handle(L.MeshUpdate(sheet(40))), L.RequestRollouts) == []


def test_rollouts_that_time_out_are_given_up_and_planned_again_after_the_retry_delay():
    loop, clock = make_loop()
    request = start(loop)
    clock.now += 11.0
    commands = loop.handle(L.Tick())
    assert any("did not answer within 10.0 s" in c.text for c in of(commands, L.Log))
    assert of(commands, L.RequestRollouts) == [] and loop.phase == L.Phase.WAITING_FOR_MESH
    assert loop.handle(answer(request)) == []  # the late answer is ignored
    clock.now += 1.5
    [again] = of(loop.handle(L.Tick()), L.RequestRollouts)
    assert again.request_id != request.request_id and again.request.mesh.stamp_ns == 10


@pytest.mark.parametrize("bad", ["zero actions", "zero vertices", "more rollouts", "nan", "error"])
def test_malformed_rollout_answers_are_dropped_with_the_reason(bad):
    loop, _ = make_loop()
    request = start(loop)
    n = request.request.mesh.num_vertices
    finals = {"zero actions": np.zeros((0, n, 3)), "zero vertices": np.zeros((K + 1, 0, 3)),
              "more rollouts": np.zeros((K + 5, n, 3)), "nan": np.full((K + 1, n, 3), np.nan)}
    if bad == "error":
        event = L.RolloutsDone(request.request_id, error="the model failed")
    elif bad == "nan":
        event = L.RolloutsDone(request.request_id, RolloutResult.__new__(RolloutResult))
        object.__setattr__(event.result, "final_positions", finals[bad].astype(np.float32))
    else:
        event = L.RolloutsDone(request.request_id, RolloutResult(finals[bad].astype(np.float32)))
    commands = loop.handle(event)
    assert of(commands, L.SendGoal) == [] and any("rollouts failed" in c.text for c in of(commands, L.Log))
    assert loop.phase == L.Phase.WAITING_FOR_MESH


def test_a_vanished_dynamics_service_ends_the_wait_and_its_return_restarts_planning():
    loop, clock = make_loop()
    start(loop)
    commands = loop.handle(L.PeersChanged(dynamics_available=False, executor_available=True))
    assert loop.phase == L.Phase.WAITING_FOR_MESH and any("vanished" in c.text for c in of(commands, L.Log))
    clock.now += 2.0
    assert of(loop.handle(L.Tick()), L.RequestRollouts) == []  # still gone
    commands = loop.handle(L.PeersChanged(dynamics_available=True, executor_available=True))
    assert [c.text for c in of(commands, L.Log)] == ["the dynamics service is available"]
    [again] = of(commands, L.RequestRollouts)
    assert again.request.mesh.stamp_ns == 10
    assert of(loop.handle(L.PeersChanged(dynamics_available=True, executor_available=True)), L.Log) == []  # said once


def test_a_vanished_executor_loses_the_goal_and_the_loop_plans_again_when_it_is_back():
    loop, clock = make_loop()
    [goal] = of(loop.handle(answer(start(loop))), L.SendGoal)
    loop.handle(L.GoalAccepted(goal.request_id))
    commands = loop.handle(L.PeersChanged(dynamics_available=True, executor_available=False))
    [lost] = [c.decision for c in of(commands, L.PublishDecision)]
    assert lost.state == DecisionState.LOST and "vanished" in lost.reason
    assert loop.handle(L.GoalFinished(goal.request_id, DecisionState.SUCCEEDED,
                                      PickPlaceResult(PickPlaceOutcome.SUCCEEDED))) == []  # too late: ignored
    clock.now += 2.0
    assert of(loop.handle(L.Tick()), L.RequestRollouts) == []
    commands = loop.handle(L.PeersChanged(True, True))
    assert [c.text for c in of(commands, L.Log)] == ["the pick-and-place executor is available"]
    assert of(commands, L.RequestRollouts)


def test_a_goal_that_hears_nothing_is_canceled_and_planned_again():
    loop, clock = make_loop()
    [goal] = of(loop.handle(answer(start(loop))), L.SendGoal)
    loop.handle(L.GoalAccepted(goal.request_id))
    clock.now += 15.0
    loop.handle(L.GoalFeedback(goal.request_id))  # feedback keeps it alive
    clock.now += 15.0
    assert of(loop.handle(L.Tick()), L.CancelGoal) == []
    clock.now += 6.0
    commands = loop.handle(L.Tick())
    assert of(commands, L.CancelGoal) and [c.decision.state for c in of(commands, L.PublishDecision)] == [
        DecisionState.LOST]
    clock.now += 1.5
    assert of(loop.handle(L.Tick()), L.RequestRollouts)


def test_a_mesh_of_a_category_with_its_own_model_asks_for_it_with_its_candidates():
    from medor_planner.planner import ModelChoice

    loop, _ = make_loop(planner=PlannerConfig(sampler=SamplerConfig(num_candidates=K),
                                              category_models={"Shirt": ModelChoice("mujoco", 3)}))
    loop.handle(L.CameraUpdate(CAMERA))
    [request] = of(loop.handle(L.MeshUpdate(dataclasses.replace(sheet(10), category="Shirt"))), L.RequestRollouts)
    assert request.request.model == "mujoco" and request.request.num_actions == 3 + 1
    logs = [c.text for c in loop.handle(answer(request)) if isinstance(c, L.Log)]
    assert any("4 candidates rolled out with mujoco" in text for text in logs), logs
    other, _ = make_loop()
    default = start(other).request
    assert default.model == "" and default.num_actions == K + 1


def test_a_cascade_asks_the_second_model_for_the_first_ones_best_and_sends_its_choice():
    from medor_planner.planner import ModelChoice

    loop, clock = make_loop(planner=PlannerConfig(sampler=SamplerConfig(num_candidates=K), category_models={
        "Trousers": ModelChoice("xpbd", K, rerank_model="mujoco", rerank_top=2)}))
    loop.handle(L.CameraUpdate(CAMERA))
    [first] = of(loop.handle(L.MeshUpdate(dataclasses.replace(sheet(10), category="Trousers"))), L.RequestRollouts)
    assert first.request.model == "xpbd" and first.request.num_actions == K + 1
    clock.now += 2.0
    [second] = of(loop.handle(answer(first)), L.RequestRollouts)  # BEST first, then candidate 0 (ties: the first)
    assert second.request.model == "mujoco" and second.request_id != first.request_id
    np.testing.assert_array_equal(second.request.picks, first.request.picks[[BEST, 0]])
    assert loop.phase == L.Phase.WAITING_FOR_ROLLOUTS
    assert loop.handle(answer(first)) == []  # the first stage's answer again: not the one awaited now
    clock.now += 1.0
    positions = second.request.mesh.positions.astype(np.float32)
    finals = np.stack([positions, np.repeat(positions.mean(axis=0, keepdims=True), len(positions), axis=0)])
    commands = loop.handle(L.RolloutsDone(second.request_id, RolloutResult(finals)))  # mujoco keeps BEST
    [decision] = [c.decision for c in of(commands, L.PublishDecision)]
    [goal] = of(commands, L.SendGoal)
    np.testing.assert_array_equal(goal.action.pick, first.request.picks[BEST])
    assert decision.num_candidates == K + 1 and decision.rollouts_s == pytest.approx(3.0)
    logs = [c.text for c in commands if isinstance(c, L.Log)]
    assert any(f"by xpbd), {K + 1} candidates rolled out and the best 2 again with mujoco" in text
               for text in logs), logs


def test_a_canonicalization_decision_pulls_towards_the_goal_when_asked():
    from medor_planner.planner import canonical_goals
    from test_planner import trousers_sheet

    mesh = dataclasses.replace(trousers_sheet((0.0, 0.3)), stamp_ns=10)
    loop, _ = make_loop(planner=PlannerConfig(task="canonicalization", sampler=SamplerConfig(
        num_candidates=K, include_noop=False, goal_probability=1.0)))
    loop.handle(L.CameraUpdate(CAMERA))
    [request] = of(loop.handle(L.MeshUpdate(mesh)), L.RequestRollouts)
    wanted = request.request
    target = canonical_goals(mesh)[0, wanted.pick_vertices, :2] - wanted.picks[:, :2]
    np.testing.assert_allclose(wanted.places[:, :2] - wanted.picks[:, :2],
                               target * (0.2 / np.linalg.norm(target, axis=1, keepdims=True)), atol=1e-6)


def test_a_rejected_goal_is_published_and_planned_again_after_the_delay():
    loop, clock = make_loop()
    [goal] = of(loop.handle(answer(start(loop))), L.SendGoal)
    commands = loop.handle(L.GoalRejected(goal.request_id, "busy"))
    assert [c.decision.state for c in of(commands, L.PublishDecision)] == [DecisionState.REJECTED]
    assert of(commands, L.RequestRollouts) == []
    clock.now += 1.5
    assert of(loop.handle(L.Tick()), L.RequestRollouts)


def test_dry_run_publishes_decisions_without_goals_and_waits_for_a_newer_mesh():
    loop, _ = make_loop(dry_run=True)
    commands = loop.handle(answer(start(loop)))
    assert of(commands, L.SendGoal) == []
    assert [c.decision.state for c in of(commands, L.PublishDecision)] == [DecisionState.NOT_SENT]
    assert of(loop.handle(L.MeshUpdate(sheet(10))), L.RequestRollouts) == []
    assert of(loop.handle(L.MeshUpdate(sheet(11))), L.RequestRollouts)


def test_the_same_meshes_and_seed_give_the_same_decisions():
    def run() -> list:
        loop, _ = make_loop(dry_run=True)
        loop.handle(L.CameraUpdate(CAMERA))
        picks = []
        for stamp in (10, 20, 30):
            [request] = of(loop.handle(L.MeshUpdate(sheet(stamp))), L.RequestRollouts)
            [decision] = of(loop.handle(answer(request)), L.PublishDecision)
            picks.append(decision.decision.action.pick)
        return picks

    np.testing.assert_array_equal(run(), run())


@pytest.mark.parametrize("mutate, reason", [
    (lambda p: p[:0], "0 vertices"),
    (lambda p: p + [0.0, 0.0, 0.7], "above"),
    (lambda p: p * 1e30, "from the table origin"),
    (lambda p: np.vstack([p[:-1], [[7.0, 0.0, 0.0]]]), "from the table origin"),
    (lambda p: p - [0.0, 0.0, 0.2], "under the table"),
])
def test_meshes_the_planner_cannot_take_are_dropped_with_the_reason(mutate, reason):
    loop, _ = make_loop()
    loop.handle(L.CameraUpdate(CAMERA))
    mesh = sheet(10)
    positions = mutate(mesh.positions.astype(np.float64))
    faces = mesh.faces if len(positions) else np.zeros((0, 3), np.int64)
    bad = dataclasses.replace(mesh, positions=positions, faces=faces, visibility=None, canonical_coords=None,
                              rest_positions=None)
    commands = loop.handle(L.MeshUpdate(bad))
    assert of(commands, L.RequestRollouts) == []
    assert any(reason in c.text for c in of(commands, L.Log)), [c.text for c in of(commands, L.Log)]
    assert loop.dropped_meshes == 1


def refuse(request: L.RequestRollouts) -> L.RolloutsDone:
    return L.RolloutsDone(request.request_id, error=f"num_actions: {request.request.num_actions} exceeds max_actions 4",
                          refused=True)


def test_rollouts_refused_for_good_publish_a_refused_decision_and_stop_planning():
    loop, clock = make_loop()
    request = start(loop)
    commands = loop.handle(refuse(request))
    [published] = of(commands, L.PublishDecision)
    decision = published.decision
    assert decision.state == DecisionState.REFUSED and decision.state.is_final and decision.index == 0
    assert decision.reason == "the dynamics service refused the rollouts: num_actions: 9 exceeds max_actions 4"
    assert decision.num_candidates == K + 1 and decision.stamp_ns == 10
    [error] = [c for c in of(commands, L.Log) if c.level == "error"]
    assert "Planning stopped until the planner's parameters change (num_candidates, flattening_models)" in error.text
    assert of(commands, L.SendGoal) == [] and loop.phase == L.Phase.BLOCKED
    clock.now += 5.0  # no retry: the same request would be refused again, every retry_delay_s, forever
    assert of(loop.handle(L.Tick()), L.RequestRollouts) == []
    assert of(loop.handle(L.MeshUpdate(sheet(20))), L.RequestRollouts) == []
    assert loop.finished == 0  # a refusal is not an action


def test_a_parameter_change_unblocks_a_refused_loop_with_the_new_candidates():
    loop, _ = make_loop()
    loop.handle(refuse(start(loop)))
    fewer = dataclasses.replace(loop.config, planner=PlannerConfig(sampler=SamplerConfig(num_candidates=3)))
    commands = loop.update_config(fewer)
    assert "parameters changed: planning again" in [c.text for c in of(commands, L.Log)]
    [again] = of(commands, L.RequestRollouts)
    assert again.request.num_actions == 4 and loop.phase == L.Phase.WAITING_FOR_ROLLOUTS
    [published] = of(loop.handle(answer(again)), L.PublishDecision)
    assert published.decision.index == 1 and published.decision.state == DecisionState.DECIDED
    assert loop.update_config(fewer) == []  # not blocked: nothing to do


def test_a_dynamics_service_that_comes_back_unblocks_a_refused_loop():
    loop, _ = make_loop()
    loop.handle(refuse(start(loop)))
    assert of(loop.handle(L.PeersChanged(dynamics_available=True, executor_available=True)), L.RequestRollouts) == []
    loop.handle(L.PeersChanged(dynamics_available=False, executor_available=True))
    assert loop.phase == L.Phase.BLOCKED
    commands = loop.handle(L.PeersChanged(dynamics_available=True, executor_available=True))  # restarted
    assert "the dynamics service is back: planning again" in [c.text for c in of(commands, L.Log)]
    assert len(of(commands, L.RequestRollouts)) == 1


def cascade_loop(**overrides):
    from medor_planner.planner import ModelChoice

    loop, clock = make_loop(planner=PlannerConfig(sampler=SamplerConfig(num_candidates=K), category_models={
        "Trousers": ModelChoice("xpbd", K, rerank_model="mujoco", rerank_top=2)}), **overrides)
    loop.handle(L.CameraUpdate(CAMERA))
    [first] = of(loop.handle(L.MeshUpdate(dataclasses.replace(sheet(10), category="Trousers"))), L.RequestRollouts)
    clock.now += 2.0
    [second] = of(loop.handle(answer(first)), L.RequestRollouts)
    assert second.request.model == "mujoco"
    return loop, clock, first, second


@pytest.mark.parametrize("failure", ["error", "malformed", "time-out", "vanished"])
def test_a_failed_second_stage_sends_the_first_stages_choice(failure):
    # the mujoco model failed on one garment's mesh on every request: the loop used to plan the whole
    # decision again, for ever (medor-eval waited out its 900 s time-out)
    loop, clock, first, second = cascade_loop()
    clock.now += 1.0
    if failure == "error":
        commands = loop.handle(L.RolloutsDone(second.request_id, error="ValueError: repeated vertex in element"))
    elif failure == "malformed":
        n = second.request.mesh.num_vertices
        commands = loop.handle(L.RolloutsDone(second.request_id, RolloutResult(np.zeros((5, n, 3), np.float32))))
    elif failure == "time-out":
        clock.now += 10.0
        commands = loop.handle(L.Tick())
    else:
        commands = loop.handle(L.PeersChanged(dynamics_available=False, executor_available=True))
    [goal] = of(commands, L.SendGoal)
    np.testing.assert_array_equal(goal.action.pick, first.request.picks[BEST])  # xpbd's choice
    [decision] = [c.decision for c in of(commands, L.PublishDecision)]
    assert decision.state == DecisionState.DECIDED and decision.num_candidates == K + 1
    assert decision.noop_reward == pytest.approx(float(of(commands, L.PublishPlan)[0].plan.rewards[-1]))
    warnings = [c.text for c in of(commands, L.Log) if c.level == "warning"]
    assert any("the second stage (mujoco over the best 2) failed" in text and "sending xpbd's choice" in text
               for text in warnings), warnings
    assert loop.phase == L.Phase.WAITING_FOR_GOAL_RESPONSE and loop.failures == 0


def test_a_refused_second_stage_still_blocks_the_loop():
    loop, _, _, second = cascade_loop()
    commands = loop.handle(refuse(second))
    assert [c.decision.state for c in of(commands, L.PublishDecision)] == [DecisionState.REFUSED]
    assert of(commands, L.SendGoal) == [] and loop.phase == L.Phase.BLOCKED


def fail(request: L.RequestRollouts) -> L.RolloutsDone:
    return L.RolloutsDone(request.request_id, error="ValueError: repeated vertex in element")


def test_rollouts_that_fail_max_failures_decisions_in_a_row_publish_a_failed_decision_and_stop():
    loop, clock = make_loop(max_failures=3)
    request = start(loop)
    for attempt in (1, 2):
        commands = loop.handle(fail(request))
        assert of(commands, L.PublishDecision) == [] and loop.phase == L.Phase.WAITING_FOR_MESH
        assert any(f"({attempt} of 3 in a row before planning stops)" in c.text for c in of(commands, L.Log))
        clock.now += 1.5
        [request] = of(loop.handle(L.Tick()), L.RequestRollouts)
    commands = loop.handle(fail(request))
    [decision] = [c.decision for c in of(commands, L.PublishDecision)]
    assert decision.state == DecisionState.FAILED and decision.state.is_final and decision.index == 0
    assert decision.reason == "3 decisions in a row failed, the last: rollouts failed: ValueError: repeated vertex " \
                              "in element"
    assert of(commands, L.SendGoal) == [] and loop.phase == L.Phase.BLOCKED
    clock.now += 5.0
    assert of(loop.handle(L.Tick()), L.RequestRollouts) == []
    from medor_core.types import PlanningRefusedError, finished_decisions

    with pytest.raises(PlanningRefusedError, match="stopped planning at decision 0: 3 decisions in a row") as raised:
        finished_decisions([decision])
    assert raised.value.state == DecisionState.FAILED
    # a restarted dynamics service plans again, counting afresh
    loop.handle(L.PeersChanged(dynamics_available=False, executor_available=True))
    [again] = of(loop.handle(L.PeersChanged(dynamics_available=True, executor_available=True)), L.RequestRollouts)
    assert loop.failures == 0
    assert of(loop.handle(fail(again)), L.PublishDecision) == [] and loop.failures == 1


def test_a_decision_that_succeeds_resets_the_count_of_failures_and_zero_retries_for_ever():
    loop, clock = make_loop(max_failures=2)
    request = start(loop)
    loop.handle(fail(request))
    clock.now += 1.5
    [request] = of(loop.handle(L.Tick()), L.RequestRollouts)
    assert of(loop.handle(answer(request)), L.SendGoal) and loop.failures == 0
    endless, clock = make_loop(max_failures=0)
    request = start(endless)
    for _ in range(10):
        commands = endless.handle(fail(request))
        assert of(commands, L.PublishDecision) == [] and endless.phase == L.Phase.WAITING_FOR_MESH
        clock.now += 1.5
        [request] = of(endless.handle(L.Tick()), L.RequestRollouts)
