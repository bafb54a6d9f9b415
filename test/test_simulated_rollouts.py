"""Oracle dynamics (SimulatedRollouts): candidates rolled forward in a world of their own."""

from __future__ import annotations

import numpy as np
import pytest

from medor_core.types import (
    ClothMesh,
    EpisodeRequest,
    InvalidDataError,
    PickPlaceAction,
    PickPlaceOutcome,
    RolloutRequest,
)
from medor_sim_bridge.sim_session import SimConfig, SimSession
from medor_sim_bridge.simulated_rollouts import (
    DIVERGED,
    INVALID,
    MISSED,
    NOOP,
    SIMULATED,
    UNDONE,
    RolloutsStopped,
    SimulatedRollouts,
    simulated_rollouts_from_session,
)
from medor_sim_bridge.world import DivergenceLimits, PrimitiveParams, WorldConfig, make_world

PRIMITIVE = PrimitiveParams(move_steps=20, settle_steps=5)
CONFIG = SimConfig(category="Sheet", resolution=0.03, image_width=48, image_height=48, primitive=PRIMITIVE)
FAR = np.array([0.25, 0.25, 0.0])  # no cloth within reach


@pytest.fixture
def session():
    session = SimSession(CONFIG)
    assert session.reset(EpisodeRequest(category="Sheet", seed=1, initial_state_mode="folded")).success
    yield session
    session.close()


@pytest.fixture
def rollouts():
    rollouts = SimulatedRollouts(WorldConfig(), PRIMITIVE)
    yield rollouts
    rollouts.close()


def state(session):
    return session.garment, session.world.positions(), session.planning.registration


def request_for(session, picks, places) -> RolloutRequest:
    return RolloutRequest(mesh=session.observe().cloth, picks=np.asarray(picks), places=np.asarray(places))


def actions(session, count: int = 2):
    """``count`` pulls from planning vertices of the current mesh."""
    mesh = session.observe().cloth.positions.astype(np.float64)
    chosen = [int(np.argmax(mesh[:, 0] + mesh[:, 1])), int(np.argmin(mesh[:, 0])), int(np.argmax(mesh[:, 2]))]
    picks = mesh[chosen[:count]]
    places = picks + np.array([[0.06, 0.02, 0.04], [-0.05, 0.03, 0.02], [0.0, -0.06, 0.05]])[:count]
    return picks, places


def test_each_outcome_is_that_action_executed_in_a_fresh_world(session, rollouts):
    picks, places = actions(session, 3)
    request = request_for(session, picks, places)
    garment, positions, registration = state(session)
    result = rollouts(garment, positions, registration, request)
    assert result.final_positions.shape == (3, session.planning.num_vertices, 3)
    assert result.final_positions.dtype == np.float32 and result.compute_time_s > 0
    assert rollouts.last_stats.status == (SIMULATED,) * 3
    for k in range(3):
        world = make_world(WorldConfig())
        world.load(garment, positions)
        world.pick_and_place(request.picks[k], request.places[k], PRIMITIVE)
        expected = world.positions()[registration].astype(np.float32)
        np.testing.assert_array_equal(result.final_positions[k], expected)  # bit-identical
        world.close()
    # the candidates really moved the cloth, and differently
    unchanged = positions[registration].astype(np.float32)
    moved = np.abs(result.final_positions - unchanged).max(axis=(1, 2))
    assert (moved > 0.01).all()
    assert np.abs(result.final_positions[0] - result.final_positions[1]).max() > 0.01


def test_reusing_a_loaded_world_would_not_be_bit_identical(session):
    """Why every candidate is reloaded: set_positions keeps MuJoCo's warm starts, a fresh load does not."""
    picks, places = actions(session, 2)
    garment, positions, _ = state(session)
    world = make_world(WorldConfig())
    world.load(garment, positions)
    world.pick_and_place(picks[0], places[0], PRIMITIVE)
    world.set_positions(positions)
    world.pick_and_place(picks[1], places[1], PRIMITIVE)
    reused = world.positions()
    world.load(garment, positions)
    world.pick_and_place(picks[1], places[1], PRIMITIVE)
    assert not np.array_equal(reused, world.positions())
    world.close()


def test_the_episode_world_is_untouched(session, rollouts):
    twin = SimSession(CONFIG)
    try:
        twin.reset(EpisodeRequest(category="Sheet", seed=1, initial_state_mode="folded"))
        before = session.world.positions()
        np.testing.assert_array_equal(twin.world.positions(), before)
        picks, places = actions(session, 2)
        simulated_rollouts_from_session(session, request_for(session, picks, places), rollouts)
        np.testing.assert_array_equal(session.world.positions(), before)
        assert rollouts.world is not session.world
        # its whole state is untouched: the same goal then runs as in a session never asked
        goal = PickPlaceAction(pick=picks[0], place=places[0])
        assert session.execute(goal).outcome == twin.execute(goal).outcome == PickPlaceOutcome.SUCCEEDED
        np.testing.assert_array_equal(session.world.positions(), twin.world.positions())
    finally:
        twin.close()


def test_a_missed_pick_and_a_noop_leave_the_cloth_as_it_is(session, rollouts):
    picks, places = actions(session, 1)
    request = request_for(session, [FAR, picks[0], picks[0]], [FAR + [0.05, 0, 0.05], picks[0], places[0]])
    garment, positions, registration = state(session)
    result = rollouts(garment, positions, registration, request)
    unchanged = positions[registration].astype(np.float32)
    assert rollouts.last_stats.status == (MISSED, NOOP, SIMULATED)
    np.testing.assert_array_equal(result.final_positions[0], unchanged)
    np.testing.assert_array_equal(result.final_positions[1], unchanged)
    assert np.abs(result.final_positions[2] - unchanged).max() > 0.01
    assert rollouts.last_stats.candidate_s[1] < 0.01  # the no-op is not simulated


