"""From any depth camera's frame to the reconstruction network's input.

A :class:`medor_core.types.DepthFrame` (any CameraInfo size and intrinsics, float32 metres, NaN = no
return; 16UC1 millimetre depth decodes to the same) and the camera's pose in the world are turned
into what the GarmentNets-style network reads:

1. :func:`segment_cloth`: every valid pixel is back-projected to the world. The table is the plane
   z = 0 that the camera pose implies; ``ransac=True`` refines it with open3d's RANSAC plane fit on
   the points near z = 0 (a table a little offset or tilted from the nominal one). Cloth = pixels
   more than ``min_height`` above the table, connected components smaller than ``min_pixels``
   (specks of sensor noise) dropped, small holes optionally filled.
2. :func:`make_network_input`: a square crop around the cloth (``margin`` of its side on each side,
   padded with "no cloth" past the image border) resampled to ``size`` x ``size``: height and mask
   channels, the normalised observed xyz of each crop pixel, and the same resampling of a
   canonical-coordinate training target. The full-resolution cloth points come along for
   test-time fine-tuning (:mod:`medor_perception.finetune`).

A frame that cannot be reconstructed (wrong shape, no returns, table out of view, no cloth) raises
:class:`PerceptionInputError` saying why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.types import DepthFrame, InvalidDataError

#: Heights above the table are divided by this in the network's height channel, metres.
HEIGHT_SCALE_M = 0.1
#: Default cloth threshold above the table, metres: below the 3.9 mm at which one layer of the
#: simulator's cloth rests on the table (MuJoCo flex vertex radius + contact margin), so a flat
#: single layer is cloth; about a depth camera's noise at 0.65 m (1-2 mm), so on a real camera raise
#: it (perception_node's min_height) or fit the table with RANSAC.
DEFAULT_MIN_HEIGHT_M = 0.002
#: Points within this distance of the nominal table plane z = 0 feed the RANSAC table fit, metres.
TABLE_BAND_M = 0.02
#: A frame whose points mostly lie this far below the table has a wrong camera pose, metres.
_BELOW_TABLE_M = 0.02
_MIN_TABLE_POINTS = 50


class PerceptionInputError(InvalidDataError):
    """A frame that cannot be reconstructed; the message says why."""


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The cloth in a depth frame.

    mask: (H, W) bool cloth pixels.
    heights: (H, W) float32 signed distance of each pixel's point above the table, metres; NaN where
        the depth has no return (filled holes get heights interpolated from their neighbours).
    table: (4,) float64 plane (a, b, c, d), a x + b y + c z + d = 0 in the world, unit normal with
        c > 0 (up); (0, 0, 1, 0) unless RANSAC refined it.
    xyz: (H, W, 3) float32 world point of each pixel, metres, NaN where there is no return
        (interpolated like ``heights`` in filled holes).
    returns: (H, W) bool pixels with a real depth return (filled holes have none).
    """

    mask: np.ndarray
    heights: np.ndarray
    table: np.ndarray
    xyz: np.ndarray
    returns: np.ndarray


@dataclass(frozen=True, eq=False)
class NetworkInput:
    """The reconstruction network's input for one frame; S = ``size``, P = cloth pixels with a return.

    image: (2, S, S) float32; channel 0: height above the table / HEIGHT_SCALE_M on cloth pixels,
        0 elsewhere; channel 1: the cloth mask as 0 / 1.
    mask: (S, S) bool cloth pixels of the crop.
    observed: (S, S, 3) float32 normalised world xyz of each crop pixel's point,
        (xyz - center) / half_extent, 0 off cloth.
    center: (3,) float64 world metres, where the crop's centre pixel ray meets the table plane
        (x, y of the crop centre, z = 0 for the nominal table).
    half_extent: half the crop's side on the table plane, metres (the larger of its width and height).
    crop: (row0, col0, side) of the square crop in the full image, pixels; it may reach past the
        image border (padded with "no cloth").
    points: (P, 3) float32 world points of all cloth pixels of the full-resolution frame, metres.
    point_pixels: (P, 2) int64 their (row, column) in the full image.
    canonical: (S, S, 3) float32 canonical-coordinate target resampled like the mask (nearest), NaN
        off cloth and where the target has none; None when no target was given.
    table: (4,) float64 table plane of the :class:`Segmentation`.
    """

    image: np.ndarray
    mask: np.ndarray
    observed: np.ndarray
    center: np.ndarray
    half_extent: float
    crop: tuple[int, int, int]
    points: np.ndarray
    point_pixels: np.ndarray
    canonical: np.ndarray | None
    table: np.ndarray

    @property
    def size(self) -> int:
        return int(self.mask.shape[0])


