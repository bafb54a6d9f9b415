"""Pick points read from a cloth's image: Harris corners of its mask (the data collection and the
planner's sampler favour them; MEDOR's SoftGym fork picks Harris corners of the cloth mask 90% of
the time) and the fold edges of its depth image (the free edges of layers lying on other cloth,
where a pull back over the layer turns a folded flap back over its fold line)."""

from __future__ import annotations

import numpy as np


def harris_corner_pixels(mask: np.ndarray) -> np.ndarray:
    """(C, 2) int (row, column) cloth pixels of the (H, W) bool ``mask`` that are Harris corners of it
    (OpenCV ``cornerHarris``, block 3, aperture 3, k 0.04; response above 1% of its maximum)."""
    import cv2

    response = cv2.cornerHarris(np.asarray(mask, np.float32), blockSize=3, ksize=3, k=0.04)
    corners = np.argwhere((response > 0.01 * response.max()) & mask) if response.max() > 0 else np.zeros((0, 2))
    return corners.astype(int)


# A layer's free edge lying on other cloth drops the depth by centimetres (the lines of
# docs/images/fold-edges-trousers.png), a smooth layer by about 2 mm within 2 pixels of the 200 px
# image (0.54 m wide; median inside the cloth of folded Trousers test states): 8 mm within 2 pixels
# marks 6-10% of their cloth pixels, the fold lines (docs/planning.md "Picks at fold edges").
FOLD_STEP_M = 0.008
FOLD_WINDOW_PX = 5


def fold_edge_pixels(mask: np.ndarray, depth: np.ndarray, step: float = FOLD_STEP_M,
                     window: int = FOLD_WINDOW_PX) -> tuple[np.ndarray, np.ndarray]:
    """Cloth pixels on the upper side of a fold edge: the free edge of a layer lying on other cloth.

    mask: (H, W) bool cloth pixels; depth: (H, W) metres along the optical axis. A pixel qualifies
    when its ``window`` x ``window`` neighbourhood lies inside the cloth (the silhouette's outline is
    Harris corners' business) and holds a cloth pixel at least ``step`` farther from the camera.
    Returns (F, 2) int (row, column) pixels and (F, 2) float unit (row, column) directions from each
    towards the mean of its neighbourhood's pixels a step below (across the edge, down onto the
    cloth below).
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    mask = np.asarray(mask, bool)
    cloth_depth = np.where(mask & np.isfinite(depth), np.asarray(depth, np.float64), -np.inf)
    inner = minimum_filter(mask.astype(np.uint8), size=window, mode="constant", cval=0).astype(bool)
    with np.errstate(invalid="ignore"):  # -inf - -inf outside the cloth
        drop = maximum_filter(cloth_depth, size=window, mode="constant", cval=-np.inf) - cloth_depth
    pixels = np.argwhere(inner & (drop >= step))
    if not len(pixels):
        return pixels.astype(int), np.zeros((0, 2))
    # the mean offset of each neighbourhood's pixels that lie a step below (vectorised over the F
    # pixels' windows): perpendicular to a straight edge, where the farthest pixel would be any of a tie
    half = window // 2
    padded = np.pad(cloth_depth, half, constant_values=-np.inf)
    span = np.arange(-half, half + 1)
    offsets = np.stack(np.meshgrid(span, span, indexing="ij"), -1).reshape(-1, 2)  # (window^2, 2)
    neighbourhood = padded[pixels[:, None, 0] + half + offsets[None, :, 0],
                           pixels[:, None, 1] + half + offsets[None, :, 1]]  # (F, window^2)
    below = neighbourhood - cloth_depth[pixels[:, 0], pixels[:, 1]][:, None] >= step  # (F, window^2)
    towards = (below[:, :, None] * offsets[None]).sum(axis=1) / below.sum(axis=1, keepdims=True)
    length = np.linalg.norm(towards, axis=1)
    keep = length > 1e-9  # a pixel with the drop all around it (a one-pixel peak) has no direction
    return pixels[keep].astype(int), towards[keep] / length[keep, None]
