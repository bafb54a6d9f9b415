"""XPBD dynamics: a resting cloth stays at rest; a pull moves the picked vertex and keeps edge lengths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from medor_core.topology import edge_lengths, unique_edges
from medor_core.types import ClothMesh
from medor_dynamics.rollout import RolloutConfig, rollout
from medor_dynamics.xpbd import XpbdModel, bending_pairs, colour_matchings

torch.set_num_threads(1)


def flat_sheet(grid: int = 9, side: float = 0.16) -> ClothMesh:
    coords = np.linspace(-side / 2, side / 2, grid)
    x, y = np.meshgrid(coords, coords)
    positions = np.column_stack([x.ravel(), y.ravel(), np.full(grid * grid, 0.003)])
    index = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return ClothMesh(positions=positions, faces=faces, rest_positions=positions)


@pytest.fixture(scope="module")
def sheet():
    return flat_sheet()


def test_a_no_op_leaves_a_resting_cloth_at_rest(sheet):
    picks = sheet.positions[[0, 40]]
    final = rollout(XpbdModel(), sheet, picks, picks)
    np.testing.assert_allclose(final, np.broadcast_to(sheet.positions, final.shape), atol=1e-4)


def test_a_pull_brings_the_picked_vertex_to_the_place_point(sheet):
    picks = sheet.positions[[0, 40]]
    places = picks + [0.06, 0.02, 0.04]
    held = rollout(XpbdModel(), sheet, picks, places, config=RolloutConfig(settle_steps=0))
    np.testing.assert_allclose(held[[0, 1], [0, 40]], places, atol=1e-5)


def test_frames_hold_the_start_and_every_step_ending_in_the_final_positions(sheet):
    picks = sheet.positions[[0, 40]]
    places = picks + [0.06, 0.02, 0.04]
    config = RolloutConfig(pull_steps=3, settle_steps=2)
    frames = rollout(XpbdModel(), sheet, picks, places, config=config, frames=True)
    assert frames.shape == (2, 1 + 3 + 2, sheet.num_vertices, 3)
    np.testing.assert_allclose(frames[:, 0], np.broadcast_to(sheet.positions, frames[:, 0].shape), atol=1e-6)
    np.testing.assert_allclose(frames[[0, 1], 3, [0, 40]], places, atol=1e-5)  # held at the place after the pull
    np.testing.assert_array_equal(frames[:, -1], rollout(XpbdModel(), sheet, picks, places, config=config))


def test_a_pull_keeps_edge_lengths_within_5_percent(sheet):
    edges = unique_edges(sheet.faces)
    rest = edge_lengths(sheet.positions, edges)
    picks = sheet.positions[[0, 40, 80]]
    final = rollout(XpbdModel(), sheet, picks, picks + [0.08, 0.03, 0.05])
    for k in range(3):
        assert (edge_lengths(final[k], edges) / rest).max() < 1.05
    assert final[:, :, 2].min() >= 0.0029, "the cloth went through the table"


def test_colours_are_matchings_covering_every_pair(sheet):
    pairs = np.concatenate([unique_edges(sheet.faces), bending_pairs(sheet.faces)])
    colours = colour_matchings(pairs)
    assert sorted(np.concatenate(colours).tolist()) == list(range(len(pairs)))
    for colour in colours:
        nodes = pairs[colour].ravel()
        assert len(nodes) == len(set(nodes.tolist())), "two pairs of one colour share a node"


def test_hinges_are_the_edges_of_two_triangles_with_both_opposite_vertices():
    from medor_core.topology import hinges

    faces = np.array([[0, 1, 2], [2, 1, 3], [2, 3, 4]])  # a strip: edges (1, 2) and (2, 3) are inner
    found = hinges(faces)
    np.testing.assert_array_equal(found[:, :2], [[1, 2], [2, 3]])
    np.testing.assert_array_equal(np.sort(found[:, 2:], axis=1), [[0, 3], [1, 4]])
    np.testing.assert_array_equal(bending_pairs(faces), [[0, 3], [1, 4]])
