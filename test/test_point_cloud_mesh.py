"""The VCD-style baseline's mesh of the visible cloth: on the visible surface, its area, vertex
spacing and edge lengths, concavities left open, other cameras, frames without cloth, speed, and a
valid input of the dynamics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose
from medor_core.metrics import projected_area
from medor_core.raycast import render
from medor_core.topology import edge_lengths, unique_edges
from medor_core.types import CameraIntrinsics, DepthFrame
from medor_perception.point_cloud_mesh import MAX_EDGE_DIAGONALS, MIN_SPACING, VOXEL_M, point_cloud_mesh
from medor_perception.preprocess import PerceptionInputError
from medor_sim_bridge.garments import make_garment

torch.set_num_threads(1)

CAMERA = PinholeCamera.top_down()  # the paper's 200 x 200 camera, 0.65 m above the table
MAX_EDGE = MAX_EDGE_DIAGONALS * np.sqrt(3.0) * VOXEL_M


def look_at(eye, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) world_from_optical pose of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    pose[:3, 3] = eye
    return pose


def flat(category: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A garment laid flat: its lying pose pressed to about 1 cm (the canonical pose is worn-puffy)."""
    garment = make_garment(category, seed)
    positions = lying_pose(garment.rest_positions, height=0.004)
    positions[:, 2] = 0.004 + 0.1 * (positions[:, 2] - 0.004)
    return positions, garment.faces


@pytest.fixture(scope="module")
def crumpled() -> tuple[np.ndarray, np.ndarray]:
    """A Shirt dropped from a random orientation onto the table (as an episode's random reset)."""
    from medor_sim_bridge.episodes import EpisodeParams, random_initial_state
    from medor_sim_bridge.world import PrimitiveParams, WorldConfig, make_world

    garment = make_garment("Shirt", 1, 0.03)
    world = make_world(WorldConfig())
    try:
        positions = random_initial_state(world, garment, CAMERA, np.random.default_rng(2),
                                         EpisodeParams(drop_settle_s=1.0, flat_probability=0.0, num_random_actions=0),
                                         PrimitiveParams(move_steps=10, settle_steps=5))
    finally:
        world.close()
    assert positions[:, 2].max() > 0.05, "the drop left the shirt crumpled, not flat"
    return positions, garment.faces


def observe(positions, faces, camera=CAMERA, **options):
    rendered = render(camera, positions, faces)
    frame = DepthFrame(rendered.depth, camera.intrinsics, stamp_ns=123)
    return rendered, point_cloud_mesh(frame, camera, **options)


def visible_area(rendered, camera=CAMERA) -> float:
    """Table-plane (x, y) area of the visible cloth from the render, m^2: each cloth pixel with its
    footprint at its own depth, (d / fx) (d / fy) for a camera looking straight down. (Footprints
    at the table's depth, ``metrics.depth_coverage``, overstate raised cloth by perspective.)"""
    depth = rendered.depth[rendered.mask].astype(np.float64)
    return float(((depth / camera.intrinsics.fx) * (depth / camera.intrinsics.fy)).sum())


def distance_to_visible_surface(points, positions, faces, rendered) -> np.ndarray:
    """(M,) distance of ``points`` to the ground-truth triangles that the render hit, metres."""
    import open3d as o3d

    seen = np.unique(rendered.triangle[rendered.triangle >= 0])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(positions, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)[seen]))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def check_mesh(mesh, positions, faces, rendered, camera=CAMERA, area_tolerance=0.15):
    """The properties every mesh of the visible cloth has; returns its area ratio to the truth's."""
    assert mesh.source == "perception" and mesh.stamp_ns == 123 and mesh.canonical_coords is None
    assert mesh.visibility.all() and np.array_equal(mesh.rest_positions, mesh.positions)
    assert np.array_equal(np.unique(mesh.faces), np.arange(mesh.num_vertices)), "unreferenced vertices"
    gap = distance_to_visible_surface(mesh.positions, positions, faces, rendered)
    assert np.median(gap) < 0.001 and gap.max() < 0.01, f"off the visible surface: {np.sort(gap)[-3:]}"
    edges = edge_lengths(mesh.positions, unique_edges(mesh.faces))
    assert edges.max() <= MAX_EDGE + 1e-6 and edges.min() >= MIN_SPACING * VOXEL_M - 1e-6
    assert 0.8 * VOXEL_M < np.median(edges) < 1.3 * VOXEL_M, f"median edge {np.median(edges)}"
    ratio = projected_area(mesh.positions, mesh.faces) / visible_area(rendered, camera)
    assert abs(ratio - 1.0) < area_tolerance, f"projected area {ratio:.3f} x the visible cloth's"
    return ratio