def _depth_of(frame, camera: PinholeCamera) -> np.ndarray:
    """(H, W) float32 metres of ``frame`` (a DepthFrame, float metres or uint16 millimetres) checked
    against the camera."""
    k = camera.intrinsics
    if isinstance(frame, DepthFrame):
        depth = frame.depth
        f = frame.intrinsics
        if (f.width, f.height) == (k.width, k.height) and not np.allclose(
                [f.fx, f.fy, f.cx, f.cy], [k.fx, k.fy, k.cx, k.cy], rtol=1e-6, atol=1e-6):
            raise PerceptionInputError(f"frame intrinsics {f} differ from the camera's {k}")
    else:
        depth = np.asarray(frame)
        if depth.dtype == np.uint16:  # REP 118 16UC1: millimetres, 0 = no return
            depth = np.where(depth > 0, depth / np.float32(1000.0), np.float32(np.nan)).astype(np.float32)
        elif depth.dtype.kind != "f":
            raise PerceptionInputError(f"depth: expected a DepthFrame, float metres or uint16 millimetres, "
                                       f"got dtype {depth.dtype}")
    if depth.shape != (k.height, k.width):
        raise PerceptionInputError(f"depth has shape {depth.shape} but the camera intrinsics describe "
                                   f"{k.height} x {k.width} (rows x columns)")
    depth = depth.astype(np.float32, copy=False)
    if np.isinf(depth).any() or (depth[np.isfinite(depth)] <= 0).any():
        raise PerceptionInputError("depth: values must be positive metres or NaN (no return)")
    return depth


