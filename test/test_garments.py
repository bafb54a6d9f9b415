"""Procedural garments: sewn two-layer manifolds with the right openings, canonical coordinates, seeds."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from medor_core.types import CATEGORIES, InvalidDataError
from medor_core.canonical import SYMMETRY_ORDER
from medor_sim_bridge.garments import SHEET_SIDE_M, downsample, make_garment

OPENINGS = {
    "Trousers": {"waist", "left_leg", "right_leg"},
    "Shirt": {"hem", "neck", "left_cuff", "right_cuff"},
    "Dress": {"hem", "neck", "left_armhole", "right_armhole"},
    "Skirt": {"waist", "hem"},
    "Jumpsuit": {"neck", "left_armhole", "right_armhole", "left_leg", "right_leg"},
}
SEEDS = (0, 7)
RESOLUTION = 0.02  # coarser than the default: fast tests


def edge_face_counts(faces: np.ndarray) -> dict[tuple[int, int], int]:
    counts: dict[tuple[int, int], int] = defaultdict(int)
    for a, b, c in faces.tolist():
        for u, v in ((a, b), (b, c), (c, a)):
            counts[(min(u, v), max(u, v))] += 1
    return counts


def components(pairs: list[tuple[int, int]]) -> list[set[int]]:
    """Node sets of the connected components of the graph with these edges (scipy csgraph)."""
    nodes = sorted({u for pair in pairs for u in pair})
    index = {u: i for i, u in enumerate(nodes)}
    rows, cols = zip(*[(index[u], index[v]) for u, v in pairs])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(nodes), len(nodes)))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, set[int]] = defaultdict(set)
    for u, label in zip(nodes, labels):
        groups[label].add(u)
    return list(groups.values())


def boundary_loops(faces: np.ndarray) -> list[set[int]]:
    """Vertex sets of the connected components of the boundary edges (edges of one face)."""
    return components([e for e, n in edge_face_counts(faces).items() if n == 1])


@pytest.fixture(scope="module", params=[(c, s) for c in CATEGORIES for s in SEEDS], ids=lambda p: f"{p[0]}-{p[1]}")
def garment(request):
    category, seed = request.param
    return make_garment(category, seed, RESOLUTION)


def test_every_edge_has_one_or_two_faces(garment):
    assert set(edge_face_counts(garment.faces).values()) == {1, 2}


def test_every_vertex_has_a_single_fan_of_faces(garment):
    """Manifold with boundary: the faces around each vertex form one connected fan."""
    around: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for a, b, c in garment.faces.tolist():
        around[a].append((b, c))
        around[b].append((c, a))
        around[c].append((a, b))
    assert len(around) == garment.num_vertices, "unreferenced vertices"
    for vertex, rim in around.items():
        assert len(components(rim)) == 1, f"vertex {vertex} joins two fans"


def test_faces_are_consistently_oriented(garment):
    directed = [(u, v) for a, b, c in garment.faces.tolist() for u, v in ((a, b), (b, c), (c, a))]
    assert len(directed) == len(set(directed)), "an edge is used twice in the same direction"


def test_faces_are_counter_clockwise_seen_from_outside(garment):
    """Positive signed volume: the winding number (perception's shape target) is +1 inside."""
    corners = garment.rest_positions.astype(np.float64)[garment.faces]
    signed_volume = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6
    assert signed_volume > 0


def test_no_degenerate_faces(garment):
    p = garment.rest_positions.astype(np.float64)
    f = garment.faces
    areas = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    assert areas.min() > 0.02 * RESOLUTION**2
    assert len({tuple(sorted(face)) for face in f.tolist()}) == len(f), "duplicated faces"


def test_openings_are_the_garments_boundary_loops(garment):
    assert {o.name for o in garment.openings} == OPENINGS[garment.category]
    loops = boundary_loops(garment.faces)
    assert len(loops) == len(OPENINGS[garment.category])
    for opening in garment.openings:
        assert any(set(opening.vertices.tolist()) <= loop for loop in loops), opening.name


def test_euler_characteristic_is_that_of_a_sphere_with_one_hole_per_opening(garment):
    edges = len(edge_face_counts(garment.faces))
    assert garment.num_vertices - edges + len(garment.faces) == 2 - len(OPENINGS[garment.category])


def test_layers_are_apart_except_at_the_seams(garment):
    y = garment.rest_positions[:, 1]
    assert (y[garment.layer == 1] > 0).all() and (y[garment.layer == -1] < 0).all()
    assert (y[garment.layer == 0] == 0).all() and (garment.layer == 0).any()


def test_canonical_coordinates_lie_in_the_box_and_follow_the_pose(garment):
    c = garment.canonical_coords
    assert c.min() >= 0.0 and c.max() <= 1.0
    order = np.argsort(garment.rest_positions[:, 2])
    assert np.all(np.diff(c[order, 2]) >= -1e-6), "canonical z must grow with height"


def test_the_same_seed_gives_the_same_garment():
    a, b = make_garment("Shirt", 3, RESOLUTION), make_garment("Shirt", 3, RESOLUTION)
    np.testing.assert_array_equal(a.rest_positions, b.rest_positions)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_other_seeds_give_other_proportions():
    sizes = {tuple(make_garment("Dress", seed, RESOLUTION).extents().round(4)) for seed in range(5)}
    assert len(sizes) == 5


def test_sizes_follow_the_paper_within_its_spread():
    extents = np.array([make_garment("Trousers", seed, RESOLUTION).extents() for seed in range(12)])
    np.testing.assert_allclose(extents.mean(axis=0), [0.29, 0.12, 0.27], atol=0.04)


def test_finer_resolution_gives_more_vertices():
    assert make_garment("Skirt", 1, 0.015).num_vertices > 1.5 * make_garment("Skirt", 1, 0.025).num_vertices


def test_bad_arguments_are_refused():
    with pytest.raises(InvalidDataError, match="category"):
        make_garment("Sock", 0)
    with pytest.raises(InvalidDataError, match="resolution"):
        make_garment("Skirt", 0, resolution=0.5)


def test_symmetry_orders_are_the_papers():
    assert SYMMETRY_ORDER == {"Trousers": 2, "Shirt": 1, "Dress": 2, "Skirt": 12, "Jumpsuit": 2, "Sheet": 4}


def test_the_test_sheet_is_one_flat_square_layer_with_one_boundary_opening():
    sheet = make_garment("Sheet", 0)
    p = sheet.rest_positions
    np.testing.assert_allclose(np.ptp(p, axis=0), [SHEET_SIDE_M, 0.0, SHEET_SIDE_M], atol=1e-6)
    assert (sheet.layer == 1).all()
    edges = np.sort(np.vstack([sheet.faces[:, [0, 1]], sheet.faces[:, [1, 2]], sheet.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() == 2, "a manifold single layer"
    assert [o.name for o in sheet.openings] == ["edge"]
    boundary = p[sheet.openings[0].vertices]
    on_side = np.isclose(np.abs(boundary[:, 0]), SHEET_SIDE_M / 2) | np.isclose(boundary[:, 2] % SHEET_SIDE_M, 0.0)
    assert on_side.all()
    assert sheet.canonical_coords.min() >= 0 and sheet.canonical_coords.max() <= 1
    assert 50 < downsample(sheet).num_vertices < sheet.num_vertices


def test_planning_mesh_is_registered_to_the_sim_mesh():
    garment = make_garment("Trousers", 2, 0.015)
    planning = downsample(garment, 0.025)
    assert 100 < planning.num_vertices < garment.num_vertices
    assert planning.registration.min() >= 0 and planning.registration.max() < garment.num_vertices
    np.testing.assert_array_equal(planning.rest_positions, garment.rest_positions[planning.registration])
    assert planning.faces.max() < planning.num_vertices and len(planning.faces) > planning.num_vertices


def test_cli_prints_the_table_and_writes_the_preview(tmp_path, capsys):
    from medor_sim_bridge.garments_cli import main

    png = tmp_path / "garments.png"
    assert main(["--stats", "--instances", "2", "--resolution", "0.025", "--preview", str(png)]) == 0
    out = capsys.readouterr().out
    assert "| Avg. No. of vertices (downsampled) |" in out and all(c in out for c in CATEGORIES)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"



def test_no_two_planning_vertices_share_a_sim_vertex():
    """Jumpsuit 8 700 003 (a test state of seed 87): nearest-neighbour registration put two pairs of
    planning vertices on one sim vertex each (MuJoCo then merged them). Where points share a nearest
    vertex the closest keeps it and the other takes its nearest unused one; the rest keep theirs."""
    from scipy.spatial import cKDTree

    from medor_sim_bridge.garments import _distinct_nearest

    planning = downsample(make_garment("Jumpsuit", 8_700_003))
    assert len(np.unique(planning.registration)) == planning.num_vertices
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0.3, 0, 0]])
    points = np.array([[0.1, 0, 0], [0.05, 0, 0], [1.9, 0, 0]])  # the first two nearest to vertex 0
    np.testing.assert_array_equal(_distinct_nearest(cKDTree(vertices), points), [3, 0, 2])


@pytest.mark.parametrize("seed", [8_700_000, 8_700_003])
def test_registration_keeps_the_single_nearest_vertex_of_every_unshared_planning_vertex(seed):
    """Many planning vertices lie exactly as far from two sim vertices (between a garment's layers);
    the distinct registration must break those ties as the single-neighbour query always did, or
    the planning mesh of every garment changes (a query for 16 neighbours moved 58 of the 251
    vertices of Jumpsuit 8 700 000, up to 2 cm, away from the meshes the models were trained on)."""
    from scipy.spatial import cKDTree

    from medor_sim_bridge.garments import PLANNING_VOXEL_M, _cluster_rest_pose

    garment = make_garment("Jumpsuit", seed)
    centroids, _ = _cluster_rest_pose(garment, PLANNING_VOXEL_M)
    _, single = cKDTree(garment.rest_positions).query(centroids)
    unique, counts = np.unique(single, return_counts=True)
    unshared = ~np.isin(single, unique[counts > 1])
    assert unshared.sum() >= len(single) - 4
    np.testing.assert_array_equal(downsample(garment).registration[unshared], single[unshared])


def test_a_tie_between_two_layers_goes_where_the_single_nearest_query_sends_it():
    from scipy.spatial import cKDTree

    from medor_sim_bridge.garments import _distinct_nearest

    layers = np.array([[0.0, 0, -0.01], [0.0, 0, 0.01], [0.05, 0, -0.01], [0.05, 0, 0.01]])
    centroids = np.array([[0.0, 0, 0], [0.05, 0, 0]])  # each exactly between its two layers
    tree = cKDTree(layers)
    np.testing.assert_array_equal(_distinct_nearest(tree, centroids), tree.query(centroids)[1])
