"""Task metrics against analytic areas and hand-computed normalized improvements."""

from __future__ import annotations

import math

import numpy as np
import pytest

from medor_core.metrics import (
    canonical_distance,
    coverage,
    normalized_improvement_canonicalization,
    normalized_improvement_flattening,
)
from medor_core.types import InvalidDataError

R = 0.01


def grid_square(side: float, spacing: float) -> np.ndarray:
    coords = np.arange(0.0, side + spacing / 2, spacing)
    x, y = np.meshgrid(coords, coords)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def filled_disc(radius: float, spacing: float) -> np.ndarray:
    """Vertices on concentric rings ``spacing`` apart (the outermost at ``radius``), ~``spacing`` along each."""
    points = [np.zeros((1, 3))]
    for ring in np.arange(spacing, radius + spacing / 2, spacing):
        angles = np.linspace(0.0, 2 * np.pi, int(np.ceil(2 * np.pi * ring / spacing)), endpoint=False)
        points.append(np.column_stack([ring * np.cos(angles), ring * np.sin(angles), np.zeros(len(angles))]))
    return np.vstack(points)


def test_single_vertex_covers_a_disc():
    assert coverage(np.zeros((1, 3)), radius=R) == pytest.approx(math.pi * R * R, rel=0.01)


def test_single_vertex_anywhere_on_the_grid_covers_a_disc():
    rng = np.random.default_rng(0)
    for centre in rng.uniform(-1.0, 1.0, (50, 3)):
        assert coverage(centre[None], radius=R) == pytest.approx(math.pi * R * R, rel=0.01)


def test_separate_vertices_cover_separate_discs():
    points = grid_square(0.2, 0.05)  # 25 vertices 5 cm apart: discs of 1 cm never overlap
    assert coverage(points, radius=R) == pytest.approx(len(points) * math.pi * R * R, rel=0.01)


@pytest.mark.parametrize("side", [0.1, 0.3])
def test_dense_flat_square_covers_its_area_grown_by_the_radius(side):
    """Minkowski sum of a square and a disc: L^2 + 4 L r + pi r^2."""
    analytic = side * side + 4 * side * R + math.pi * R * R
    assert coverage(grid_square(side, R / 2), radius=R) == pytest.approx(analytic, rel=0.01)


def test_dense_flat_disc_covers_its_area_grown_by_the_radius():
    radius = 0.12
    analytic = math.pi * (radius + R) ** 2
    assert coverage(filled_disc(radius, R / 2), radius=R) == pytest.approx(analytic, rel=0.01)


def test_coverage_ignores_height_and_duplicates():
    points = grid_square(0.1, R / 2)
    lifted = points + [0.0, 0.0, 0.2]
    assert coverage(lifted) == coverage(points) == coverage(np.vstack([points, points]))
    assert coverage(points[:, :2]) == coverage(points)


def test_folding_a_sheet_in_half_halves_its_coverage():
    sheet = grid_square(0.2, R / 2)
    folded = sheet.copy()
    right = folded[:, 0] > 0.1
    folded[right, 0] = 0.2 - folded[right, 0]
    assert coverage(folded) / coverage(sheet) == pytest.approx((0.1 + 2 * R) / (0.2 + 2 * R), rel=0.02)


def test_coverage_rejects_bad_input():
    with pytest.raises(InvalidDataError):
        coverage(np.zeros((3, 4)))
    with pytest.raises(InvalidDataError):
        coverage(np.array([[np.nan, 0.0, 0.0]]))
    assert coverage(np.zeros((0, 3))) == 0.0


def test_canonical_distance_is_the_mean_vertex_distance_to_the_nearest_goal():
    positions = np.zeros((4, 3))
    goals = np.stack([np.full((4, 3), 1.0), positions + [0.0, 0.0, 0.1]])
    assert canonical_distance(positions, goals) == pytest.approx(0.1)
    assert canonical_distance(positions, goals[0]) == pytest.approx(math.sqrt(3))