def test_a_noop_alone_loads_nothing(session, rollouts):
    picks, _ = actions(session, 1)
    result = rollouts(*state(session), request_for(session, picks, picks))
    assert rollouts.world.garment is None and rollouts.last_stats.load_s == 0.0
    assert rollouts.last_stats.num_simulated == 0
    np.testing.assert_array_equal(result.final_positions[0], session.observe().cloth.positions)


def test_a_diverged_candidate_is_unchanged_and_counted(session):
    picks, places = actions(session, 2)
    places[0, 2] = 0.2  # lifted above the (tight) height limit below
    garment, positions, registration = state(session)
    limits = DivergenceLimits(max_height=0.1)
    with SimulatedRollouts(WorldConfig(limits=limits), PRIMITIVE) as rollouts:
        result = rollouts(garment, positions, registration, request_for(session, picks, places))
        assert rollouts.last_stats.status == (DIVERGED, SIMULATED)
        assert rollouts.last_stats.num_diverged == 1 and rollouts.last_stats.num_simulated == 2
    np.testing.assert_array_equal(result.final_positions[0], positions[registration].astype(np.float32))
    assert np.abs(result.final_positions[1] - positions[registration]).max() > 0.01


def test_from_session_mirrors_what_execute_would_refuse_or_undo(session, rollouts):
    positions = session.world.positions()
    corner = positions[int(np.argmax(positions[:, 0] + positions[:, 1]))]
    picks, places = actions(session, 1)
    out_of_view = np.array([0.26, 0.26, 0.2])  # drags the whole sheet out of the camera's view
    outside = np.array([0.4, 0.0, 0.05])  # beyond the workspace: an invalid goal
    request = request_for(session, [corner, picks[0], picks[0]], [out_of_view, outside, places[0]])
    result = simulated_rollouts_from_session(session, request, rollouts)
    assert rollouts.last_stats.status == (UNDONE, INVALID, SIMULATED)
    unchanged = session.observe().cloth.positions
    np.testing.assert_array_equal(result.final_positions[0], unchanged)
    np.testing.assert_array_equal(result.final_positions[1], unchanged)
    assert session.execute(PickPlaceAction(pick=corner, place=out_of_view)).outcome == PickPlaceOutcome.OUT_OF_VIEW
    assert session.execute(PickPlaceAction(pick=picks[0], place=outside)).outcome == PickPlaceOutcome.INVALID_GOAL
    # without mirroring, the out-of-view pull is simulated and the invalid goal run as asked
    raw = simulated_rollouts_from_session(session, request, rollouts, mirror_execute=False)
    assert rollouts.last_stats.status == (SIMULATED,) * 3
    np.testing.assert_array_equal(raw.final_positions[2], result.final_positions[2])


def test_from_session_makes_and_closes_its_own_world(session):
    picks, places = actions(session, 1)
    result = simulated_rollouts_from_session(session, request_for(session, picks, places))
    assert result.final_positions.shape == (1, session.planning.num_vertices, 3)


def test_a_mesh_other_than_the_planning_mesh_is_refused(session, rollouts):
    other = ClothMesh(positions=np.zeros((3, 3)), faces=[[0, 1, 2]])  # e.g. a reconstructed mesh
    request = RolloutRequest(mesh=other, picks=np.zeros((1, 3)), places=np.ones((1, 3)) * 0.01)
    with pytest.raises(InvalidDataError, match="planning vertices"):
        rollouts(*state(session), request)
    with pytest.raises(InvalidDataError, match="positions"):
        rollouts(session.garment, session.world.positions()[:-1], session.planning.registration, request_for(
            session, *actions(session, 1)))


def test_the_same_candidate_three_times_is_simulated_three_times_alike(session, rollouts):
    # each candidate runs in a freshly loaded world (per-candidate cost: bench/bench_sim.py)
    picks, places = actions(session, 1)
    result = rollouts(*state(session), request_for(session, picks.repeat(3, 0), places.repeat(3, 0)))
    assert rollouts.last_stats.status == (SIMULATED,) * 3
    assert (rollouts.last_stats.candidate_s > 0).all() and rollouts.last_stats.load_s > 0
    assert result.compute_time_s >= rollouts.last_stats.candidate_s.sum()
    np.testing.assert_array_equal(result.final_positions[0], result.final_positions[1])
    np.testing.assert_array_equal(result.final_positions[0], result.final_positions[2])


def test_should_stop_ends_the_call_within_a_control_step(session, rollouts):
    picks, places = actions(session, 3)
    request = request_for(session, picks, places)
    steps = []

    def after_a_candidate_and_three_steps() -> bool:
        steps.append(None)  # asked before each candidate and after each control step
        return len(steps) > 1 + PRIMITIVE.move_steps + PRIMITIVE.settle_steps + 1 + 3

    with pytest.raises(RolloutsStopped, match="after 1 of 3"):
        rollouts(*state(session), request, should_stop=after_a_candidate_and_three_steps)
    assert len(steps) == 1 + PRIMITIVE.move_steps + PRIMITIVE.settle_steps + 1 + 4
    # the world is free again, and a call without should_stop runs all
    simulated_rollouts_from_session(session, request, rollouts)
    assert rollouts.last_stats.status == (SIMULATED,) * 3
    with pytest.raises(RolloutsStopped, match="after 0 of 3"):
        simulated_rollouts_from_session(session, request, rollouts, should_stop=lambda: True)
