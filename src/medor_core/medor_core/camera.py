"""Pinhole camera model: intrinsics from CameraInfo plus the optical frame's pose in the world.

Conventions (DESIGN.md section 4): the optical frame has z forward, x right, y down (REP 103
optical); pixel centres lie at integer (u, v) with u along image columns and v along rows, so
``u = fx * x / z + cx``. The default camera looks straight down at the table from 0.65 m (paper):
its optical x is world +x and its optical y is world -y, so the top image row sees world +y.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from medor_core.types import CameraIntrinsics, InvalidDataError
from medor_core.workspace import CAMERA_FOV_DEG, CAMERA_HEIGHT_M, IMAGE_SIZE_PX


def top_down_pose(height_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
    """(4, 4) float64 world_from_optical transform of a camera at (0, 0, height) looking down."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # columns: optical x, y, z axes in world coordinates
    pose[2, 3] = height_m
    return pose


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """intrinsics + world_from_camera: (4, 4) float64 rigid transform of the optical frame."""

    intrinsics: CameraIntrinsics
    world_from_camera: np.ndarray = field(default_factory=top_down_pose)

    def __post_init__(self) -> None:
        pose = np.asarray(self.world_from_camera, dtype=np.float64)
        rotation = pose[:3, :3] if pose.shape == (4, 4) else None
        if (rotation is None or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
                or not np.allclose(pose[3], [0, 0, 0, 1]) or np.linalg.det(rotation) < 0):
            raise InvalidDataError("world_from_camera: must be a (4, 4) rigid transform")
        object.__setattr__(self, "world_from_camera", pose)

    @classmethod
    def top_down(cls, width: int = IMAGE_SIZE_PX, height: int = IMAGE_SIZE_PX,
                 fov_deg: float = CAMERA_FOV_DEG, camera_height_m: float = CAMERA_HEIGHT_M
                 ) -> "PinholeCamera":
        return cls(CameraIntrinsics.from_fov(width, height, fov_deg), top_down_pose(camera_height_m))

    @property
    def camera_from_world(self) -> np.ndarray:
        """(4, 4) float64 inverse of world_from_camera."""
        inverse = np.eye(4)
        rotation = self.world_from_camera[:3, :3]
        inverse[:3, :3] = rotation.T
        inverse[:3, 3] = -rotation.T @ self.world_from_camera[:3, 3]
        return inverse

    def world_to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(M, 3) world points -> (M, 3) optical-frame points, float64."""
        transform = self.camera_from_world
        return np.asarray(points_world, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]

    def camera_to_world(self, points_camera: np.ndarray) -> np.ndarray:
        """(M, 3) optical-frame points -> (M, 3) world points, float64."""
        transform = self.world_from_camera
        return np.asarray(points_camera, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (M, 3) world points; returns pixels (M, 2) float64 (u, v) and depth (M,) metres.

        Points behind the camera (depth <= 0) get NaN pixels.
        """
        points = self.world_to_camera(points_world)
        depth = points[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.intrinsics.fx * points[:, 0] / depth + self.intrinsics.cx
            v = self.intrinsics.fy * points[:, 1] / depth + self.intrinsics.cy
        pixels = np.stack([u, v], axis=1)
        pixels[depth <= 0] = np.nan
        return pixels, depth

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 optical-frame ray directions with z = 1, one per pixel centre."""
        k = self.intrinsics
        v, u = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
        return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)

    def back_project(self, depth: np.ndarray, frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
        """Back-project a (H, W) depth image (metres, NaN = no return) to a point cloud.

        Returns points (M, 3) float64 in ``frame`` ("world" or "camera") and pixels (M, 2) int64
        (row, column) of the M valid pixels, in row-major order.
        """
        k = self.intrinsics
        depth = np.asarray(depth)
        if depth.shape != (k.height, k.width):
            raise InvalidDataError(f"depth: expected shape {(k.height, k.width)}, got {depth.shape}")
        if frame not in ("world", "camera"):
            raise InvalidDataError(f"frame: {frame!r} is not 'world' or 'camera'")
        valid = np.isfinite(depth) & (depth > 0)
        pixels = np.argwhere(valid)
        points = self.pixel_rays()[valid] * depth[valid][:, None]
        return (self.camera_to_world(points) if frame == "world" else points), pixels


class CameraPairing:
    """The camera a node should use: the newest intrinsics (from CameraInfo) paired with the newest
    pose of the CameraInfo's own optical frame (``medor_core.types.CameraPose``). Pure; the nodes
    feed it what their subscriptions decode."""

    def __init__(self):
        self.intrinsics: CameraIntrinsics | None = None
        self.frame_id = ""
        self.pose = None

    def update_intrinsics(self, intrinsics: CameraIntrinsics, frame_id: str) -> None:
        self.intrinsics, self.frame_id = intrinsics, frame_id

    def update_pose(self, pose) -> None:
        """``pose``: a CameraPose; refused (InvalidDataError) when it is not a pose in the world frame."""
        from medor_core.workspace import WORLD_FRAME

        if pose.frame_id != WORLD_FRAME:
            raise InvalidDataError(f"camera pose: in frame {pose.frame_id!r}, not {WORLD_FRAME!r}")
        self.pose = pose

    def camera(self) -> PinholeCamera | None:
        """The paired camera, or None while the intrinsics, the pose, or a pose of the CameraInfo's
        frame (see ``problem``) is missing."""
        if self.problem() is not None:
            return None
        return PinholeCamera(self.intrinsics, self.pose.world_from_camera)

    def problem(self) -> str | None:
        if self.intrinsics is None:
            return "no CameraInfo yet"
        if self.pose is None:
            return "no camera pose yet"
        if self.pose.child_frame_id != self.frame_id:
            return (f"the camera pose is of frame {self.pose.child_frame_id!r}, the CameraInfo of {self.frame_id!r}: "
                    "waiting for a pose of the CameraInfo's frame")
        return None