@pytest.mark.parametrize("category", ["Shirt", "Trousers"])
def test_a_flat_garment_gives_a_mesh_of_its_visible_surface(category):
    positions, faces = flat(category)
    rendered, mesh = observe(positions, faces, category=category)
    assert mesh.category == category
    ratio = check_mesh(mesh, positions, faces, rendered, area_tolerance=0.08)
    # concavities (between legs, under sleeves) stay open: the mesh covers hardly any table pixel
    covered = render(CAMERA, mesh.positions, mesh.faces).mask
    assert (covered & ~rendered.mask).sum() < 0.02 * rendered.mask.sum()
    corners = mesh.positions[mesh.faces].astype(np.float64)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert (normals[:, 2] > 0).all(), "faces are counter-clockwise seen from the camera above"
    # the voxel means alone (VCD's vertices) stop a quarter voxel inside the outline
    _, means_only = observe(positions, faces, outline=False)
    assert projected_area(means_only.positions, means_only.faces) < 0.95 * projected_area(mesh.positions, mesh.faces)
    print(f"{category}: {mesh.num_vertices} vertices, {mesh.num_faces} faces, area ratio {ratio:.3f}")


def test_dropped_depth_returns_leave_no_holes():
    positions, faces = flat("Shirt")
    rendered, clean = observe(positions, faces)
    depth = rendered.depth.copy()
    speckle = np.random.default_rng(0).random(depth.shape) < 0.03  # 3% of the pixels without a return
    depth[speckle] = np.nan
    mesh = point_cloud_mesh(DepthFrame(depth, CAMERA.intrinsics), CAMERA)
    assert projected_area(mesh.positions, mesh.faces) == pytest.approx(
        projected_area(clean.positions, clean.faces), rel=0.05)
    assert mesh.num_vertices == pytest.approx(clean.num_vertices, rel=0.15)


def test_a_crumpled_garment_gives_a_mesh_of_its_visible_surface(crumpled):
    positions, faces = crumpled
    rendered, mesh = observe(positions, faces)
    check_mesh(mesh, positions, faces, rendered)


def test_another_camera_size_intrinsics_and_pose_sees_the_same_cloth():
    positions, faces = flat("Shirt")
    _, top = observe(positions, faces)
    camera = PinholeCamera(CameraIntrinsics(320, 240, fx=300.0, fy=285.0, cx=166.0, cy=114.0),
                           look_at([0.0, -0.3, 0.6]))  # tilted 27 degrees
    rendered, mesh = observe(positions, faces, camera)
    gap = distance_to_visible_surface(mesh.positions, positions, faces, rendered)
    assert np.median(gap) < 0.001 and gap.max() < 0.01
    edges = edge_lengths(mesh.positions, unique_edges(mesh.faces))
    assert edges.max() <= MAX_EDGE + 1e-6
    area = projected_area(mesh.positions, mesh.faces)
    assert area == pytest.approx(projected_area(top.positions, top.faces), rel=0.08)
    assert mesh.num_vertices == pytest.approx(top.num_vertices, rel=0.2)


def test_a_coarser_voxel_gives_fewer_vertices_further_apart():
    positions, faces = flat("Trousers")
    _, fine = observe(positions, faces)
    _, coarse = observe(positions, faces, voxel=0.04)
    assert coarse.num_vertices < 0.6 * fine.num_vertices
    edges = edge_lengths(coarse.positions, unique_edges(coarse.faces))
    assert 0.8 * 0.04 < np.median(edges) < 1.3 * 0.04


def test_a_frame_without_cloth_is_refused():
    table = DepthFrame(np.full((200, 200), 0.65, np.float32), CAMERA.intrinsics)
    with pytest.raises(PerceptionInputError, match="no cloth"):
        point_cloud_mesh(table, CAMERA)


def test_the_mesh_is_a_valid_input_of_the_dynamics(crumpled):
    from medor_dynamics.rollout import RolloutConfig, rollout
    from medor_dynamics.xpbd import XpbdModel

    _, mesh = observe(*crumpled)
    picks = mesh.positions[[0, mesh.num_vertices // 2]]
    places = picks + np.array([0.05, 0.03, 0.04], np.float32)
    final = rollout(XpbdModel(), mesh, picks, places, config=RolloutConfig(pull_steps=5, settle_steps=3))
    assert final.shape == (2, mesh.num_vertices, 3) and np.isfinite(final).all()
    moved = np.linalg.norm(final - mesh.positions, axis=-1)
    assert moved.max() > 0.02 and final[..., 2].min() > -0.001
