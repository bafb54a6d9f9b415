"""Reconstruction geometry: WNF ground truth against analytic solid angles, surface samples and flow
targets, coarse-to-fine grid evaluation, marching cubes and opening removal (medor_perception)."""

from __future__ import annotations

import math

import igl
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from medor_perception.extract import (
    DEFAULT_GRADIENT_THRESHOLD,
    cell_centres,
    evaluate_grid,
    extract_mesh,
)
from medor_perception.ground_truth import (
    SurfaceSamples,
    flow_targets,
    sample_queries,
    sample_surface,
    winding_number,
)
from medor_sim_bridge.garments import make_garment

CENTRE = np.array([0.5, 0.5, 0.5])


# --- helpers ---------------------------------------------------------------------------------------

def _hemisphere(n_lat: int = 12, n_lon: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Unit upper hemisphere (z >= 0), rim exactly on z = 0, faces counter-clockwise seen from outside."""
    vertices = [np.array([0.0, 0.0, 1.0])]
    for k in range(1, n_lat + 1):
        theta = k * (math.pi / 2) / n_lat
        for j in range(n_lon):
            phi = 2 * math.pi * j / n_lon
            vertices.append(np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                                      math.cos(theta)]))
    ring = lambda k, j: 1 + (k - 1) * n_lon + j % n_lon  # noqa: E731
    faces = [(0, ring(1, j), ring(1, j + 1)) for j in range(n_lon)]
    for k in range(1, n_lat):
        for j in range(n_lon):
            faces += [(ring(k, j), ring(k + 1, j), ring(k + 1, j + 1)),
                      (ring(k, j), ring(k + 1, j + 1), ring(k, j + 1))]
    return np.array(vertices), np.array(faces, dtype=np.int64)


def _solid_angle_fraction(triangle: np.ndarray, point: np.ndarray) -> float:
    """Van Oosterom-Strackee: signed solid angle of a triangle seen from ``point``, over 4 pi."""
    a, b, c = triangle - point
    la, lb, lc = np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(c)
    numerator = np.dot(a, np.cross(b, c))
    denominator = la * lb * lc + np.dot(a, b) * lc + np.dot(a, c) * lb + np.dot(b, c) * la
    return 2.0 * math.atan2(numerator, denominator) / (4 * math.pi)


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) unnormalised right-hand normals and (K, 3) centroids."""
    t = vertices.astype(np.float64)[faces]
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), t.mean(axis=1)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    t = vertices.astype(np.float64)[faces] - vertices.mean(axis=0)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6)


def _shirt(resolution: float = 0.03):
    """A Shirt with its canonical mesh oriented outward.

    make_garment documents faces counter-clockwise seen from outside, but when this was written they
    were clockwise (front-layer normals towards -y at y > 0: signed volume < 0, WNF -0.9 inside).
    Flip them in that case, so that these tests check the WNF and the extraction, not the generator.
    """
    garment = make_garment("Shirt", seed=0, resolution=resolution)
    vertices = garment.canonical_coords.astype(np.float64)
    faces = garment.faces if _signed_volume(vertices, garment.faces) > 0 else garment.faces[:, ::-1].copy()
    return garment, vertices, faces


def _sigmoid_sphere(radius: float = 0.3, softness: float = 1 / 128):
    """Analytic WNF-like field of a sphere about CENTRE: sigmoid of minus the signed distance."""
    def field(points: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(points.astype(np.float64) - CENTRE, axis=1) - radius
        return 1.0 / (1.0 + np.exp(distance / softness))
    return field


def _mesh_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    return sample_surface(vertices, faces, np.random.default_rng(seed), count).points.astype(np.float64)


# --- winding number ground truth -------------------------------------------------------------------

def test_winding_number_of_closed_sphere_is_one_inside_zero_outside_and_minus_one_reversed():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert sphere.volume > 0  # outward, counter-clockwise seen from outside
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    inside = directions * rng.uniform(0.0, 0.8, size=(200, 1))
    outside = directions * rng.uniform(1.3, 4.0, size=(200, 1))
    for exact, tolerance in ((False, 1e-2), (True, 1e-5)):
        w_in = winding_number(sphere.vertices, sphere.faces, inside, exact=exact)
        w_out = winding_number(sphere.vertices, sphere.faces, outside, exact=exact)
        w_rev = winding_number(sphere.vertices, sphere.faces[:, ::-1], inside, exact=exact)
        assert w_in.dtype == np.float32 and w_in.shape == (200,)
        assert np.abs(w_in - 1).max() < tolerance
        assert np.abs(w_out).max() < tolerance
        assert np.abs(w_rev + 1).max() < tolerance


def test_winding_number_of_open_hemisphere_is_one_half_at_its_centre():
    vertices, faces = _hemisphere()
    normals, centroids = _face_normals(vertices, faces)
    assert (np.einsum("ij,ij->i", normals, centroids) > 0).all()  # outward
    assert winding_number(vertices, faces, np.zeros((1, 3)), exact=True)[0] == pytest.approx(0.5, abs=1e-5)
    assert winding_number(vertices, faces, np.zeros((1, 3)))[0] == pytest.approx(0.5, abs=1e-2)


def test_winding_number_of_single_triangle_is_its_solid_angle_fraction():
    triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.9, 0.0]])
    faces = np.array([[0, 1, 2]])  # normal +z: a point below is behind it (inside, positive)
    points = np.array([[0.3, 0.3, -0.5], [0.3, 0.3, 0.5], [2.0, -1.0, -0.3], [0.4, 0.2, -0.01]])
    expected = np.array([_solid_angle_fraction(triangle, p) for p in points])
    assert expected[0] > 0 > expected[1]
    assert winding_number(triangle, faces, points, exact=True) == pytest.approx(expected, abs=1e-6)
    assert winding_number(triangle, faces, points) == pytest.approx(expected, abs=1e-3)


