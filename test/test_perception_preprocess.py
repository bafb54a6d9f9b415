"""Depth frame -> network input: cloth segmentation against rendered garments, crop and resampling,
RANSAC table refinement, other cameras, millimetre depth, and the reasons bad frames are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from medor_core.camera import PinholeCamera, top_down_pose
from medor_core.canonical import lying_pose
from medor_core.raycast import render
from medor_core.types import CameraIntrinsics, DepthFrame
from medor_perception.preprocess import (
    HEIGHT_SCALE_M,
    PerceptionInputError,
    make_network_input,
    segment_cloth,
)
from medor_sim_bridge.garments import make_garment

SIZE = 64


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def look_at(eye, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) world_from_optical pose of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    pose[:3, 3] = eye
    return pose


@pytest.fixture(scope="module")
def garment():
    return make_garment("Shirt", 0)


def crumpled(garment, seed: int = 3) -> np.ndarray:
    """The rest pose under a random rotation, its lowest point 5 mm above the table (self-occluding)."""
    rotated = Rotation.random(random_state=seed).apply(garment.rest_positions.astype(np.float64))
    rotated[:, :2] -= rotated[:, :2].mean(axis=0)
    rotated[:, 2] += 0.005 - rotated[:, 2].min()
    return rotated


@pytest.fixture(scope="module", params=["flat", "crumpled"])
def scene(request, garment):
    positions = lying_pose(garment.rest_positions) if request.param == "flat" else crumpled(garment)
    camera = PinholeCamera.top_down()
    rendered = render(camera, positions, garment.faces, garment.canonical_coords)
    return camera, rendered, DepthFrame(rendered.depth, camera.intrinsics)


def test_mask_matches_the_rendered_cloth(scene):
    camera, rendered, frame = scene
    seg = segment_cloth(frame, camera)
    assert iou(seg.mask, rendered.mask) > 0.95
    assert seg.heights.dtype == np.float32 and np.array_equal(seg.table, [0, 0, 1, 0])
    points, pixels = camera.back_project(rendered.depth)
    assert np.allclose(seg.heights[pixels[:, 0], pixels[:, 1]], points[:, 2], atol=1e-5)


def test_crop_contains_every_cloth_pixel_and_scales_the_mask(scene):
    camera, rendered, frame = scene
    net = make_network_input(frame, camera, SIZE)
    seg = segment_cloth(frame, camera)
    row0, col0, side = net.crop
    rows, cols = np.nonzero(seg.mask)
    assert row0 <= rows.min() and rows.max() < row0 + side and col0 <= cols.min() and cols.max() < col0 + side
    assert side >= 1.3 * max(np.ptp(rows), np.ptp(cols))  # 15% margin on each side
    assert net.image.shape == (2, SIZE, SIZE) and net.image.dtype == np.float32
    assert np.array_equal(net.image[1], net.mask.astype(np.float32))
    assert net.mask.sum() == pytest.approx(seg.mask.sum() * (SIZE / side) ** 2, rel=0.05)
    assert len(net.points) == seg.mask.sum() and net.points.dtype == np.float32
    assert np.array_equal(net.point_pixels, np.argwhere(seg.mask))
    assert np.abs(net.observed).max() <= 1.0 and (net.observed[~net.mask] == 0).all()
    assert (net.image[0][~net.mask] == 0).all() and (net.image[0][net.mask] > 0.004 / HEIGHT_SCALE_M - 1e-6).all()


def test_observed_denormalised_is_the_back_projected_points(scene):
    camera, rendered, frame = scene
    side = make_network_input(frame, camera, SIZE).crop[2]
    exact = make_network_input(frame, camera, side)  # no resampling: pixel for pixel
    row0, col0, _ = exact.crop
    world = exact.observed * exact.half_extent + exact.center
    lookup = {tuple(p): i for i, p in enumerate(exact.point_pixels)}
    rows, cols = np.nonzero(exact.mask)
    index = [lookup[(r + row0, c + col0)] for r, c in zip(rows, cols)]
    assert np.allclose(world[rows, cols], exact.points[index], atol=1e-5)
    assert np.allclose(exact.image[0][rows, cols] * HEIGHT_SCALE_M, exact.points[index, 2], atol=1e-5)

    net = make_network_input(frame, camera, SIZE)  # resampled: averages of neighbouring cloth points
    footprint = 0.65 / camera.intrinsics.fx * net.crop[2] / SIZE
    world = (net.observed * net.half_extent + net.center)[net.mask]
    distance, _ = cKDTree(net.points).query(world)
    assert np.median(distance) < footprint and distance.max() < 3 * footprint + 0.01
    assert net.half_extent == pytest.approx(net.crop[2] / 2 * 0.65 / camera.intrinsics.fx, rel=1e-6)
    assert net.center[2] == 0.0


def test_canonical_target_is_resampled_with_the_mask(scene):
    camera, rendered, frame = scene
    net = make_network_input(frame, camera, SIZE, canonical_image=rendered.canonical)
    assert net.canonical.shape == (SIZE, SIZE, 3) and net.canonical.dtype == np.float32
    assert np.array_equal(np.isfinite(net.canonical).all(axis=-1), net.mask)
    row0, col0, side = net.crop
    source = np.floor((np.arange(SIZE) + 0.5) * side / SIZE).astype(int)  # the pixel under each centre
    rows, cols = np.nonzero(net.mask)
    assert np.array_equal(net.canonical[rows, cols], rendered.canonical[row0 + source[rows], col0 + source[cols]])


def test_ransac_finds_an_offset_tilted_table(garment):
    """Rendered with the table at z = 0, then read with a camera pose 1 cm lower and tilted 2 deg:
    in that world the table is the plane through (0, 0, 0.01) with a 2 deg tilted normal."""
    truth = PinholeCamera.top_down()
    positions = lying_pose(garment.rest_positions)
    rendered = render(truth, positions, garment.faces)
    shift = np.eye(4)
    shift[:3, :3] = Rotation.from_euler("x", 2.0, degrees=True).as_matrix()
    shift[2, 3] = 0.01
    believed = PinholeCamera(truth.intrinsics, shift @ top_down_pose())
    frame = DepthFrame(rendered.depth, truth.intrinsics)

    seg = segment_cloth(frame, believed, ransac=True)
    normal = shift[:3, :3] @ [0.0, 0.0, 1.0]
    assert math.degrees(math.acos(min(1.0, seg.table[:3] @ normal))) < 0.2
    assert seg.table[:3] @ shift[:3, 3] + seg.table[3] == pytest.approx(0.0, abs=0.002)
    assert iou(seg.mask, rendered.mask) > 0.95
    true_points, pixels = truth.back_project(rendered.depth)  # in the world the frame was rendered in
    assert np.abs(seg.heights[pixels[:, 0], pixels[:, 1]] - true_points[:, 2]).max() < 0.002
    assert iou(segment_cloth(frame, believed).mask, rendered.mask) < 0.9  # the nominal table is wrong here
    net = make_network_input(frame, believed, SIZE, ransac=True)
    assert np.array_equal(net.table, seg.table) and net.center @ seg.table[:3] + seg.table[3] == pytest.approx(0)


@pytest.mark.parametrize("pose", ["top_down", "oblique"])
def test_other_image_sizes_intrinsics_and_poses(garment, pose):
    intrinsics = CameraIntrinsics(width=640, height=480, fx=560.0, fy=540.0, cx=331.5, cy=236.0)
    world_from_camera = top_down_pose() if pose == "top_down" else look_at((0.05, -0.35, 0.55))
    camera = PinholeCamera(intrinsics, world_from_camera)
    rendered = render(camera, lying_pose(garment.rest_positions, yaw=0.4), garment.faces, garment.canonical_coords)
    frame = DepthFrame(rendered.depth, intrinsics)
    seg = segment_cloth(frame, camera)
    assert seg.mask.shape == (480, 640) and iou(seg.mask, rendered.mask) > 0.95
    net = make_network_input(frame, camera, SIZE, canonical_image=rendered.canonical)
    assert net.image.shape == (2, SIZE, SIZE) and net.mask.sum() > 0.1 * SIZE * SIZE
    assert np.array_equal(np.isfinite(net.canonical).all(axis=-1), net.mask)
    world = (net.observed * net.half_extent + net.center)[net.mask]
    distance, _ = cKDTree(net.points).query(world)
    assert np.median(distance) < 0.005 and abs(net.center[2]) < 1e-9


def test_millimetre_depth_works(scene):
    camera, rendered, _ = scene
    millimetres = np.rint(rendered.depth * 1000.0).astype(np.uint16)  # what a 16UC1 image carries
    millimetres[::37, ::41] = 0  # dropouts: no return
    depth = np.where(millimetres > 0, millimetres / 1000.0, np.nan).astype(np.float32)
    frame = DepthFrame(depth, camera.intrinsics)
    seg = segment_cloth(frame, camera)
    assert iou(seg.mask, rendered.mask & (millimetres > 0)) > 0.95
    exact = segment_cloth(DepthFrame(rendered.depth, camera.intrinsics), camera)
    both = seg.mask & exact.mask
    assert np.abs(seg.heights[both] - exact.heights[both]).max() < 0.001
    filled = segment_cloth(frame, camera, max_hole_pixels=4)  # the one-pixel dropouts filled again
    assert iou(filled.mask, rendered.mask) > iou(seg.mask, rendered.mask)
    assert np.isfinite(filled.heights[filled.mask]).all()
    net = make_network_input(frame, camera, SIZE, max_hole_pixels=4)
    assert len(net.points) == (filled.mask & (millimetres > 0)).sum()  # no invented points


def table_depth(camera: PinholeCamera) -> np.ndarray:
    return render(camera, np.array([[9.0, 9.0, 0.0], [9.1, 9.0, 0.0], [9.0, 9.1, 0.0]]), np.array([[0, 1, 2]])).depth


def test_bad_frames_are_refused_with_their_reason():
    camera = PinholeCamera.top_down()
    table = table_depth(camera)
    with pytest.raises(PerceptionInputError, match="shape"):
        segment_cloth(DepthFrame(table[:100, :100], CameraIntrinsics.from_fov(100, 100, 45.0)), camera)
    with pytest.raises(PerceptionInputError, match="shape"):
        make_network_input(table[:, :150], camera, SIZE)
    with pytest.raises(PerceptionInputError, match="intrinsics"):
        segment_cloth(DepthFrame(table, CameraIntrinsics.from_fov(200, 200, 50.0)), camera)
    with pytest.raises(PerceptionInputError, match="NaN"):
        segment_cloth(DepthFrame(np.full_like(table, np.nan), camera.intrinsics), camera)
    with pytest.raises(PerceptionInputError, match="no pixel lies more than 0.002 m above the table"):
        segment_cloth(DepthFrame(table, camera.intrinsics), camera)
    specks = table.copy()
    for row, col in ((20, 30), (100, 100), (150, 60)):
        specks[row:row + 3, col:col + 3] = 0.6
    with pytest.raises(PerceptionInputError, match="only specks"):
        make_network_input(DepthFrame(specks, camera.intrinsics), camera, SIZE)
    looking_up = np.eye(4)
    looking_up[2, 3] = 0.65
    with pytest.raises(PerceptionInputError, match="table not in view"):
        segment_cloth(table, PinholeCamera(camera.intrinsics, looking_up))
    with pytest.raises(PerceptionInputError, match="table not in view"):
        segment_cloth(table, PinholeCamera(camera.intrinsics, top_down_pose(-0.1)))
    with pytest.raises(PerceptionInputError, match="below the table"):
        segment_cloth(table, PinholeCamera(camera.intrinsics, top_down_pose(0.5)))
    with pytest.raises(PerceptionInputError, match="table not found"):
        segment_cloth(table, PinholeCamera(camera.intrinsics, top_down_pose(0.8)), ransac=True)
    assert issubclass(PerceptionInputError, ValueError)


def test_specks_beside_the_cloth_are_dropped(scene):
    camera, rendered, _ = scene
    depth = rendered.depth.copy()
    free = np.array([[3, 3], [3, 195], [196, 100]])
    assert not rendered.mask[:8, :8].any() and not rendered.mask[:8, -8:].any() and not rendered.mask[-8:].any()
    for row, col in free:
        depth[row - 1:row + 2, col - 1:col + 2] = 0.6  # 9-pixel specks 5 cm up
    seg = segment_cloth(DepthFrame(depth, camera.intrinsics), camera)
    assert iou(seg.mask, rendered.mask) > 0.95 and not seg.mask[free[:, 0], free[:, 1]].any()


def test_uint16_millimetre_arrays_are_read_as_16uc1(scene):
    camera, rendered, _ = scene
    millimetres = np.rint(rendered.depth * 1000.0).astype(np.uint16)
    from_array = segment_cloth(millimetres, camera)
    from_frame = segment_cloth(DepthFrame(millimetres / np.float32(1000.0), camera.intrinsics), camera)
    assert np.array_equal(from_array.mask, from_frame.mask) and iou(from_array.mask, rendered.mask) > 0.95
    with pytest.raises(PerceptionInputError, match="dtype"):
        segment_cloth(millimetres.astype(np.int32), camera)
