"""Pinhole camera: intrinsics from the field of view, projection and back-projection agree."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from medor_core import codecs
from medor_core.camera import PinholeCamera, top_down_pose
from medor_core.types import CameraIntrinsics, InvalidDataError


def test_default_camera_sees_the_whole_workspace_from_065_m():
    camera = PinholeCamera.top_down()
    half_width_on_table = 0.65 * math.tan(math.radians(45.0) / 2)
    assert half_width_on_table > 0.53 / 2
    pixels, depth = camera.project(np.array([[0.53 / 2, 0.53 / 2, 0.0], [-0.53 / 2, -0.53 / 2, 0.0]]))
    assert np.all((pixels >= 0) & (pixels <= 199)) and np.allclose(depth, 0.65)


def test_table_origin_projects_to_the_image_centre():
    camera = PinholeCamera.top_down(200, 200)
    pixels, depth = camera.project(np.zeros((1, 3)))
    np.testing.assert_allclose(pixels, [[99.5, 99.5]])
    assert depth[0] == pytest.approx(0.65)


def test_world_x_is_image_right_and_world_y_is_image_up():
    camera = PinholeCamera.top_down()
    pixels, _ = camera.project(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]))
    assert pixels[1, 0] > pixels[0, 0] and pixels[1, 1] == pytest.approx(pixels[0, 1])
    assert pixels[2, 1] < pixels[0, 1] and pixels[2, 0] == pytest.approx(pixels[0, 0])


def test_points_behind_the_camera_get_nan_pixels():
    pixels, depth = PinholeCamera.top_down().project(np.array([[0.0, 0.0, 1.0]]))
    assert np.isnan(pixels).all() and depth[0] < 0


@given(hnp.arrays(np.float64, (20, 2), elements=st.floats(-0.25, 0.25)), st.floats(0.0, 0.3))
def test_back_projecting_a_rendered_plane_recovers_its_points(xy, height):
    """Depth of a horizontal plane at ``height``, read back at the projected pixels, gives the points."""
    camera = PinholeCamera.top_down(64, 48, fov_deg=60.0)
    depth_image = np.full((48, 64), 0.65 - height, np.float32)
    points, pixels = camera.back_project(depth_image)
    assert points.shape == (48 * 64, 3) and np.allclose(points[:, 2], height, atol=1e-6)
    projected, depth = camera.project(points)
    np.testing.assert_allclose(projected[:, ::-1], pixels, atol=1e-6)
    np.testing.assert_allclose(depth, 0.65 - height, atol=1e-6)
    world = np.column_stack([xy, np.full(len(xy), height)])
    uv, z = camera.project(world)
    rays = camera.pixel_rays()
    # a point on the plane lies on the ray through its own (sub-pixel) projection
    k = camera.intrinsics
    ray = np.column_stack([(uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy, np.ones(len(uv))])
    np.testing.assert_allclose(camera.camera_to_world(ray * z[:, None]), world, atol=1e-9)
    assert rays.shape == (48, 64, 3)


def test_back_projection_skips_pixels_without_return():
    camera = PinholeCamera.top_down(4, 4)
    depth = np.full((4, 4), 0.6, np.float32)
    depth[1, 2] = np.nan
    points, pixels = camera.back_project(depth)
    assert len(points) == 15 and [1, 2] not in pixels.tolist()


def test_camera_from_camera_info_uses_its_intrinsics():
    intrinsics = CameraIntrinsics(320, 240, 300.0, 310.0, 160.0, 118.0)
    camera = PinholeCamera(codecs.intrinsics_from_camera_info(codecs.camera_info_to_msg(intrinsics)))
    assert camera.intrinsics == intrinsics
    np.testing.assert_allclose(camera.world_from_camera, top_down_pose())


def test_inverse_pose_is_consistent():
    camera = PinholeCamera.top_down()
    np.testing.assert_allclose(camera.camera_from_world @ camera.world_from_camera, np.eye(4), atol=1e-12)


def test_non_rigid_pose_is_rejected():
    with pytest.raises(InvalidDataError, match="rigid transform"):
        PinholeCamera(CameraIntrinsics.from_fov(10, 10, 45.0), np.diag([2.0, 1.0, 1.0, 1.0]))


def test_focal_length_from_field_of_view():
    intrinsics = CameraIntrinsics.from_fov(200, 200, 90.0)
    assert intrinsics.fx == pytest.approx(100.0) and intrinsics.cx == pytest.approx(99.5)
    with pytest.raises(InvalidDataError):
        CameraIntrinsics.from_fov(200, 200, 180.0)
