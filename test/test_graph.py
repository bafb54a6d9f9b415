"""Dynamics graphs: mesh edges both ways with rest lengths; collision edges match a brute-force search."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from medor_dynamics.graph import COLLISION_RADIUS_M, collision_edges, mesh_graph
from medor_sim_bridge.garments import downsample, make_garment


def planning_mesh():
    return downsample(make_garment("Shirt", 1, 0.02))


def test_mesh_edges_go_both_ways_with_rest_lengths():
    mesh = planning_mesh()
    graph = mesh_graph(mesh.faces, mesh.rest_positions)
    pairs = set(zip(graph.senders.tolist(), graph.receivers.tolist()))
    assert all((j, i) in pairs for i, j in pairs) and len(pairs) == len(graph.senders)
    expected = np.linalg.norm(mesh.rest_positions[graph.senders] - mesh.rest_positions[graph.receivers], axis=1)
    np.testing.assert_allclose(graph.rest_lengths.numpy(), expected, rtol=1e-6)
    assert graph.neighbours.diagonal().all() and graph.neighbours[graph.senders, graph.receivers].all()


@pytest.mark.parametrize("radius", [COLLISION_RADIUS_M, 0.006])
def test_collision_edges_match_a_brute_force_radius_search_per_candidate(radius):
    mesh = planning_mesh()
    graph = mesh_graph(mesh.faces, mesh.rest_positions)
    rng = np.random.default_rng(0)
    k, n = 5, len(mesh.rest_positions)
    # crumple each candidate differently: squash towards the centre so that far vertices come close
    batch = np.stack([mesh.rest_positions * rng.uniform(0.2, 0.6) + rng.normal(0, 0.005, (n, 3)) for _ in range(k)])
    senders, receivers = collision_edges(torch.as_tensor(batch), graph.neighbours, radius, chunk=2)
    found = set(zip(senders.tolist(), receivers.tolist()))
    neighbours = graph.neighbours.numpy()
    expected = set()
    for c in range(k):
        for i, j in cKDTree(batch[c]).query_pairs(radius - 1e-9):
            if not neighbours[i, j]:
                expected |= {(c * n + i, c * n + j), (c * n + j, c * n + i)}
    assert found == expected and len(found) > (100 if radius > 0.01 else 4)
    assert len(senders) == len(found), "an edge found twice"


def test_batched_mesh_edges_form_a_disjoint_graph():
    mesh = planning_mesh()
    graph = mesh_graph(mesh.faces, mesh.rest_positions)
    senders, receivers, rest = graph.batched(3)
    n = graph.num_nodes
    assert len(senders) == 3 * len(graph.senders)
    assert torch.equal(senders // n, receivers // n), "an edge joins two candidates"
    assert torch.equal(rest, graph.rest_lengths.repeat(3))
