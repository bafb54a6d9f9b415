"""Test-time fine-tuning on synthetic meshes: chamfer to the observed points, the table term, the
canonical consistency term, the visibility schedule, and input validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from medor_perception.finetune import FinetuneConfig, consistency_targets, finetune

torch.set_num_threads(1)


def grid_mesh(side: int = 15, extent: float = 0.2, z: float = 0.03):
    """A flat (side x side) grid mesh over [-extent/2, extent/2]^2 at height z, canonical = its xy."""
    coords = np.linspace(-extent / 2, extent / 2, side)
    x, y = np.meshgrid(coords, coords)
    vertices = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]).astype(np.float32)
    index = np.arange(side * side).reshape(side, side)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    canonical = np.column_stack([(vertices[:, :2] + extent / 2) / extent, np.full(len(vertices), 0.5)])
    return vertices, faces, canonical


def plane_points(count: int, extent: float = 0.2, z: float = 0.01, seed: int = 0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-extent / 2, extent / 2, (count, 2))
    return np.column_stack([xy, np.full(count, z)]), np.column_stack([(xy + extent / 2) / extent, np.full(count, 0.5)])


def all_visible(positions: np.ndarray) -> np.ndarray:
    return np.ones(len(positions), bool)


@pytest.mark.parametrize("nearest", ["kdtree", "cdist"])
def test_mesh_above_the_points_moves_onto_them(nearest):
    vertices, faces, canonical = grid_mesh(z=0.03)
    points, points_canonical = plane_points(1500, z=0.01)
    result = finetune(vertices, faces, canonical, points, points_canonical, all_visible,
                      FinetuneConfig(nearest=nearest))
    before = np.abs(vertices[:, 2] - 0.01).mean()
    after = np.abs(result.vertices[:, 2] - 0.01).mean()
    assert after < before / 5
    assert result.vertices.dtype == np.float32 and result.vertices.shape == vertices.shape
    losses = result.losses
    assert set(losses) == {"total", "chamfer", "consistency", "table"}
    assert all(len(v) == 100 for v in losses.values())
    assert losses["total"][-1] < 0.1 * losses["total"][0] and losses["chamfer"][-1] < 0.1 * losses["chamfer"][0]
    assert (losses["consistency"][50:] == 0).all() and result.visible.all()


def test_kdtree_and_cdist_assignments_agree():
    vertices, faces, canonical = grid_mesh(side=10)
    points, points_canonical = plane_points(400, seed=1)
    results = [finetune(vertices, faces, canonical, points, points_canonical, all_visible,
                        FinetuneConfig(iterations=20, nearest=nearest)) for nearest in ("kdtree", "cdist")]
    assert np.allclose(results[0].vertices, results[1].vertices, atol=1e-5)
    lagged = finetune(vertices, faces, canonical, points, points_canonical, all_visible,
                      FinetuneConfig(nearest_every=5))
    assert np.abs(lagged.vertices[:, 2] - 0.01).mean() < 0.004


def test_table_term_lifts_vertices_out_of_the_table():
    vertices, faces, canonical = grid_mesh(side=8, z=-0.01)
    vertices[::2, 2] = 0.02  # half of them are above the table already and must stay put
    result = finetune(vertices, faces, canonical, np.zeros((0, 3)), np.zeros((0, 3)), all_visible)
    assert (result.vertices[:, 2] > 0).all()
    assert np.allclose(result.vertices[::2], vertices[::2])
    assert result.losses["table"][-1] < 0.01 * result.losses["table"][0]
    assert (result.losses["chamfer"] == 0).all() and (result.losses["consistency"] == 0).all()


def test_consistency_pulls_vertices_to_the_observed_points_of_their_canonical_coordinates():
    vertices, faces, canonical = grid_mesh(side=8, z=0.05)
    shift = np.array([0.02, -0.01, 0.0])
    # observed points with the vertices' own canonical coordinates, a little jittered, seen shifted
    rng = np.random.default_rng(2)
    points = np.repeat(vertices, 3, axis=0) + shift + rng.normal(0, 0.001, (3 * len(vertices), 3))
    points_canonical = np.repeat(canonical, 3, axis=0)
    points_canonical[:, :2] += rng.uniform(-0.002, 0.002, (len(points), 2))
    unmatched = canonical[:, 0] > 0.99  # one column of vertices sees no observed point
    keep = ~np.repeat(unmatched, 3)
    points, points_canonical = points[keep], points_canonical[keep]
    config = FinetuneConfig(chamfer_weight=0.0)
    seen = []
    result = finetune(vertices, faces, canonical, points, points_canonical,
                      lambda p: seen.append(p.copy()) or all_visible(p), config)
    targets = vertices + shift
    # the right-hand column's nearest occupied voxel is the neighbouring column, 1/7 of the box away
    # (more than consistency_radius = 2/64): those vertices are not matched and do not move
    error = np.linalg.norm(result.vertices - targets, axis=1)
    assert error[~unmatched].mean() < 0.003 < np.linalg.norm(shift) / 5
    assert np.allclose(result.vertices[unmatched], vertices[unmatched])
    losses = result.losses["consistency"]
    assert losses[49] < 0.05 * losses[0] and (losses[50:] == 0).all()
    # after iteration 50 the term is off and the restarted optimizer has nothing to follow
    assert np.allclose(seen[2], seen[-1], atol=1e-6)  # vertices at iteration 50 = final vertices

    off = finetune(vertices, faces, canonical, points, points_canonical, all_visible,
                   FinetuneConfig(chamfer_weight=0.0, consistency_iterations=0))
    assert np.allclose(off.vertices, vertices)


def test_consistency_targets_are_voxel_means():
    vertex_canonical = np.array([[0.5, 0.5, 0.5], [0.1, 0.1, 0.1], [0.9, 0.9, 0.9]])
    observed_canonical = np.array([[0.501, 0.502, 0.503], [0.505, 0.5, 0.5], [0.12, 0.1, 0.1]])
    observed = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    matched, targets = consistency_targets(vertex_canonical, observed, observed_canonical, 64, 2 / 64)
    assert matched.tolist() == [0, 1]  # the third vertex has no occupied voxel within the radius
    assert np.allclose(targets, [[2.0, 0.0, 0.0], [0.0, 5.0, 0.0]])


def test_visibility_is_recomputed_every_visibility_every_iterations():
    vertices, faces, canonical = grid_mesh(side=10)
    points, points_canonical = plane_points(500, z=0.01)
    calls = []
    hidden = np.arange(len(vertices)) % 2 == 1

    def visibility(positions):
        calls.append(positions.copy())
        return ~hidden

    config = FinetuneConfig(consistency_weight=0.0, visibility_every=25)
    result = finetune(vertices, faces, canonical, points, points_canonical, visibility, config)
    assert result.visibility_calls == (0, 25, 50, 75, 100) and len(calls) == 5
    assert all(c.shape == vertices.shape and c.dtype == np.float32 for c in calls)
    assert np.allclose(calls[0], vertices) and not np.allclose(calls[1], vertices)
    assert np.array_equal(result.visible, ~hidden)
    # hidden vertices are nobody's nearest visible vertex: the chamfer does not move them
    assert np.allclose(result.vertices[hidden], vertices[hidden])
    assert np.abs(result.vertices[~hidden, 2] - 0.01).mean() < 0.004

    calls.clear()
    finetune(vertices, faces, canonical, points, points_canonical, visibility,
             FinetuneConfig(iterations=10, visibility_every=3))
    assert len(calls) == 5  # iterations 0, 3, 6, 9 and the final vertices


def test_bad_inputs_raise_value_errors_naming_the_argument():
    vertices, faces, canonical = grid_mesh(side=4)
    points, points_canonical = plane_points(20)
    good = dict(vertices=vertices, faces=faces, vertex_canonical=canonical, observed_points=points,
                observed_canonical=points_canonical, visibility=all_visible)
    bad_cases = {
        "vertices": [vertices[:, :2], np.full_like(vertices, np.nan), vertices[:0]],
        "faces": [faces[:, :2], faces + 100, faces.astype(np.float64) + 0.5],
        "vertex_canonical": [canonical[:-1], canonical + 2.0],
        "observed_points": [points[:, :2], np.vstack([points[:-1], [np.inf, 0, 0]])],
        "observed_canonical": [points_canonical[:-1], np.full_like(points_canonical, np.nan)],
        "visibility": [None, lambda p: np.ones(3, bool)],
    }
    for name, values in bad_cases.items():
        for value in values:
            with pytest.raises(ValueError, match=name):
                finetune(**{**good, name: value}, config=FinetuneConfig(iterations=2))
    with pytest.raises(ValueError, match="config"):
        finetune(**good, config={"iterations": 2})
    for field, value in (("iterations", -1), ("learning_rate", 0.0), ("visibility_every", 0),
                         ("table_weight", float("nan")), ("nearest", "brute")):
        with pytest.raises(ValueError, match=field):
            FinetuneConfig(**{field: value})
