"""Episodes: poses, Harris picks, deterministic initial states, goal sets, saved test states."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose
from medor_core.corners import harris_corner_pixels
from medor_core.topology import edge_lengths, unique_edges
from medor_sim_bridge.episodes import (
    ClothOutOfViewError,
    EpisodeParams,
    TestStateSpec,
    load_test_states,
    make_test_states_in_parallel,
    random_initial_state,
    random_pick,
    save_test_states,
)
from medor_sim_bridge.garments import make_garment
from medor_sim_bridge.world import PrimitiveParams, WorldConfig, make_world

FAST = PrimitiveParams(move_steps=10, settle_steps=5)
QUICK = EpisodeParams(drop_settle_s=0.3, flatten_settle_s=0.2, num_random_actions=1)
CAMERA = PinholeCamera.top_down(48, 48)


def test_lying_pose_is_a_rigid_motion_with_the_front_up():
    garment = make_garment("Dress", 0, 0.03)
    laid = lying_pose(garment.rest_positions, yaw=0.0, height=0.01)
    edges = unique_edges(garment.faces)
    np.testing.assert_allclose(edge_lengths(laid, edges), edge_lengths(garment.rest_positions, edges), rtol=1e-6)
    assert laid[:, 2].min() == pytest.approx(0.01)
    assert laid[garment.layer == 1, 2].mean() > laid[garment.layer == -1, 2].mean()
    top = garment.rest_positions[:, 2] > garment.rest_positions[:, 2].mean()
    assert laid[top, 1].mean() > laid[~top, 1].mean(), "the garment's top points to +y (up in the image)"


def test_harris_corners_of_a_square_mask_are_near_its_corners():
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    corners = harris_corner_pixels(mask)
    assert len(corners)
    distance = np.min([np.abs(corners - c).max(axis=1) for c in ([10, 10], [10, 29], [29, 10], [29, 29])], axis=0)
    assert distance.max() <= 3


def test_a_pick_with_no_cloth_in_view_says_so():
    camera = PinholeCamera.top_down()
    empty = np.zeros((camera.intrinsics.height, camera.intrinsics.width), bool)
    depth = np.full(empty.shape, np.nan, np.float32)
    with pytest.raises(ClothOutOfViewError, match="sees no cloth"):
        random_pick(np.zeros((4, 3)), empty, depth, camera, np.random.default_rng(0), corner_probability=0.9)


def test_initial_state_is_deterministic_per_seed():
    garment = make_garment("Skirt", 2, 0.03)
    states = []
    for _ in range(2):
        world = make_world(WorldConfig())
        states.append(random_initial_state(world, garment, CAMERA, np.random.default_rng(11), QUICK, FAST))
        world.close()
    np.testing.assert_array_equal(states[0], states[1])
    assert np.abs(states[0][:, :2].max(axis=0) + states[0][:, :2].min(axis=0)).max() < 1e-6, "centred"


def test_test_states_are_reproducible_and_round_trip_through_a_file(tmp_path):
    spec = TestStateSpec("Trousers", "canonicalization", count=1, seed=3, resolution=0.03, params=QUICK)
    first = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST)
    second = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST)
    np.testing.assert_array_equal(first[0].positions, second[0].positions)
    state = first[0]
    assert state.goals.shape == (2, state.positions.shape[0], 3)  # Trousers: symmetry order 2
    assert state.coverage_max > 0 and state.coverage_0 > 0
    save_test_states(tmp_path / "states.npz", first)
    loaded = load_test_states(tmp_path / "states.npz")[0]
    np.testing.assert_array_equal(loaded.positions, state.positions)
    np.testing.assert_array_equal(loaded.goals, state.goals)
    assert loaded.garment().num_vertices == state.positions.shape[0]


def test_a_test_state_records_its_bending_springs_and_a_simulator_with_others_refuses_it(tmp_path):
    from medor_core.types import EpisodeRequest
    from medor_sim_bridge.sim_session import SimConfig, SimSession

    spec = TestStateSpec("Sheet", "canonicalization", count=1, seed=5, resolution=0.03, params=QUICK)
    world_config = WorldConfig.with_bending("mujoco", 1.5)
    states = make_test_states_in_parallel(world_config, CAMERA, spec, primitive=FAST)
    assert states[0].bending_stiffness == 1.5 == world_config.bending_stiffness
    assert WorldConfig.with_bending("pybullet", 1.5).bending_stiffness == make_world(
        WorldConfig(backend="pybullet")).bending_stiffness == 0.0  # pybullet has no springs: states record 0
    path = tmp_path / "bent.npz"
    save_test_states(path, states)
    assert load_test_states(path)[0].bending_stiffness == 1.5
    request = EpisodeRequest(category="Sheet", task="canonicalization", initial_state_mode="test_set")
    config = SimConfig(category="Sheet", resolution=0.03, image_width=48, image_height=48, test_state_file=str(path))
    plain = SimSession(config)
    refused = plain.reset(request)
    plain.close()
    assert not refused.success and "bending_stiffness 1.5" in refused.message and str(path) in refused.message
    same = SimSession(dataclasses.replace(config, bending_stiffness=1.5))
    assert same.reset(request).success
    np.testing.assert_allclose(same.world.positions(), states[0].positions, atol=1e-6)
    same.close()
    from medor_sim_bridge.world import DEFAULT_BENDING_STIFFNESS, MujocoParams

    assert SimConfig().bending_stiffness == DEFAULT_BENDING_STIFFNESS
    assert MujocoParams().bending_stiffness == DEFAULT_BENDING_STIFFNESS == 1.0


def test_linear_bending_is_recorded_like_the_springs_and_a_rigidity_the_mesh_cannot_take_is_refused(tmp_path):
    from medor_core.types import EpisodeRequest
    from medor_sim_bridge.sim_session import SimConfig, SimSession

    spec = TestStateSpec("Sheet", "canonicalization", count=1, seed=5, resolution=0.03, params=QUICK)
    world_config = WorldConfig.with_bending("mujoco", 0.0, 2e-5)
    states = make_test_states_in_parallel(world_config, CAMERA, spec, primitive=FAST)
    assert states[0].bending_rigidity == 2e-5 == world_config.bending_rigidity
    assert WorldConfig.with_bending("pybullet", 0.0, 2e-5).bending_rigidity == 0.0  # pybullet: its own bending
    path = tmp_path / "stiff.npz"
    save_test_states(path, states)
    assert load_test_states(path)[0].bending_rigidity == 2e-5
    request = EpisodeRequest(category="Sheet", task="canonicalization", initial_state_mode="test_set")
    config = SimConfig(category="Sheet", resolution=0.03, image_width=48, image_height=48, bending_stiffness=0.0,
                       test_state_file=str(path), state_file=str(tmp_path / "episode.npz"))
    limp = SimSession(dataclasses.replace(config, state_file=""))
    refused = limp.reset(request)
    limp.close()
    assert not refused.success and "bending_rigidity 2e-05, this simulator has 0" in refused.message
    same = SimSession(dataclasses.replace(config, bending_rigidity=2e-5))
    assert same.reset(request).success
    np.testing.assert_allclose(same.world.positions(), states[0].positions, atol=1e-6)
    same.close()
    with pytest.raises(ValueError, match=r"episode.npz: cannot resume from it: field 'bending_rigidity' is 2e-05 "
                                         r"there, this simulator has 0"):
        SimSession(config).resume()
    with pytest.raises(ValueError, match=r"bending_rigidity: 0.01 N m is beyond the explicit step's stable range"):
        SimSession(dataclasses.replace(config, bending_rigidity=1e-2))  # at start-up, before any episode
    from medor_sim_bridge.episodes import physics_mismatch

    assert physics_mismatch(path, states, 0.0, 2e-5) is None
    assert "made with bending_rigidity 2e-05, this simulator has 0" in physics_mismatch(path, states, 0.0)


def test_an_episode_saved_under_other_bending_springs_is_not_resumed(tmp_path):
    from medor_core.types import EpisodeRequest
    from medor_sim_bridge.sim_session import SimConfig, SimSession

    config = SimConfig(category="Sheet", resolution=0.03, image_width=48, image_height=48,
                       state_file=str(tmp_path / "episode.npz"))
    saving = SimSession(dataclasses.replace(config, bending_stiffness=2.0))
    assert saving.reset(EpisodeRequest(category="Sheet", task="flattening", initial_state_mode="flat")).success
    saved = saving.world.positions()
    saving.close()
    other = SimSession(config)
    with pytest.raises(ValueError, match=r"episode.npz: cannot resume from it: field 'bending_stiffness' is 2 there, "
                                         r"this simulator has 1"):
        other.resume()
    other.close()
    same = SimSession(dataclasses.replace(config, bending_stiffness=2.0))
    assert same.resume().success
    np.testing.assert_allclose(same.world.positions(), saved, atol=1e-6)
    same.close()


def test_flattening_states_that_are_too_flat_are_refused():
    spec = TestStateSpec("Skirt", "flattening", count=1, resolution=0.03,
                         params=EpisodeParams(**{**QUICK.__dict__, "max_coverage_ratio": 0.01, "max_attempts": 1}))
    with pytest.raises(RuntimeError, match="C_0 / C_max < 0.01"):
        make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST)


def test_test_state_cli_saves_a_loadable_set(tmp_path, capsys):
    from medor_sim_bridge.episodes import main

    out = tmp_path / "shirt.npz"
    assert main(["--category", "Shirt", "--task", "canonicalization", "--count", "1", "--resolution", "0.035",
                 "--out", str(out)]) == 0
    states = load_test_states(out)
    assert len(states) == 1 and states[0].category == "Shirt" and states[0].goals.shape[0] == 1
    assert "1 Shirt canonicalization states" in capsys.readouterr().out


def test_an_initial_state_is_at_rest():
    """Loaded again (velocities zero) and left alone for a second, it stays where it was."""
    garment = make_garment("Shirt", 7, 0.03)
    world = make_world(WorldConfig())
    positions = random_initial_state(world, garment, CAMERA, np.random.default_rng(5), QUICK, FAST)
    world.load(garment, positions)
    world.settle(1.0)
    assert np.linalg.norm(world.positions() - positions, axis=1).mean() < 1e-3
    world.close()


def test_test_states_made_by_two_processes_are_the_states_made_by_one():
    """make_test_states_in_parallel (medor-eval's and medor-test-states' --workers): state i depends on
    (spec, i) alone, so a pool of worker processes, each with its own world, makes the same states in
    the same order as one world in this process."""
    from medor_sim_bridge.episodes import make_test_states_in_parallel

    spec = TestStateSpec("Skirt", "canonicalization", count=3, seed=4, resolution=0.03, params=QUICK)
    config = WorldConfig.with_bending("mujoco", 1.0)
    alone = make_test_states_in_parallel(config, CAMERA, spec, workers=1, primitive=FAST)
    shared = make_test_states_in_parallel(config, CAMERA, spec, workers=2, primitive=FAST)
    assert [s.garment_seed for s in shared] == [400_000, 400_001, 400_002]
    assert [TestStateSpec.split_garment_seed(s.garment_seed) for s in shared] == [(4, 0), (4, 1), (4, 2)]
    for one, two in zip(alone, shared):
        np.testing.assert_array_equal(one.positions, two.positions)
        np.testing.assert_array_equal(one.goals, two.goals)
        assert one.bending_stiffness == two.bending_stiffness == 1.0
    assert not np.array_equal(alone[0].positions[:, :2], alone[1].positions[:, :2])


def test_an_index_that_yields_no_state_is_passed_over_alike_by_one_process_and_two(capsys):
    """Flattening Skirt states of seed 4 with one attempt each and C_0 / C_max < 0.95: index 0 yields
    none, 1 and 2 do. The set of 2 is indices 1 and 2 (each keeps its own garment seed), with one
    worker or two, and stderr names the index passed over."""
    from medor_sim_bridge.episodes import make_test_states_in_parallel

    one_try = dataclasses.replace(QUICK, max_coverage_ratio=0.95, max_attempts=1)
    spec = TestStateSpec("Skirt", "flattening", count=2, seed=4, resolution=0.03, params=one_try)
    alone = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, workers=1, primitive=FAST)
    assert "test state 0 passed over (Skirt state 0: no initial state" in capsys.readouterr().err
    shared = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, workers=2, primitive=FAST)
    assert [s.garment_seed for s in alone] == [s.garment_seed for s in shared] == [400_001, 400_002]
    for one, two in zip(alone, shared):
        np.testing.assert_array_equal(one.positions, two.positions)
    with pytest.raises(RuntimeError, match=r"Skirt state 0: .* more than 0\)"):
        make_test_states_in_parallel(WorldConfig(), CAMERA, dataclasses.replace(spec, max_skipped=0), primitive=FAST)


def test_more_indices_without_a_state_than_allowed_stop_every_worker_and_say_which():
    import multiprocessing

    from medor_sim_bridge.episodes import make_test_states_in_parallel

    never = dataclasses.replace(QUICK, max_coverage_ratio=0.0, max_attempts=1)  # no C_0 / C_max is below 0
    spec = TestStateSpec("Skirt", "flattening", count=3, seed=4, resolution=0.03, params=never)
    with pytest.raises(RuntimeError, match=r"Skirt state \d: no initial state with C_0 / C_max < 0.0 in 1 attempts"):
        make_test_states_in_parallel(WorldConfig(), CAMERA, spec, workers=2, primitive=FAST)
    assert multiprocessing.active_children() == []


def test_test_states_found_are_kept_and_taken_again_by_a_later_call(tmp_path):
    """keep_dir (medor-eval's test_states/<file>.found/): a state found is saved at once, so a later
    call (after another state could not be found) takes it instead of minutes of searching again."""
    from medor_sim_bridge.episodes import make_test_states_in_parallel

    spec = TestStateSpec("Skirt", "canonicalization", count=2, seed=4, resolution=0.03, params=QUICK)
    made = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST, keep_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state-0.npz", "state-1.npz"]
    never = dataclasses.replace(QUICK, max_coverage_ratio=0.0, max_attempts=1)  # searching again would fail
    again = make_test_states_in_parallel(WorldConfig(), CAMERA, dataclasses.replace(spec, task="flattening",
                                         params=never), workers=2, primitive=FAST, keep_dir=tmp_path)
    for one, two in zip(made, again):
        np.testing.assert_array_equal(one.positions, two.positions)
    with pytest.raises(RuntimeError, match=r"Skirt state \d"):  # another seed is not taken from there
        make_test_states_in_parallel(WorldConfig(), CAMERA, dataclasses.replace(spec, seed=5, task="flattening",
                                     params=never), primitive=FAST, keep_dir=tmp_path)


def test_test_state_cli_passes_over_an_index_without_a_state_and_keeps_what_it_learnt(tmp_path, monkeypatch,
                                                                                      capsys):
    """An index that yields no state: the next takes its place; what was found and passed over is kept
    (``<out>.found/``) through a failure and taken again by the next run, which tries nothing twice."""
    from medor_sim_bridge import episodes

    made = []
    real = episodes.generate_test_state

    def second_yields_none(world, camera, spec, index, primitive):
        made.append(index)
        if index == 1:
            raise episodes.TestStateNotFoundError("Shirt state 1: no initial state with C_0 / C_max < 0.7 in 20 "
                                                  "attempts")
        if index == 2 and len(made) == 3:
            raise KeyboardInterrupt  # the first run stops here
        return real(world, camera, spec, index, primitive)

    monkeypatch.setattr(episodes, "generate_test_state", second_yields_none)
    out = tmp_path / "shirt.npz"
    argv = ["--category", "Shirt", "--task", "canonicalization", "--count", "2", "--resolution", "0.035",
            "--out", str(out)]
    with pytest.raises(KeyboardInterrupt):
        episodes.main(argv)
    found = tmp_path / "shirt.found"
    assert sorted(p.name for p in found.iterdir()) == ["skipped-1.json", "state-0.npz"] and not out.exists()
    assert "test state 1 passed over" in capsys.readouterr().err
    assert episodes.main(argv) == 0
    assert made == [0, 1, 2, 2]  # state 0 and index 1 were kept, not tried again
    assert [s.garment_seed for s in load_test_states(out)] == [0, 2] and not found.exists()
    assert "2 Shirt canonicalization states" in capsys.readouterr().out


def test_test_state_cli_says_when_too_many_indices_yield_no_state(tmp_path, monkeypatch, capsys):
    from medor_sim_bridge import episodes

    real = episodes.generate_test_state

    def none_after_the_first(world, camera, spec, index, primitive):
        if index:
            raise episodes.TestStateNotFoundError(f"Shirt state {index}: no initial state")
        return real(world, camera, spec, index, primitive)

    monkeypatch.setattr(episodes, "generate_test_state", none_after_the_first)
    out = tmp_path / "shirt.npz"
    assert episodes.main(["--category", "Shirt", "--task", "canonicalization", "--count", "2", "--resolution",
                          "0.035", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert "Shirt state 3: no initial state (3 indices of Shirt canonicalization seed 0 yield no state, more " \
           "than 2)" in error and "smaller --count or another --seed" in error, error
    assert "Traceback" not in error and not out.exists() and (tmp_path / "shirt.found" / "state-0.npz").exists()


def test_an_attempt_in_which_the_simulator_diverges_is_followed_by_the_next_in_a_fresh_world(monkeypatch):
    from medor_sim_bridge import episodes
    from medor_sim_bridge.world import MujocoClothWorld, SimulationDivergedError

    attempts, loads = [], []
    real_attempt, real_load = episodes.random_initial_state, MujocoClothWorld.load

    def diverges_first(world, *args, **kwargs):
        attempts.append(len(loads))
        if len(attempts) == 1:
            raise SimulationDivergedError("mujoco: vertex -0.022 m below the table")
        return real_attempt(world, *args, **kwargs)

    monkeypatch.setattr(episodes, "random_initial_state", diverges_first)
    monkeypatch.setattr(MujocoClothWorld, "load", lambda world, garment: (loads.append(1),
                                                                                   real_load(world, garment))[1])
    spec = TestStateSpec("Shirt", "canonicalization", count=1, seed=3, resolution=0.035, params=QUICK)
    [state] = make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST)
    assert attempts == [1, 2] and state.coverage_0 > 0  # the second attempt ran after the garment was loaded again


def test_a_goal_set_that_diverges_names_the_state_that_cannot_be_made(monkeypatch):
    from medor_sim_bridge import episodes
    from medor_sim_bridge.world import SimulationDivergedError

    def diverges(*args, **kwargs):
        raise SimulationDivergedError("mujoco: vertex -0.022 m below the table")

    monkeypatch.setattr(episodes, "goal_set", diverges)
    spec = TestStateSpec("Dress", "flattening", count=1, seed=24, resolution=0.035, params=QUICK, max_skipped=0)
    with pytest.raises(RuntimeError, match=r"Dress state 0: the simulator diverged making its goal set \(garment "
                                           r"seed 2400000: mujoco: vertex -0.022 m below the table\)"):
        make_test_states_in_parallel(WorldConfig(), CAMERA, spec, primitive=FAST)