def test_rigid_canonical_distance_ignores_a_rotation_and_shift_in_the_table_plane():
    rng = np.random.default_rng(1)
    goal = rng.uniform(-0.1, 0.1, (30, 3))
    angle = 0.7
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    moved = goal @ rotation.T + [0.05, -0.02, 0.0]
    assert canonical_distance(moved, goal) > 0.01
    assert canonical_distance(moved, goal, rigid=True) == pytest.approx(0.0, abs=1e-9)


def test_canonical_distance_rejects_mismatched_shapes():
    with pytest.raises(InvalidDataError):
        canonical_distance(np.zeros((4, 3)), np.zeros((2, 5, 3)))


def test_flattening_ni_by_hand():
    # C_0 = 0.04, C_max = 0.10, C_t = 0.07: half of the possible improvement
    assert normalized_improvement_flattening(0.07, 0.04, 0.10) == pytest.approx(0.5)
    assert normalized_improvement_flattening(0.10, 0.04, 0.10) == pytest.approx(1.0)
    assert normalized_improvement_flattening(0.03, 0.04, 0.10) == pytest.approx(-1 / 6)
    with pytest.raises(InvalidDataError):
        normalized_improvement_flattening(0.05, 0.10, 0.10)


def test_canonicalization_ni_by_hand():
    # D_0 = 0.08 m, D_t = 0.02 m: three quarters of the distance removed
    assert normalized_improvement_canonicalization(0.02, 0.08) == pytest.approx(0.75)
    assert normalized_improvement_canonicalization(0.08, 0.08) == pytest.approx(0.0)
    with pytest.raises(InvalidDataError):
        normalized_improvement_canonicalization(0.01, 0.0)


def sheet_mesh(side: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    coords = np.linspace(-side / 2, side / 2, n)
    x, y = np.meshgrid(coords, coords)
    positions = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return positions, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_projected_area_of_a_square_sheet_is_its_area_at_any_resolution():
    from medor_core.metrics import projected_area

    for n in (3, 11, 41):
        positions, faces = sheet_mesh(0.2, n)
        assert projected_area(positions, faces) == pytest.approx(0.04, rel=0.01)


def test_projected_area_counts_overlapping_layers_once_and_ignores_height():
    from medor_core.metrics import projected_area

    positions, faces = sheet_mesh(0.2, 11)
    folded = positions.copy()
    right = folded[:, 0] > 0
    folded[right, 0] *= -1
    folded[right, 2] = 0.01
    assert projected_area(folded, faces) == pytest.approx(0.02, rel=0.01)
    lifted = positions + [0.0, 0.0, 0.3]
    assert projected_area(lifted, faces) == pytest.approx(0.04, rel=0.01)


def test_projected_area_of_a_triangle_and_a_polygon_disc_match_their_analytic_areas():
    from medor_core.metrics import projected_area

    triangle = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.03, 0.07, 0.0]])
    assert projected_area(triangle, [[0, 1, 2]]) == pytest.approx(0.5 * 0.1 * 0.07, rel=0.02)
    assert projected_area(triangle, [[0, 2, 1]]) == pytest.approx(0.5 * 0.1 * 0.07, rel=0.02)  # either winding
    angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    disc = np.vstack([[0, 0, 0], np.column_stack([0.05 * np.cos(angles), 0.05 * np.sin(angles), np.zeros(64)])])
    fan = np.column_stack([np.zeros(64, int), 1 + np.arange(64), 1 + (np.arange(64) + 1) % 64])
    assert projected_area(disc, fan) == pytest.approx(0.5 * 64 * 0.05**2 * np.sin(2 * np.pi / 64), rel=0.01)


def test_projected_area_counts_only_the_workspace_when_asked():
    from medor_core.metrics import projected_area

    positions, faces = sheet_mesh(0.2, 11)
    shifted = positions + [0.2, 0.0, 0.0]  # x from 0.1 to 0.3
    assert projected_area(shifted, faces, half_extent=0.25) == pytest.approx(0.15 * 0.2, rel=0.01)
    assert projected_area(shifted + [1.0, 0, 0], faces, half_extent=0.25) == 0.0