def test_winding_number_of_shirt_is_high_inside_the_tube_and_low_outside():
    garment, vertices, faces = _shirt()
    front = np.flatnonzero(garment.layer == 1)
    back = np.flatnonzero(garment.layer == -1)
    distance, match = cKDTree(garment.pattern_uv[back]).query(garment.pattern_uv[front])
    assert distance.max() < 1e-6  # every free front vertex has its back copy
    openings = np.concatenate([opening.vertices for opening in garment.openings])
    from_openings = cKDTree(garment.pattern_uv[openings]).query(garment.pattern_uv[front])[0]
    deep = from_openings > 0.06  # metres of pattern from any opening
    assert deep.sum() >= 3
    between_layers = 0.5 * (vertices[front[deep]] + vertices[back[match[deep]]])
    assert winding_number(vertices, faces, between_layers).min() > 0.8
    far = np.array([[a, b, c] for a in (0.02, 0.98) for b in (0.02, 0.98) for c in (0.02, 0.98)]
                   + [[0.5, 0.5, 0.98], [0.5, 0.05, 0.3], [0.02, 0.5, 0.3]])
    assert np.abs(winding_number(vertices, faces, far)).max() < 0.1


def test_winding_number_validates_its_arguments():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(ValueError, match="vertices"):
        winding_number(sphere.vertices[:, :2], sphere.faces, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="faces"):
        winding_number(sphere.vertices, sphere.faces + len(sphere.vertices), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="faces"):
        winding_number(sphere.vertices, sphere.faces.astype(np.float64), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="queries"):
        winding_number(sphere.vertices, sphere.faces, np.full((2, 3), np.nan))
    assert winding_number(sphere.vertices, sphere.faces, np.zeros((0, 3))).shape == (0,)


# --- surface samples, queries, flow targets ----------------------------------------------------------

def test_sample_surface_lies_on_the_mesh_and_follows_face_areas():
    # four right triangles of areas 1 : 2 : 3 : 4 (legs sqrt(2 k)), tilted differently
    vertices, faces = [], []
    for k in range(1, 5):
        leg = math.sqrt(2 * k)
        vertices += [[10.0 * k, 0, 0], [10.0 * k + leg, 0, 0], [10.0 * k, leg * math.cos(k), leg * math.sin(k)]]
        faces.append([3 * k - 3, 3 * k - 2, 3 * k - 1])
    vertices, faces = np.array(vertices), np.array(faces)
    samples = sample_surface(vertices, faces, np.random.default_rng(1), 20000)
    assert samples.points.shape == (20000, 3) and samples.points.dtype == np.float32
    assert samples.face_index.dtype == np.int64 and samples.barycentric.dtype == np.float32
    assert (samples.barycentric >= 0).all() and np.allclose(samples.barycentric.sum(axis=1), 1, atol=1e-6)
    rebuilt = np.einsum("nk,nkd->nd", samples.barycentric.astype(np.float64), vertices[faces[samples.face_index]])
    assert np.abs(rebuilt - samples.points).max() < 1e-5
    normals, _ = _face_normals(vertices, faces)
    offset = np.einsum("nd,nd->n", samples.points - vertices[faces[samples.face_index, 0]], normals[samples.face_index])
    assert np.abs(offset).max() < 1e-4  # on the face's plane
    counts = np.bincount(samples.face_index, minlength=4)
    expected = 20000 * np.arange(1, 5) / 10
    assert ((counts - expected) ** 2 / expected).sum() < 16.3  # chi-square, 3 dof, p = 0.001
    # uniform within a face: the mean of a face's samples is its centroid
    first = samples.points[samples.face_index == 0]
    assert np.abs(first.mean(axis=0) - vertices[faces[0]].mean(axis=0)).max() < 0.02


