"""SimSession without ROS: goals that are invalid, leave the cloth out of view, or are stopped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from medor_core.types import EpisodeRequest, PickPlaceAction, PickPlaceOutcome
from medor_sim_bridge.sim_session import SimConfig, SimSession
from medor_sim_bridge.world import PrimitiveParams

CONFIG = SimConfig(category="Sheet", resolution=0.03, image_width=48, image_height=48,
                   primitive=PrimitiveParams(move_steps=20, settle_steps=5))


@pytest.fixture
def session():
    session = SimSession(CONFIG)
    assert session.reset(EpisodeRequest(category="Sheet", seed=1, initial_state_mode="flat")).success
    yield session
    session.close()


def edge(session) -> np.ndarray:
    positions = session.world.positions()
    return positions[int(np.argmax(positions[:, 0] + positions[:, 1]))]


def test_a_goal_that_drags_the_cloth_out_of_view_is_undone(session):
    before = session.world.positions()
    pick = edge(session)  # the corner at (0.1, 0.1): the whole sheet follows the gripper
    result = session.execute(PickPlaceAction(pick=pick, place=np.array([0.26, 0.26, 0.2])))
    assert result.outcome == PickPlaceOutcome.OUT_OF_VIEW and "outside the camera's view" in result.reason
    np.testing.assert_allclose(session.world.positions(), before, atol=1e-9)
    # a shorter pull leaves a little of the sheet out of view: fine by default, undone when asked for all of it
    shorter = PickPlaceAction(pick=pick, place=np.array([0.25, 0.25, 0.03]))
    strict = SimSession(dataclasses.replace(CONFIG, min_visible_fraction=0.99))
    try:
        strict.reset(EpisodeRequest(category="Sheet", seed=1, initial_state_mode="flat"))
        assert strict.execute(shorter).outcome == PickPlaceOutcome.OUT_OF_VIEW
    finally:
        strict.close()
    assert session.execute(shorter).outcome == PickPlaceOutcome.SUCCEEDED
    assert 0.5 <= session.fraction_in_view(session.world.positions()) < 0.99


def test_a_stop_request_during_the_move_releases_and_settles(session):
    pick = edge(session)
    calls = []

    def stop_after_two_checks():
        calls.append(1)
        return "canceled" if len(calls) >= 2 else None

    result = session.execute(PickPlaceAction(pick=pick, place=pick + [-0.1, 0.0, 0.05]), should_stop=stop_after_two_checks)
    assert result.outcome == PickPlaceOutcome.CANCELED and len(calls) == 2
    assert session.world.positions()[:, 2].min() > -0.005  # settled on the table


def test_goals_outside_the_workspace_or_in_another_frame_are_invalid_and_change_nothing(session):
    before = session.world.positions()
    for action in (PickPlaceAction(pick=np.array([0.4, 0.0, 0.0]), place=np.zeros(3)),
                   PickPlaceAction(pick=np.zeros(3), place=np.array([0.0, 0.0, 0.5])),
                   PickPlaceAction(pick=np.zeros(3), place=np.zeros(3), frame_id="map")):
        assert session.execute(action).outcome == PickPlaceOutcome.INVALID_GOAL
    np.testing.assert_array_equal(session.world.positions(), before)
