"""Rendering: depth, mask and canonical coordinates agree with the mesh and the camera model."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from medor_core.camera import PinholeCamera
from medor_core.raycast import render, visible_vertices
from medor_sim_bridge.garments import make_garment


def lying(positions: np.ndarray, height: float = 0.03) -> np.ndarray:
    """The canonical pose rotated so that its front faces the camera, lifted above the table."""
    return np.column_stack([-positions[:, 0], positions[:, 2] - positions[:, 2].mean(), positions[:, 1] + height])


@pytest.fixture(scope="module")
def scene():
    garment = make_garment("Dress", 1, 0.02)
    positions = lying(garment.rest_positions.astype(np.float64), 0.06)
    camera = PinholeCamera.top_down(160, 120, fov_deg=50.0)
    return garment, positions, camera, render(camera, positions, garment.faces, garment.canonical_coords)


def test_back_projected_depth_lies_on_the_mesh_surface_within_a_millimetre(scene):
    garment, positions, camera, frame = scene
    depth = np.where(frame.mask, frame.depth, np.nan)
    points, _ = camera.back_project(depth)
    assert len(points) > 500
    mesh_scene = o3d.t.geometry.RaycastingScene()
    mesh_scene.add_triangles(o3d.core.Tensor(positions.astype(np.float32)),
                             o3d.core.Tensor(garment.faces.astype(np.uint32)))
    distance = mesh_scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert distance.max() < 0.001


def test_table_pixels_are_at_the_camera_height(scene):
    _, _, camera, frame = scene
    table = ~frame.mask
    assert table.any() and np.allclose(frame.depth[table], 0.65, atol=1e-5)
    assert np.isnan(frame.canonical[table]).all() and (frame.triangle[table] == -1).all()


def test_mask_matches_the_projected_garment(scene):
    garment, positions, camera, frame = scene
    pixels, _ = camera.project(positions)
    columns, rows = np.round(pixels).astype(int).T
    assert frame.mask[rows, columns].mean() > 0.9  # vertices project onto cloth pixels (edges may miss)
    assert frame.mask.sum() > 0.05 * frame.mask.size


def test_canonical_image_interpolates_the_hit_triangle(scene):
    garment, positions, camera, frame = scene
    canonical = frame.canonical[frame.mask]
    assert np.isfinite(canonical).all() and canonical.min() >= 0 and canonical.max() <= 1
    corners = garment.canonical_coords[garment.faces[frame.triangle[frame.mask]]]
    assert (canonical >= corners.min(axis=1) - 1e-5).all() and (canonical <= corners.max(axis=1) + 1e-5).all()


def test_the_front_layer_is_visible_and_the_back_layer_hidden(scene):
    garment, positions, camera, _ = scene
    visible = visible_vertices(camera, positions, garment.faces)
    assert visible[garment.layer == 1].mean() > 0.9
    assert visible[garment.layer == -1].mean() < 0.1