def test_flow_targets_of_identity_and_translation():
    _, vertices, faces = _shirt()
    samples = sample_surface(vertices, faces, np.random.default_rng(2), 500)
    assert np.abs(flow_targets(vertices, faces, samples) - samples.points).max() < 1e-6
    shift = np.array([0.3, -1.2, 0.05])
    moved = flow_targets(vertices + shift, faces, samples)
    assert moved.dtype == np.float32 and moved.shape == (500, 3)
    assert np.abs(moved - (samples.points + shift)).max() < 1e-5
    with pytest.raises(ValueError, match="face_index"):
        flow_targets(vertices, faces[:10], samples)
    with pytest.raises(ValueError, match="observed_vertices"):
        flow_targets(vertices[:, :2], faces, samples)
    with pytest.raises(ValueError, match="samples"):
        flow_targets(vertices, faces, SurfaceSamples(samples.points, samples.face_index[:3], samples.barycentric))


def test_sample_queries_mix_uniform_and_near_surface_points_in_the_box():
    _, vertices, faces = _shirt()
    queries = sample_queries(vertices, faces, np.random.default_rng(3), 3000, 2000, sigma=0.01)
    assert queries.shape == (5000, 3) and queries.dtype == np.float32
    assert queries.min() >= 0 and queries.max() <= 1
    uniform, near = queries[:3000], queries[3000:]
    assert np.abs(uniform.mean(axis=0) - 0.5).max() < 0.03
    surface = _mesh_samples(vertices, faces, 20000)
    distance = cKDTree(surface).query(near)[0]
    assert np.median(distance) < 0.03 and np.median(cKDTree(surface).query(uniform)[0]) > 0.05
    on_surface = sample_queries(vertices, faces, np.random.default_rng(3), 0, 100, sigma=0.0)
    assert np.sqrt(igl.point_mesh_squared_distance(on_surface.astype(np.float64), vertices, faces)[0]).max() < 1e-6
    with pytest.raises(ValueError, match="sigma"):
        sample_queries(vertices, faces, np.random.default_rng(3), 1, 1, sigma=-1.0)
    with pytest.raises(ValueError, match="rng"):
        sample_queries(vertices, faces, 3, 1, 1, sigma=0.01)
    with pytest.raises(ValueError, match="uniform_count"):
        sample_queries(vertices, faces, np.random.default_rng(3), -1, 1, sigma=0.01)


# --- grid evaluation and extraction ------------------------------------------------------------------

def test_evaluate_grid_refines_near_the_surface_only_and_matches_full_evaluation():
    field = _sigmoid_sphere()
    calls = []

    def counted(points):
        assert points.ndim == 2 and points.shape[1] == 3 and points.dtype == np.float32
        calls.append(len(points))
        return field(points)

    full = evaluate_grid(field, resolution=64, coarse=64)
    assert full.evaluated == 64 ** 3 and full.values.shape == (64, 64, 64) and full.values.dtype == np.float32
    c = cell_centres(64)
    assert full.values[10, 32, 40] == pytest.approx(field(np.array([[c[10], c[32], c[40]]]))[0], abs=1e-6)
    fast = evaluate_grid(counted, resolution=64, coarse=16, band=0.1, batch=10000)
    assert max(calls) <= 10000 and sum(calls) == fast.evaluated
    fraction = fast.evaluated / 64 ** 3
    print(f"evaluate_grid sphere 64/16: evaluated fraction {fraction:.3f}")
    assert fraction < 0.4
    near = np.abs(full.values - 0.5) <= 0.1
    assert np.abs(fast.values - full.values)[near].max() < 1e-6
    assert np.abs(fast.values - full.values).max() < 0.05  # interpolated far from the surface
    with pytest.raises(ValueError, match="coarse"):
        evaluate_grid(field, resolution=64, coarse=24)
    with pytest.raises(ValueError, match="field"):
        evaluate_grid(lambda p: np.zeros(len(p) + 1), resolution=8, coarse=4)


def test_extract_mesh_recovers_a_sphere_with_outward_faces():
    grid = evaluate_grid(_sigmoid_sphere(), resolution=64, coarse=16)
    mesh = extract_mesh(grid.values)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int64
    assert len(mesh.faces) == len(extract_mesh(grid.values, gradient_threshold=0).faces)  # nothing removed
    assert np.bincount(mesh.faces.ravel(), minlength=len(mesh.vertices)).min() > 0
    # symmetric chamfer distance to the analytic sphere, unit-box coordinates
    on_mesh = _mesh_samples(mesh.vertices, mesh.faces, 20000)
    to_sphere = np.abs(np.linalg.norm(on_mesh - CENTRE, axis=1) - 0.3)
    rng = np.random.default_rng(4)
    directions = rng.normal(size=(20000, 3))
    on_sphere = CENTRE + 0.3 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    to_mesh = cKDTree(on_mesh).query(on_sphere)[0]
    chamfer = to_sphere.mean() + to_mesh.mean()
    assert chamfer < 2 / 128 and to_sphere.max() < 1 / 64
    normals, centroids = _face_normals(mesh.vertices, mesh.faces)
    assert (np.einsum("ij,ij->i", normals, centroids - CENTRE) > 0).all()  # outward
    assert _signed_volume(mesh.vertices, mesh.faces) == pytest.approx(4 / 3 * math.pi * 0.3 ** 3, rel=0.02)


