"""PNG strips of depth frames, each with the pick-and-place that followed it drawn as an arrow."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from medor_core.camera import PinholeCamera, top_down_pose
from medor_core.types import DepthFrame, PickPlaceAction


def write_depth_strip(path: str | Path, frames: list[DepthFrame], actions: list[PickPlaceAction], titles: list[str],
                      suptitle: str, world_from_camera: np.ndarray | None = None) -> None:
    """One panel per frame (depth 0.5-0.65 m); ``actions[i]`` is drawn on frame i (pick: dot, place:
    arrow head) with the camera model of the frame's intrinsics at ``world_from_camera``
    (default: the top-down camera at 0.65 m)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pose = top_down_pose() if world_from_camera is None else world_from_camera
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.4), squeeze=False)
    for i, (ax, frame) in enumerate(zip(axes[0], frames)):
        ax.imshow(frame.depth, cmap="viridis_r", vmin=0.5, vmax=0.65)
        if i < len(actions):
            camera = PinholeCamera(frame.intrinsics, pose)
            pick_uv, place_uv = camera.project(np.stack([actions[i].pick, actions[i].place]))[0]
            ax.annotate("", xy=place_uv, xytext=pick_uv, arrowprops=dict(arrowstyle="->", color="red", lw=1.5))
            ax.plot(*pick_uv, "ro", markersize=4)
        ax.set_title(titles[i], fontsize=8)
        ax.axis("off")
    fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
