"""Harris corners of a cloth mask: the pick points the data collection and the planner's sampler
favour (MEDOR's SoftGym fork picks Harris corners of the cloth mask 90% of the time)."""

from __future__ import annotations

import numpy as np


def harris_corner_pixels(mask: np.ndarray) -> np.ndarray:
    """(C, 2) int (row, column) cloth pixels of the (H, W) bool ``mask`` that are Harris corners of it
    (OpenCV ``cornerHarris``, block 3, aperture 3, k 0.04; response above 1% of its maximum)."""
    import cv2

    response = cv2.cornerHarris(np.asarray(mask, np.float32), blockSize=3, ksize=3, k=0.04)
    corners = np.argwhere((response > 0.01 * response.max()) & mask) if response.max() > 0 else np.zeros((0, 2))
    return corners.astype(int)