def test_extract_mesh_removes_the_openings_of_an_open_cylinder():
    cylinder = trimesh.creation.cylinder(radius=0.25, height=0.6, sections=64)
    wall = np.abs(cylinder.face_normals[:, 2]) < 0.5
    vertices, faces = cylinder.vertices + CENTRE, cylinder.faces[wall]  # open tube, z in [0.2, 0.8]
    grid = evaluate_grid(lambda p: winding_number(vertices, faces, p), resolution=64, coarse=16)
    caps = np.array([[0.5, 0.5, 0.2], [0.5, 0.5, 0.8]])
    unfiltered = extract_mesh(grid.values, gradient_threshold=0)
    assert cKDTree(unfiltered.vertices).query(caps)[0].max() < 0.05  # the 0.5 surface closes the openings
    mesh = extract_mesh(grid.values)
    assert cKDTree(mesh.vertices).query(caps)[0].min() > 0.15
    radial = np.linalg.norm(mesh.vertices[:, :2] - 0.5, axis=1)
    assert radial.min() > 0.2  # only the wall is left, and a lip curling inward within 1.5 voxels of the rims
    assert np.abs(radial - 0.25)[np.abs(mesh.vertices[:, 2] - 0.5) < 0.3 - 1.5 / 64].max() < 1 / 64
    wall_points = _mesh_samples(vertices, faces, 5000)
    middle = np.abs(wall_points[:, 2] - 0.5) < 0.25
    assert cKDTree(mesh.vertices).query(wall_points[middle])[0].max() < 1.5 / 64  # the wall is complete
    normals, centroids = _face_normals(mesh.vertices, mesh.faces)
    outward = np.einsum("ij,ij->i", normals[:, :2], centroids[:, :2] - 0.5)
    assert (outward[np.abs(centroids[:, 2] - 0.5) < 0.3 - 1.5 / 64] > 0).all()


def test_extract_mesh_of_shirt_wnf_keeps_the_walls_and_drops_the_openings():
    garment, vertices, faces = _shirt()
    grid = evaluate_grid(lambda p: winding_number(vertices, faces, p), resolution=128, coarse=32)
    print(f"evaluate_grid Shirt 128/32: evaluated fraction {grid.evaluated / 128 ** 3:.3f}")
    assert grid.evaluated < 0.25 * 128 ** 3
    mesh = extract_mesh(grid.values)
    surface = _mesh_samples(vertices, faces, 20000)
    _, centroids = _face_normals(mesh.vertices, mesh.faces)
    from_garment = cKDTree(surface).query(centroids)[0] * 128  # voxels
    assert np.percentile(from_garment, 99) < 2.0  # the faces across openings are gone
    openings = np.concatenate([opening.vertices for opening in garment.openings])
    from_openings = cKDTree(vertices[openings]).query(surface)[0]
    walls = surface[from_openings > 0.05]
    assert cKDTree(mesh.vertices).query(walls)[0].max() < 2 / 128  # the walls are complete
    unfiltered = extract_mesh(grid.values, gradient_threshold=0)
    _, all_centroids = _face_normals(unfiltered.vertices, unfiltered.faces)
    assert (cKDTree(surface).query(all_centroids)[0] * 128 > 3).sum() > 100  # there were opening faces
    assert 0 < DEFAULT_GRADIENT_THRESHOLD < 0.2


def test_extract_mesh_raises_without_a_surface():
    with pytest.raises(ValueError, match="no surface"):
        extract_mesh(np.zeros((16, 16, 16), np.float32))
    with pytest.raises(ValueError, match="no surface"):
        extract_mesh(np.ones((16, 16, 16), np.float32))
    empty = evaluate_grid(lambda p: np.full(len(p), 0.2), resolution=32, coarse=8)
    assert empty.evaluated == 8 ** 3  # nothing near the iso level: no refinement
    with pytest.raises(ValueError, match="no surface"):
        extract_mesh(empty.values)
    with pytest.raises(ValueError, match="grid"):
        extract_mesh(np.zeros((16, 16)))
    with pytest.raises(ValueError, match="grid"):
        extract_mesh(np.full((8, 8, 8), np.nan))
