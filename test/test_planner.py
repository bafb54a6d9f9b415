"""Planner: sampler statistics, rewards on hand-made meshes, choosing the best candidate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from medor_core.camera import PinholeCamera
from medor_core.metrics import coverage
from medor_core.types import ClothMesh, RolloutResult
from medor_dynamics.rollout import predict
from medor_dynamics.xpbd import XpbdModel
from medor_planner.planner import PlannerConfig, best_plan, canonical_goals, plan, score
from medor_planner.rewards import batched_coverage, batched_projected_area
from medor_planner.sampler import SamplerConfig, sample_actions
from test_xpbd import flat_sheet

torch.set_num_threads(1)
CAMERA = PinholeCamera.top_down()


def folded(sheet: ClothMesh) -> np.ndarray:
    """The sheet folded in half along x = 0 (right half on top of the left)."""
    p = sheet.positions.astype(np.float64).copy()
    right = p[:, 0] > 0
    p[right, 0] = -p[right, 0]
    p[right, 2] += 0.006
    return p


def test_sampled_picks_are_visible_vertices_and_places_follow_the_reference_distribution():
    sheet = flat_sheet(9, 0.16)
    visibility = np.ones(sheet.num_vertices, bool)
    visibility[::3] = False
    mesh = ClothMesh(positions=sheet.positions, faces=sheet.faces, visibility=visibility)
    candidates = sample_actions(mesh, CAMERA, np.random.default_rng(0), SamplerConfig(num_candidates=400,
                                                                                      pick_strategy="bbox"))
    assert len(candidates.picks) == 401 and candidates.has_noop
    assert visibility[candidates.pick_vertices].all()
    np.testing.assert_array_equal(candidates.picks, mesh.positions[candidates.pick_vertices])
    moves = candidates.places[:-1] - candidates.picks[:-1]
    distance = np.linalg.norm(moves, axis=1)
    assert distance.min() >= 0.05 - 1e-9 and distance.max() <= 0.2 + 1e-9  # the sheet is far from the edges
    assert (moves[:, 2] >= 0).all(), "the vertical component is never downwards"
    assert np.array_equal(candidates.picks[-1], candidates.places[-1]), "the no-op"
    assert len(np.unique(candidates.pick_vertices)) > 30, "picks spread over the cloth"
    assert (moves[:, 0] > 0).mean() == pytest.approx(0.5, abs=0.1)


def test_a_smaller_vertical_range_lifts_less_and_keeps_the_distance():
    sheet = flat_sheet(9, 0.16)
    rises = {}
    for vertical in ((0.0, 0.5), (0.0, 0.1)):
        config = SamplerConfig(num_candidates=300, include_noop=False, pick_strategy="bbox", vertical_range=vertical)
        candidates = sample_actions(sheet, CAMERA, np.random.default_rng(0), config)
        moves = candidates.places - candidates.picks
        distance = np.linalg.norm(moves, axis=1)
        assert distance.min() >= 0.05 - 1e-9 and distance.max() <= 0.2 + 1e-9
        rises[vertical] = moves[:, 2] / distance  # the sine of the lift angle
    assert rises[(0.0, 0.1)].mean() < 0.5 * rises[(0.0, 0.5)].mean()
    assert (rises[(0.0, 0.1)] >= 0).all()


def test_a_longer_distance_range_pulls_further():
    sheet = flat_sheet(9, 0.16)
    config = SamplerConfig(num_candidates=300, include_noop=False, pick_strategy="bbox", distance_range=(0.05, 0.3))
    candidates = sample_actions(sheet, CAMERA, np.random.default_rng(0), config)
    distance = np.linalg.norm(candidates.places - candidates.picks, axis=1)
    assert distance.min() >= 0.05 - 1e-9 and distance.max() <= 0.3 + 1e-9
    assert (distance > 0.2).mean() > 0.2  # U[0.05, 0.3]: a third beyond the paper's 0.2 (fewer where clipped)


def test_corner_picks_gather_at_the_corners_of_the_silhouette_and_stay_visible_vertices():
    sheet = flat_sheet(17, 0.16)
    visibility = np.ones(sheet.num_vertices, bool)
    visibility[::5] = False
    mesh = ClothMesh(positions=sheet.positions, faces=sheet.faces, visibility=visibility)
    corners = np.array([[sx * 0.08, sy * 0.08] for sx in (-1, 1) for sy in (-1, 1)])

    def share_near_corners(strategy: str) -> float:
        config = SamplerConfig(num_candidates=400, include_noop=False, pick_strategy=strategy)
        candidates = sample_actions(mesh, CAMERA, np.random.default_rng(3), config)
        assert visibility[candidates.pick_vertices].all()
        np.testing.assert_array_equal(candidates.picks, mesh.positions[candidates.pick_vertices])
        distance = np.linalg.norm(candidates.picks[:, None, :2] - corners[None], axis=2).min(axis=1)
        return float((distance < 0.025).mean())

    # the four 2.5 cm corner regions are 8% of the sheet (bbox: 20%, its margin maps onto the border);
    # Harris corners take 90% of the picks there
    bbox, at_corners = share_near_corners("bbox"), share_near_corners("corners")
    assert bbox < 0.3 and at_corners > 0.8, (bbox, at_corners)


def test_outward_pulls_head_away_from_the_centre_with_the_same_lengths_and_lifts():
    sheet = flat_sheet(9, 0.16)
    moves, picks = {}, {}
    for probability in (0.0, 1.0):
        config = SamplerConfig(num_candidates=300, include_noop=False, pick_strategy="bbox", distance_range=(0.05, 0.12),
                               outward_probability=probability, outward_spread_deg=30.0)
        candidates = sample_actions(sheet, CAMERA, np.random.default_rng(5), config)
        moves[probability], picks[probability] = candidates.places - candidates.picks, candidates.picks
    np.testing.assert_array_equal(picks[0.0], picks[1.0])
    # the same draws of length and lift (pulls of 12 cm from the sheet stay inside the workspace: none clipped)
    np.testing.assert_allclose(np.linalg.norm(moves[1.0][:, :2], axis=1), np.linalg.norm(moves[0.0][:, :2], axis=1))
    np.testing.assert_allclose(moves[1.0][:, 2], moves[0.0][:, 2])
    away = picks[1.0][:, :2] - sheet.positions[:, :2].mean(axis=0)
    cosine = (away * moves[1.0][:, :2]).sum(1) / np.linalg.norm(away, axis=1) / np.linalg.norm(moves[1.0][:, :2], axis=1)
    off_centre = np.linalg.norm(away, axis=1) > 1e-6  # a pick at the centre has no outward heading to check
    assert off_centre.mean() > 0.9 and (cosine[off_centre] >= np.cos(np.deg2rad(30.0)) - 1e-9).all()
    uniform = (away * moves[0.0][:, :2]).sum(1)
    assert (uniform > 0).mean() == pytest.approx(0.5, abs=0.1), "outward_probability 0: the paper's uniform headings"
    half = sample_actions(sheet, CAMERA, np.random.default_rng(5), SamplerConfig(
        num_candidates=300, include_noop=False, pick_strategy="bbox", outward_probability=0.5))
    outward_share = ((half.places - half.picks)[:, :2] * away).sum(1) > 0
    assert outward_share.mean() == pytest.approx(0.75, abs=0.1)  # half outward, half of the rest by chance


def test_fold_edge_pixels_lie_on_the_upper_side_of_a_layer_edge_and_point_across_it():
    from medor_core.corners import fold_edge_pixels

    mask = np.ones((40, 40), bool)
    depth = np.full((40, 40), 0.650)
    depth[10:30, 10:20] = 0.635  # a layer 15 mm above the cloth, its free edges at rows 10, 29 and columns 10, 19
    depth[:, 30:] += np.linspace(0.0, 0.02, 10)  # a wrinkle sloping 2 mm a pixel: no fold edge
    pixels, towards = fold_edge_pixels(mask, depth)
    upper = (pixels[:, 0] >= 10) & (pixels[:, 0] < 30) & (pixels[:, 1] >= 10) & (pixels[:, 1] < 20)
    assert len(pixels) and upper.all(), "only the layer's pixels near its edges"
    near_edge = np.minimum.reduce([pixels[:, 0] - 10, 29 - pixels[:, 0], pixels[:, 1] - 10, 19 - pixels[:, 1]])
    assert near_edge.max() <= 2
    right = (pixels[:, 1] == 19) & (pixels[:, 0] > 14) & (pixels[:, 0] < 25)
    np.testing.assert_allclose(towards[right], [[0.0, 1.0]] * right.sum(), atol=1e-9)  # down off the right edge
    np.testing.assert_allclose(np.linalg.norm(towards, axis=1), 1.0)
    border = np.zeros_like(mask)
    border[2:-2, 2:-2] = True  # the silhouette's own outline is no fold edge
    assert not len(fold_edge_pixels(border, np.where(border, 0.65, np.nan))[0])


def flap_sheet() -> tuple[ClothMesh, np.ndarray]:
    """A 20 x 16 cm sheet (1 cm grid) whose right 6 cm are folded over onto it 12 mm up, and the
    (V,) bool flap vertices; the flap's free edge lies at x = -0.02, its fold line at x = +0.04."""
    coords_x, coords_y = np.linspace(-0.10, 0.10, 21), np.linspace(-0.08, 0.08, 17)
    x, y = np.meshgrid(coords_x, coords_y)
    positions = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 0.003)])
    index = np.arange(x.size).reshape(x.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    flap = positions[:, 0] > 0.04 + 1e-9
    positions[flap, 0] = 0.08 - positions[flap, 0]
    positions[flap, 2] += 0.012
    return ClothMesh(positions=positions, faces=faces), flap


def test_fold_picks_take_the_free_edge_of_a_flap_and_pull_it_back_over_its_fold_line():
    mesh, flap = flap_sheet()
    config = SamplerConfig(num_candidates=300, include_noop=False, fold_probability=1.0, fold_spread_deg=30.0)
    candidates = sample_actions(mesh, CAMERA, np.random.default_rng(2), config)
    assert flap[candidates.pick_vertices].all(), "picks on the upper layer"
    assert (np.abs(candidates.picks[:, 0] + 0.02) <= 0.011).all(), "at the flap's free edge"
    moves = (candidates.places - candidates.picks)[:, :2]
    cosine = moves[:, 0] / np.linalg.norm(moves, axis=1)
    assert (cosine >= np.cos(np.deg2rad(30.0)) - 1e-9).all(), "headed +x, back over the fold line"
    # the same pull lengths and lifts as without the option (the draws after the picks' differ)
    distance = np.linalg.norm(candidates.places - candidates.picks, axis=1)
    assert distance.min() >= 0.05 - 1e-9 and distance.max() <= 0.2 + 1e-9
    assert ((candidates.places - candidates.picks)[:, 2] >= 0).all()
    half = sample_actions(mesh, CAMERA, np.random.default_rng(2), dataclasses.replace(config, fold_probability=0.5))
    at_edge = np.abs(half.picks[:, 0] + 0.02) <= 0.011
    assert 0.4 < at_edge.mean() < 0.8, "half at the fold edge, the rest at corners (some of those there too)"


def test_without_fold_edges_or_with_probability_0_the_fold_option_changes_no_candidate():
    sheet = flat_sheet(17, 0.16)
    mesh, _ = flap_sheet()
    for cloth, probability in ((sheet, 1.0), (mesh, 0.0)):
        plain = sample_actions(cloth, CAMERA, np.random.default_rng(4), SamplerConfig(num_candidates=100))
        folds = sample_actions(cloth, CAMERA, np.random.default_rng(4), SamplerConfig(num_candidates=100,
                                                                                     fold_probability=probability))
        np.testing.assert_array_equal(plain.picks, folds.picks)
        if probability == 0.0:
            np.testing.assert_array_equal(plain.places, folds.places)


def test_a_fold_probability_outside_0_1_is_refused():
    from medor_core.types import InvalidDataError

    with pytest.raises(InvalidDataError, match="fold_probability"):
        SamplerConfig(fold_probability=-0.1)


def test_an_outward_probability_outside_0_1_is_refused():
    from medor_core.types import InvalidDataError

    with pytest.raises(InvalidDataError, match="outward_probability"):
        SamplerConfig(outward_probability=1.5)


def trousers_sheet(shift: tuple[float, float] = (0.0, 0.0)) -> ClothMesh:
    """A flat Trousers-labelled sheet lying at its canonical goal (yaw 0), moved by ``shift`` (m)."""
    sheet = flat_sheet(9, 0.16)
    rest = sheet.positions[:, [0, 2, 1]] + [0.0, 0.0, 0.1]  # standing in the x-z plane, as a rest pose does
    goal = canonical_goals(ClothMesh(positions=sheet.positions, faces=sheet.faces, rest_positions=rest,
                                     category="Trousers"))[0]
    canonical = (rest - rest.min(axis=0)) / np.ptp(rest, axis=0).clip(1e-9)  # where each vertex belongs
    return ClothMesh(positions=(goal + [*shift, 0.0]).astype(np.float32), faces=sheet.faces,
                     rest_positions=rest, canonical_coords=canonical.astype(np.float32), category="Trousers")


def test_goal_pulls_head_straight_at_the_nearest_goal_as_far_as_the_longest_pull():
    from medor_planner.planner import sample_candidates

    for shift, length in (((0.0, 0.3), 0.2), ((0.0, 0.08), 0.08)):
        mesh = trousers_sheet(shift)
        goals = canonical_goals(mesh)
        made = {}
        for probability in (0.0, 1.0):
            config = PlannerConfig(task="canonicalization", sampler=SamplerConfig(
                num_candidates=200, include_noop=False, pick_strategy="bbox", goal_probability=probability))
            made[probability] = sample_candidates(mesh, CAMERA, np.random.default_rng(3), config)
        plain, towards = made[0.0], made[1.0]
        np.testing.assert_array_equal(plain.picks, towards.picks)  # the same picks, lifts and lengths drawn
        moves = towards.places - towards.picks
        np.testing.assert_allclose(moves[:, 2], (plain.places - plain.picks)[:, 2])
        target = goals[0, towards.pick_vertices, :2] - towards.picks[:, :2]  # yaw 0's goal lies nearest (yaw 180's
        # is the sheet mirrored in x: every vertex but the middle column's further away)
        assert np.linalg.norm(goals[0] - mesh.positions, axis=-1).mean() < np.linalg.norm(
            goals[1] - mesh.positions, axis=-1).mean()
        np.testing.assert_allclose(np.linalg.norm(moves[:, :2], axis=1), length, atol=1e-6)
        np.testing.assert_allclose(moves[:, :2] / length, target / np.linalg.norm(target, axis=1, keepdims=True),
                                   atol=1e-6)
    half = sample_candidates(trousers_sheet((0.0, 0.3)), CAMERA, np.random.default_rng(3), PlannerConfig(
        task="canonicalization", sampler=SamplerConfig(num_candidates=400, include_noop=False, goal_probability=0.5)))
    heading_home = (half.places - half.picks)[:, 1] < -0.19  # straight back along -y by the longest pull
    assert heading_home.mean() == pytest.approx(0.5, abs=0.1)


def test_goal_picks_take_the_vertices_out_of_place_and_put_them_back():
    from medor_core.types import InvalidDataError
    from medor_planner.planner import sample_candidates

    mesh = trousers_sheet()  # at its goal but for a quarter (x > 0.04) moved 0.1 m along y
    away = mesh.positions[:, 0] > 0.04 + 1e-6
    positions = mesh.positions.copy()
    positions[away, 1] += 0.1
    mesh = dataclasses.replace(mesh, positions=positions)
    goal = canonical_goals(mesh)[0]
    made = {}
    for share in (0.0, 0.5, 1.0):
        config = PlannerConfig(task="canonicalization", sampler=SamplerConfig(
            num_candidates=400, include_noop=False, goal_probability=1.0, goal_pick_probability=share))
        made[share] = sample_candidates(mesh, CAMERA, np.random.default_rng(4), config)
    picked = made[1.0]
    assert away[picked.pick_vertices].all(), "only the vertices out of place are picked (the rest lie at the goal)"
    np.testing.assert_allclose(picked.picks, mesh.positions[picked.pick_vertices], atol=1e-6)
    np.testing.assert_allclose(picked.places[:, :2], goal[picked.pick_vertices, :2], atol=1e-6)  # put straight back
    assert away[made[0.0].pick_vertices].mean() < 0.8  # the corner picks alone: anywhere on the sheet
    moved = made[0.5].pick_vertices != made[0.0].pick_vertices
    assert moved.mean() == pytest.approx(0.5, abs=0.08)  # half of them (bar a few drawn onto their own vertex)
    with pytest.raises(InvalidDataError, match="goal_pick_probability"):
        SamplerConfig(goal_pick_probability=-0.1)


def test_flattening_goal_pulls_head_for_the_flat_pose_fitted_where_the_cloth_lies():
    from medor_planner.planner import ModelChoice, flat_pose_goal, sample_candidates

    laid = trousers_sheet()  # the flat pose itself, then turned by 30 degrees about the vertical and moved
    turn = np.array([[np.cos(0.5), -np.sin(0.5), 0.0], [np.sin(0.5), np.cos(0.5), 0.0], [0.0, 0.0, 1.0]])
    moved = dataclasses.replace(laid, positions=(laid.positions @ turn.T + [0.05, -0.03, 0.0]).astype(np.float32))
    np.testing.assert_allclose(flat_pose_goal(moved)[0], moved.positions, atol=1e-5)  # it lies flat already
    over = moved.positions * [-1.0, 1.0, 1.0]  # turned over (mirrored): flat as well, and fitted as such
    np.testing.assert_allclose(flat_pose_goal(dataclasses.replace(moved, positions=over))[0], over, atol=1e-5)
    # a quarter of the sheet folded over (x > 0.04 before the turn): its goals lie back out beyond the fold
    flap = laid.positions[:, 0] > 0.04 + 1e-6
    layered = laid.positions.astype(np.float64).copy()
    layered[flap, 0] = 0.08 - layered[flap, 0]
    layered[flap, 2] += 0.006
    crumpled = dataclasses.replace(moved, positions=(layered @ turn.T + [0.05, -0.03, 0.0]).astype(np.float32))
    goal = flat_pose_goal(crumpled)[0]
    unfolding = (goal[:, :2] - crumpled.positions[:, :2]) @ turn[:2, 0]  # along the turned sheet's x axis
    assert (unfolding[flap] > 0.01).all(), "the flap's goals lie back out beyond the fold"
    config = PlannerConfig(sampler=SamplerConfig(num_candidates=200, include_noop=False, pick_strategy="bbox",
                                                 goal_probability=1.0))
    towards = sample_candidates(crumpled, CAMERA, np.random.default_rng(2), config)
    target = goal[towards.pick_vertices, :2] - towards.picks[:, :2]
    far = np.linalg.norm(target, axis=1) > 1e-3
    moves = towards.places[far, :2] - towards.picks[far, :2]
    np.testing.assert_allclose(np.linalg.norm(moves, axis=1), np.minimum(np.linalg.norm(target[far], axis=1), 0.2),
                               atol=1e-6)
    # a mesh without canonical coordinates (the point-cloud mesh: its rest pose is its present shape) or
    # without rest positions keeps the sampler's other pulls
    plain_config = dataclasses.replace(config.sampler, goal_probability=0.0)
    for bare in (dataclasses.replace(crumpled, canonical_coords=None, rest_positions=crumpled.positions.copy()),
                 dataclasses.replace(crumpled, rest_positions=None)):
        plain = sample_actions(bare, CAMERA, np.random.default_rng(2), plain_config)
        np.testing.assert_array_equal(sample_candidates(bare, CAMERA, np.random.default_rng(2), config).places,
                                      plain.places)
    per_category = PlannerConfig(category_models={"Trousers": ModelChoice("xpbd", 20, goal_probability=0.5)})
    assert per_category.sampler_for("Trousers").goal_probability == 0.5 and per_category.sampler_for("Shirt").goal_probability == 0.0


def test_goal_pulls_need_the_goal_set():
    from medor_core.types import InvalidDataError

    mesh = trousers_sheet((0.1, 0.0))
    with pytest.raises(InvalidDataError, match="goal_probability 1.0: needs the goal set"):
        sample_actions(mesh, CAMERA, np.random.default_rng(1), SamplerConfig(goal_probability=1.0))
    with pytest.raises(InvalidDataError, match="goal_probability"):
        SamplerConfig(goal_probability=1.5)


def test_an_unknown_pick_strategy_is_refused():
    from medor_core.types import InvalidDataError

    with pytest.raises(InvalidDataError, match="pick_strategy"):
        SamplerConfig(pick_strategy="edges")


def test_batched_coverage_agrees_with_the_exact_metric():
    rng = np.random.default_rng(2)
    meshes = rng.uniform(-0.1, 0.1, (6, 200, 3))
    exact = np.array([coverage(m) for m in meshes])
    np.testing.assert_allclose(batched_coverage(meshes), exact, rtol=0.02)
    np.testing.assert_allclose(batched_coverage(meshes, chunk=4), batched_coverage(meshes), rtol=0.01)


def test_batched_coverage_counts_only_the_workspace_when_asked():
    side = np.linspace(-0.1, 0.1, 21)
    sheet = np.stack(np.meshgrid(side, side, [0.0], indexing="ij"), axis=-1).reshape(-1, 3)
    half_out = sheet + [0.25, 0.0, 0.0]  # x from 0.15 to 0.35: half beyond 0.25
    whole, clipped = batched_coverage(np.stack([half_out, half_out]), half_extent=None)[0], \
        batched_coverage(np.stack([half_out]), half_extent=0.25)[0]
    np.testing.assert_allclose(clipped / whole, (0.25 - 0.14) / (0.36 - 0.14), rtol=0.03)
    np.testing.assert_allclose(batched_coverage(sheet[None], half_extent=0.25), batched_coverage(sheet[None]))


def test_flattening_reward_prefers_the_flat_sheet_to_the_folded_one():
    sheet = flat_sheet(9, 0.16)
    rewards = score(np.stack([folded(sheet), sheet.positions]), "flattening", sheet, PlannerConfig())
    assert rewards[1] > 1.5 * rewards[0]


def test_canonicalization_reward_is_highest_at_a_goal():
    sheet = flat_sheet(7, 0.12)
    mesh = ClothMesh(positions=sheet.positions, faces=sheet.faces, rest_positions=sheet.positions * [1, 0, 1]
                     + [0, 0, 0.05], category="Trousers")
    goals = canonical_goals(mesh)
    assert goals.shape == (2, mesh.num_vertices, 3)
    shifted = goals[1] + [0.05, 0.0, 0.0]
    rewards = score(np.stack([shifted, goals[1], goals[0]]), "canonicalization", mesh, PlannerConfig(task="canonicalization"))
    assert rewards[1] == pytest.approx(0.0, abs=1e-9) and rewards[2] == pytest.approx(0.0, abs=1e-9)
    assert rewards[0] == pytest.approx(-0.05, abs=1e-6)


def test_the_planner_picks_the_obviously_best_candidate():
    sheet = flat_sheet(9, 0.16)
    mesh = ClothMesh(positions=folded(sheet), faces=sheet.faces)
    candidates = sample_actions(mesh, CAMERA, np.random.default_rng(1), SamplerConfig(num_candidates=4))
    finals = np.stack([folded(sheet)] * 5)
    finals[2] = sheet.positions  # only candidate 2 unfolds the sheet
    chosen = best_plan(mesh, candidates, RolloutResult(finals), PlannerConfig())
    assert chosen.action.pick_vertex == candidates.pick_vertices[2]
    np.testing.assert_array_equal(chosen.action.pick, candidates.picks[2])
    assert chosen.reward == pytest.approx(chosen.rewards.max()) and chosen.action.method == "medor"


def test_planning_with_xpbd_unfolds_a_folded_sheet_in_prediction():
    sheet = flat_sheet(9, 0.16)
    mesh = ClothMesh(positions=folded(sheet), faces=sheet.faces, rest_positions=sheet.positions)
    chosen = plan(mesh, CAMERA, lambda request: predict(XpbdModel(), request), np.random.default_rng(0),
                  PlannerConfig(sampler=SamplerConfig(num_candidates=40)))
    assert chosen.reward > coverage(mesh.positions) * 1.1


def test_the_area_reward_matches_the_metric_and_counts_only_the_workspace():
    from medor_core.metrics import projected_area

    sheet = flat_sheet(9, 0.2)
    rng = np.random.default_rng(0)
    meshes = np.stack([sheet.positions + rng.normal(0, 0.003, sheet.positions.shape) for _ in range(5)])
    folded_sheet = folded(sheet)
    meshes = np.concatenate([meshes, folded_sheet[None], (sheet.positions + [0.2, 0.0, 0.0])[None]])
    areas = batched_projected_area(meshes, sheet.faces, half_extent=0.265)
    exact = [projected_area(m, sheet.faces, half_extent=0.265) for m in meshes]
    np.testing.assert_allclose(areas, exact, rtol=0.02)
    assert areas[5] == pytest.approx(areas[0] / 2, rel=0.05)  # folded in half: half the area
    assert areas[6] == pytest.approx(0.2 * (0.265 - 0.1), rel=0.03)  # beyond the workspace edge: not counted


def test_model_choices_parse_per_category_and_a_bad_entry_names_the_field_and_entry():
    from medor_planner.planner import ModelChoice, parse_model_choices

    assert parse_model_choices("", "flattening_models") == {}
    assert parse_model_choices(" Shirt=mujoco:40 , Dress = xpbd : 200 ", "flattening_models") == {
        "Shirt": ModelChoice("mujoco", 40), "Dress": ModelChoice("xpbd", 200)}
    for text, says in [("Sock=mujoco:40", "CATEGORY one of"), ("Shirt=physx:40", "model 'physx' is not one of"),
                       ("Shirt=mujoco", "candidates '' is not a number"), ("Shirt=mujoco:0", "in [1, 4096]"),
                       ("Shirt=mujoco:40,Shirt=xpbd:500", "Shirt is named twice"),
                       ("Shirt=mujoco:40:paint", "reward 'paint' is not one of discs, area"),
                       ("Shirt=mujoco:40:", "reward '' is not one of")]:
        with pytest.raises(ValueError, match="flattening_models") as error:
            parse_model_choices(text, "flattening_models")
        assert says in str(error.value), (text, str(error.value))
    assert parse_model_choices("Skirt=mujoco:40:area, Shirt=xpbd:500:discs", "flattening_models") == {
        "Skirt": ModelChoice("mujoco", 40, "area"), "Shirt": ModelChoice("xpbd", 500, "discs")}
    with pytest.raises(ValueError, match="canonicalization_models: entry 'Skirt=mujoco:40:area': .*flattening only"):
        parse_model_choices("Skirt=mujoco:40:area", "canonicalization_models", rewards=False)
    # a category's own share of outward pulls, after the reward or alone, in either table
    assert parse_model_choices("Shirt=mujoco:40:area:outward=1, Trousers=xpbd:500:outward=0.5", "flattening_models") == {
        "Shirt": ModelChoice("mujoco", 40, "area", 1.0), "Trousers": ModelChoice("xpbd", 500, "", 0.5)}
    assert parse_model_choices("Shirt=xpbd:500:outward=0.25", "canonicalization_models", rewards=False) == {
        "Shirt": ModelChoice("xpbd", 500, "", 0.25)}
    assert parse_model_choices("Shirt=xpbd:500:goals=0.5", "canonicalization_models", rewards=False) == {
        "Shirt": ModelChoice("xpbd", 500, goal_probability=0.5)}
    # and of picks at fold edges, with or without the other options
    assert parse_model_choices("Trousers=xpbd:500:folds=0.5, Shirt=mujoco:40:area:outward=1:folds=1",
                               "flattening_models") == {
        "Trousers": ModelChoice("xpbd", 500, "", None, 0.5), "Shirt": ModelChoice("mujoco", 40, "area", 1.0, 1.0)}
    for text, says in [("Shirt=mujoco:40:outward=2", "outward '2' is not a number in [0, 1]"),
                       ("Shirt=mujoco:40:outward=lots", "outward 'lots' is not a number in [0, 1]"),
                       ("Shirt=mujoco:40:folds=-1", "folds '-1' is not a number in [0, 1]"),
                       ("Shirt=mujoco:40:creases=1", "reward 'creases=1' is not one of"),
                       ("Shirt=mujoco:40:area:discs", "reward 'discs' is not one of discs, area (given once)")]:
        with pytest.raises(ValueError, match="flattening_models") as error:
            parse_model_choices(text, "flattening_models")
        assert says in str(error.value), (text, str(error.value))
    # a cascade: the entry's model over every candidate, a second model over its best K
    assert parse_model_choices("Trousers=xpbd:500:discs:rerank=mujoco/10", "flattening_models") == {
        "Trousers": ModelChoice("xpbd", 500, "discs", rerank_model="mujoco", rerank_top=10)}
    assert parse_model_choices("Dress=xpbd:500:rerank=mujoco/5", "canonicalization_models", rewards=False) == {
        "Dress": ModelChoice("xpbd", 500, rerank_model="mujoco", rerank_top=5)}
    for text, says in [("Trousers=xpbd:500:rerank=physx/10", "rerank model 'physx' is not one of"),
                       ("Trousers=xpbd:500:rerank=mujoco/0", "rerank's K '0' is not a number in [1, 500]"),
                       ("Trousers=xpbd:20:rerank=mujoco/40", "rerank's K '40' is not a number in [1, 20]"),
                       ("Trousers=xpbd:500:rerank=mujoco", "rerank's K '' is not a number")]:
        with pytest.raises(ValueError, match="flattening_models") as error:
            parse_model_choices(text, "flattening_models")
        assert says in str(error.value), (text, str(error.value))


def test_a_cascade_rolls_out_the_first_models_best_again_and_the_second_chooses():
    from medor_planner.planner import ModelChoice, plan, shortlist
    from medor_planner.sampler import Candidates

    picks = np.arange(15, dtype=float).reshape(5, 3)
    candidates = Candidates(picks=picks, places=picks + 1, pick_vertices=np.arange(5), has_noop=True)
    finalists = shortlist(candidates, np.array([0.2, 0.9, 0.1, 0.5, 1.0]), 3)  # the no-op (last) rated best
    np.testing.assert_array_equal(finalists.pick_vertices, [1, 3, 0])  # best first, without the no-op
    np.testing.assert_array_equal(finalists.places, picks[[1, 3, 0]] + 1)
    assert not finalists.has_noop

    mesh = flat_sheet(5, 0.1)
    asked = []

    def predict(request):
        """xpbd rates candidate 2 best and 5 second; mujoco, given those two, the second of them best.
        Every other candidate crumples the mesh into a point; the runner-up shrinks it to 0.3 its size."""
        asked.append(request)
        finals = np.repeat(mesh.positions.mean(axis=0, keepdims=True)[None], request.num_actions, axis=0)
        finals = np.broadcast_to(finals, (request.num_actions,) + mesh.positions.shape).copy()
        best, runner_up = (2, 5) if request.model == "xpbd" else (1, 0)
        finals[best], finals[runner_up] = mesh.positions, mesh.positions * 0.3
        return RolloutResult(finals.astype(np.float32))

    config = PlannerConfig(sampler=SamplerConfig(num_candidates=8),
                           category_models={mesh.category: ModelChoice("xpbd", 8, rerank_model="mujoco", rerank_top=2)})
    chosen = plan(mesh, CAMERA, predict, np.random.default_rng(1), config)
    first, second = asked
    assert (first.model, first.num_actions, second.model, second.num_actions) == ("xpbd", 9, "mujoco", 2)
    np.testing.assert_array_equal(second.picks, first.picks[[2, 5]])  # the first model's best two, best first
    np.testing.assert_array_equal(chosen.action.pick, first.picks[5])  # the second model's choice
    asked.clear()
    alone = plan(mesh, CAMERA, predict, np.random.default_rng(1),
                 dataclasses.replace(config, category_models={mesh.category: ModelChoice("xpbd", 8)}))
    assert len(asked) == 1
    np.testing.assert_array_equal(alone.action.pick, first.picks[2])


def test_a_category_with_its_own_shares_samples_with_them_and_others_with_the_sampler():
    from medor_planner.planner import ModelChoice

    config = PlannerConfig(sampler=SamplerConfig(num_candidates=500, outward_probability=0.0, fold_probability=0.25),
                           category_models={"Shirt": ModelChoice("mujoco", 40, "area", 1.0),
                                            "Dress": ModelChoice("xpbd", 30),
                                            "Skirt": ModelChoice("xpbd", 20, "", None, 0.75)})
    shares = {category: (config.sampler_for(category).num_candidates, config.sampler_for(category).outward_probability,
                         config.sampler_for(category).fold_probability) for category in ("Shirt", "Dress", "Skirt")}
    assert shares == {"Shirt": (40, 1.0, 0.25), "Dress": (30, 0.0, 0.25), "Skirt": (20, 0.0, 0.75)}
    assert config.sampler_for("Trousers") == config.sampler


def test_a_category_with_its_own_reward_is_scored_with_it_and_others_with_the_task_reward():
    from medor_planner.planner import ModelChoice

    config = PlannerConfig(flattening_reward="discs", category_models={"Skirt": ModelChoice("xpbd", 30, "area"),
                                                                       "Dress": ModelChoice("xpbd", 30)})
    sheet = flat_sheet(9, 0.16)
    finals = np.stack([sheet.positions, folded(sheet)])
    area = batched_projected_area(finals, sheet.faces, config.workspace_half_extent)
    discs = batched_coverage(finals, config.coverage_radius, half_extent=config.workspace_half_extent)
    assert not np.allclose(area, discs)
    for category, expected in [("Skirt", area), ("Dress", discs), ("Shirt", discs)]:
        mesh = dataclasses.replace(sheet, category=category)
        np.testing.assert_allclose(score(finals, "flattening", mesh, config), expected, err_msg=category)


def test_a_category_with_its_own_model_is_sampled_and_rolled_out_with_it_and_others_are_not():
    from medor_planner.planner import ModelChoice

    config = PlannerConfig(sampler=SamplerConfig(num_candidates=30),
                           category_models={"Shirt": ModelChoice("mujoco", 7)})
    sheet = flat_sheet(9, 0.16)
    asked = []

    def predict_and_record(request):
        asked.append((request.model, request.num_actions))
        return predict(XpbdModel(), request)

    for category in ("Shirt", "Trousers"):
        mesh = ClothMesh(positions=folded(sheet), faces=sheet.faces, category=category)
        plan(mesh, CAMERA, predict_and_record, np.random.default_rng(0), config)
    assert asked == [("mujoco", 7 + 1), ("", 30 + 1)]  # + the no-op