def _world_rays(camera: PinholeCamera, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(M, 3) float64 world directions of the rays through (row, col) pixel positions (any reals)."""
    k = camera.intrinsics
    rays = np.stack([(np.asarray(cols, np.float64) - k.cx) / k.fx, (np.asarray(rows, np.float64) - k.cy) / k.fy,
                     np.ones(np.shape(rows))], axis=-1)
    return rays @ camera.world_from_camera[:3, :3].T


def _check_table_in_view(camera: PinholeCamera) -> None:
    k = camera.intrinsics
    if camera.world_from_camera[2, 3] <= 0:
        raise PerceptionInputError(f"table not in view: the camera is at z = {camera.world_from_camera[2, 3]:.3f} m, "
                                   "not above the table plane z = 0")
    # the four image corners bound the view cone: if none of them points down, no pixel does
    rows = np.array([-0.5, -0.5, k.height - 0.5, k.height - 0.5, (k.height - 1) / 2])
    cols = np.array([-0.5, k.width - 0.5, -0.5, k.width - 0.5, (k.width - 1) / 2])
    if not (_world_rays(camera, rows, cols)[:, 2] < 0).any():
        raise PerceptionInputError("table not in view: no pixel ray of the camera points down to the table plane")


def _fit_table(points: np.ndarray, threshold: float, iterations: int, max_tilt_deg: float,
               seed: int | None) -> np.ndarray:
    import open3d as o3d

    if len(points) < _MIN_TABLE_POINTS:
        raise PerceptionInputError(f"table not found: only {len(points)} points lie within {TABLE_BAND_M} m of "
                                   "the table plane z = 0 that the camera pose implies")
    if seed is not None:
        o3d.utility.random.seed(seed)  # RANSAC samples with open3d's global generator
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    # open3d refits the best sample's plane to all its inliers (least squares) before returning it
    plane, _ = cloud.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=iterations)
    plane = np.asarray(plane, np.float64)
    plane /= np.linalg.norm(plane[:3]) * (1.0 if plane[2] >= 0 else -1.0)  # unit normal, up
    normal = plane[:3]
    tilt = math.degrees(math.acos(min(1.0, abs(normal[2]))))
    if tilt > max_tilt_deg:
        raise PerceptionInputError(f"table not found: the plane fitted near z = 0 is tilted {tilt:.1f} deg "
                                   f"(more than {max_tilt_deg} deg) from the world's")
    return plane


def _fill_holes(mask: np.ndarray, max_hole_pixels: int) -> np.ndarray:
    """mask with its holes (4-connected background regions off the image border) of at most
    ``max_hole_pixels`` filled."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    x, y, w, h, area = (stats[:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                              cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    inside = (x > 0) & (y > 0) & (x + w < mask.shape[1]) & (y + h < mask.shape[0])
    holes = np.flatnonzero(inside & (area <= max_hole_pixels))
    holes = holes[holes > 0]  # label 0: the mask's own pixels
    filled = mask.copy()
    if len(holes):
        filled |= np.isin(labels, holes) & ~mask
    return filled


def segment_cloth(frame: DepthFrame | np.ndarray, camera: PinholeCamera, min_height: float = DEFAULT_MIN_HEIGHT_M,
                  ransac: bool = False, min_pixels: int = 20, *, max_hole_pixels: int = 0,
                  min_component_fraction: float = 0.05, ransac_threshold: float = 0.002,
                  ransac_iterations: int = 1000, max_tilt_deg: float = 10.0, seed: int | None = 0) -> Segmentation:
    """Segment the cloth of a depth ``frame``: a DepthFrame, or an (H, W) array of float metres (NaN = no
    return) or of uint16 millimetres (16UC1, 0 = no return).

    min_height: cloth is more than this above the table, metres.
    ransac: refine the table by a RANSAC plane fit on the points within TABLE_BAND_M of z = 0
        (``ransac_threshold`` inlier distance, ``ransac_iterations``, open3d's generator seeded with
        ``seed`` unless None); heights are then measured from the fitted plane, normal up.
    min_pixels: connected components (8-connected) smaller than this are specks and dropped, as are
        components smaller than ``min_component_fraction`` of the largest one.
    max_hole_pixels: holes of the cloth mask up to this size are filled (0: none); their missing
        heights and points are interpolated (cv2.inpaint) from the neighbours.
    """
    if min_height < 0 or min_pixels < 1 or max_hole_pixels < 0 or not 0 <= min_component_fraction <= 1:
        raise InvalidDataError("min_height >= 0, min_pixels >= 1, max_hole_pixels >= 0 and "
                               "min_component_fraction in [0, 1] are required")
    depth = _depth_of(frame, camera)
    _check_table_in_view(camera)
    points, pixels = camera.back_project(depth)
    if len(points) == 0:
        raise PerceptionInputError("no depth returns: every pixel of the frame is NaN")
    table = np.array([0.0, 0.0, 1.0, 0.0])
    if ransac:
        near = np.abs(points[:, 2]) < TABLE_BAND_M
        table = _fit_table(points[near], ransac_threshold, ransac_iterations, max_tilt_deg, seed)
    point_heights = points @ table[:3] + table[3]
    if np.mean(point_heights < -_BELOW_TABLE_M) > 0.5:
        raise PerceptionInputError(f"most points lie more than {_BELOW_TABLE_M} m below the table plane: the "
                                   "camera pose does not match the frame")
    shape = depth.shape
    heights = np.full(shape, np.nan, np.float32)
    heights[pixels[:, 0], pixels[:, 1]] = point_heights
    xyz = np.full(shape + (3,), np.nan, np.float32)
    xyz[pixels[:, 0], pixels[:, 1]] = points
    raised = np.nan_to_num(heights, nan=-np.inf) > min_height
    if not raised.any():
        raise PerceptionInputError(f"no cloth: no pixel lies more than {min_height} m above the table")
    count, labels, stats, _ = cv2.connectedComponentsWithStats(raised.astype(np.uint8), connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero((area >= min_pixels) & (area >= min_component_fraction * area.max())) + 1
    if len(keep) == 0:
        raise PerceptionInputError(f"no cloth: only specks above the table ({count - 1} components, the largest "
                                   f"{area.max()} pixels, fewer than min_pixels = {min_pixels})")
    mask = np.isin(labels, keep)
    returns = np.isfinite(depth)
    if max_hole_pixels:
        filled = _fill_holes(mask, max_hole_pixels)
        missing = filled & ~returns
        if missing.any():
            # cv2.inpaint interpolates single-channel float images from the hole's border
            hole = missing.astype(np.uint8)
            heights[missing] = cv2.inpaint(np.nan_to_num(heights), hole, 3, cv2.INPAINT_TELEA)[missing]
            for axis in range(3):
                channel = np.ascontiguousarray(np.nan_to_num(xyz[..., axis]))
                xyz[..., axis][missing] = cv2.inpaint(channel, hole, 3, cv2.INPAINT_TELEA)[missing]
        mask = filled
    return Segmentation(mask=mask, heights=heights, table=table, xyz=xyz, returns=returns)


def _crop(image: np.ndarray, row0: int, col0: int, side: int, fill) -> np.ndarray:
    """The (side, side, ...) window of ``image`` at (row0, col0), ``fill`` where it leaves the image."""
    out = np.full((side, side) + image.shape[2:], fill, dtype=image.dtype)
    r_lo, c_lo = max(row0, 0), max(col0, 0)
    r_hi, c_hi = min(row0 + side, image.shape[0]), min(col0 + side, image.shape[1])
    if r_lo < r_hi and c_lo < c_hi:
        out[r_lo - row0:r_hi - row0, c_lo - col0:c_hi - col0] = image[r_lo:r_hi, c_lo:c_hi]
    return out


def _resize_nearest(image: np.ndarray, size: int) -> np.ndarray:
    # INTER_NEAREST_EXACT samples the source pixel under each output pixel's centre; plain
    # INTER_NEAREST takes floor(i * scale), shifted up-left by up to a source pixel
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_NEAREST_EXACT)


def _resize_masked(values: np.ndarray, mask: np.ndarray, out_mask: np.ndarray, size: int) -> np.ndarray:
    """Resample (side, side, C) ``values`` to (size, size, C) averaging cloth pixels only.

    resize(values * mask, AREA) / resize(mask, AREA) is the mean of the cloth pixels under each
    output pixel: an edge pixel averages cloth heights, never cloth with the table (plain AREA or
    LINEAR would pull edges down towards 0). Where the output mask (nearest) is cloth but no cloth
    weight reaches the average (a sliver at the edge), the nearest value is used.
    """
    weight = mask.astype(np.float64)
    numerator = cv2.resize(values.astype(np.float64) * weight[..., None], (size, size), interpolation=cv2.INTER_AREA)
    denominator = cv2.resize(weight, (size, size), interpolation=cv2.INTER_AREA)
    numerator = numerator.reshape(size, size, -1)
    nearest = _resize_nearest(values.astype(np.float64), size).reshape(size, size, -1)
    covered = denominator > 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        averaged = numerator / denominator[..., None]
    out = np.where(covered[..., None], averaged, nearest)
    return np.where(out_mask[..., None], out, 0.0)


def _on_table(camera: PinholeCamera, table: np.ndarray, rows, cols) -> np.ndarray:
    """(M, 3) float64 points where the rays through (row, col) meet the table plane."""
    directions = _world_rays(camera, np.asarray(rows, np.float64), np.asarray(cols, np.float64))
    origin = camera.world_from_camera[:3, 3]
    along = directions @ table[:3]
    if (along >= 0).any():
        raise PerceptionInputError("table not in view: the cloth's crop reaches past the table's horizon")
    t = -(origin @ table[:3] + table[3]) / along
    return origin + t[:, None] * directions


def make_network_input(frame: DepthFrame | np.ndarray, camera: PinholeCamera, size: int,
                       canonical_image: np.ndarray | None = None, min_height: float = DEFAULT_MIN_HEIGHT_M,
                       margin: float = 0.15, ransac: bool = False, min_pixels: int = 20,
                       **segment_options) -> NetworkInput:
    """Segment ``frame`` (see :func:`segment_cloth`; ``segment_options`` go there) and resample a
    square crop around the cloth to ``size`` x ``size``.

    The crop is the square of side max(bounding box rows, columns) * (1 + 2 * margin) centred on the
    cloth mask's bounding box. canonical_image: optional (H, W, 3) training target (NaN = none),
    resampled with the mask (nearest).
    """
    if not isinstance(size, (int, np.integer)) or size < 1:
        raise InvalidDataError(f"size: must be a positive integer, got {size!r}")
    if not (math.isfinite(margin) and margin >= 0):
        raise InvalidDataError(f"margin: must be finite and >= 0, got {margin}")
    k = camera.intrinsics
    if canonical_image is not None:
        canonical_image = np.asarray(canonical_image, np.float32)
        if canonical_image.shape != (k.height, k.width, 3):
            raise InvalidDataError(f"canonical_image: expected shape {(k.height, k.width, 3)}, "
                                   f"got {canonical_image.shape}")
    seg = segment_cloth(frame, camera, min_height, ransac, min_pixels, **segment_options)
    rows, cols = np.nonzero(seg.mask)
    r0, r1, c0, c1 = rows.min(), rows.max(), cols.min(), cols.max()
    height, width = r1 - r0 + 1, c1 - c0 + 1
    side = int(math.ceil(max(height, width) * (1.0 + 2.0 * margin)))
    row0, col0 = int(r0 - (side - height) // 2), int(c0 - (side - width) // 2)

    mask_crop = _crop(seg.mask, row0, col0, side, False)
    mask = _resize_nearest(mask_crop.astype(np.uint8), size).astype(bool)
    heights = _crop(np.nan_to_num(seg.heights), row0, col0, side, 0.0)
    xyz = _crop(np.nan_to_num(seg.xyz), row0, col0, side, 0.0)
    values = _resize_masked(np.concatenate([heights[..., None], xyz], axis=-1), mask_crop, mask, size)

    middle = (side - 1) / 2.0
    center = _on_table(camera, seg.table, [row0 + middle], [col0 + middle])[0]
    edges = _on_table(camera, seg.table, [row0 + middle, row0 + middle, row0 - 0.5, row0 + side - 0.5],
                      [col0 - 0.5, col0 + side - 0.5, col0 + middle, col0 + middle])
    half_extent = 0.5 * max(np.linalg.norm(edges[1] - edges[0]), np.linalg.norm(edges[3] - edges[2]))

    image = np.zeros((2, size, size), np.float32)
    image[0] = np.where(mask, np.maximum(values[..., 0], 0.0) / HEIGHT_SCALE_M, 0.0)
    image[1] = mask
    observed = np.where(mask[..., None], (values[..., 1:] - center) / half_extent, 0.0).astype(np.float32)

    canonical = None
    if canonical_image is not None:
        target = _resize_nearest(_crop(canonical_image, row0, col0, side, np.nan), size)
        canonical = np.where(mask[..., None], target, np.nan).astype(np.float32)

    with_return = seg.mask & seg.returns
    point_pixels = np.argwhere(with_return).astype(np.int64)
    return NetworkInput(image=image, mask=mask, observed=observed, center=center, half_extent=float(half_extent),
                        crop=(row0, col0, side), points=seg.xyz[with_return].astype(np.float32),
                        point_pixels=point_pixels, canonical=canonical, table=seg.table)
