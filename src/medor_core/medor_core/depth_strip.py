"""PNG strips of depth frames, each with the pick-and-place that followed it drawn as an arrow, and
optionally a second row with the mesh the planner planned on (the reconstruction) drawn over it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from medor_core.camera import PinholeCamera, top_down_pose
from medor_core.types import ClothMesh, DepthFrame, PickPlaceAction


def write_depth_strip(path: str | Path, frames: list[DepthFrame], actions: list[PickPlaceAction], titles: list[str],
                      suptitle: str, world_from_camera: np.ndarray | None = None,
                      meshes: list[ClothMesh | None] | None = None) -> None:
    """One panel per frame (depth 0.5-0.65 m); ``actions[i]`` is drawn on frame i (pick: dot, place:
    arrow head) with the camera model of the frame's intrinsics at ``world_from_camera``
    (default: the top-down camera at 0.65 m). With ``meshes``, a second row shows ``meshes[i]``
    projected into frame i: its triangles over the faded depth, visible vertices dark, occluded ones
    light (the parts the reconstruction completed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pose = top_down_pose() if world_from_camera is None else world_from_camera
    rows = 2 if meshes else 1
    fig, axes = plt.subplots(rows, len(frames), figsize=(3.2 * len(frames), 3.4 * rows), squeeze=False,
                             layout="constrained")  # titles never overlap the row above
    for i, (ax, frame) in enumerate(zip(axes[0], frames)):
        camera = PinholeCamera(frame.intrinsics, pose)
        ax.imshow(frame.depth, cmap="viridis_r", vmin=0.5, vmax=0.65)
        if i < len(actions):
            pick_uv, place_uv = camera.project(np.stack([actions[i].pick, actions[i].place]))[0]
            ax.annotate("", xy=place_uv, xytext=pick_uv, arrowprops=dict(arrowstyle="->", color="red", lw=1.5))
            ax.plot(*pick_uv, "ro", markersize=4)
        ax.set_title(titles[i], fontsize=8)
        ax.axis("off")
        if rows == 2:
            below = axes[1][i]
            below.imshow(frame.depth, cmap="gray_r", vmin=0.5, vmax=0.7, alpha=0.35)
            mesh = meshes[i] if i < len(meshes) else None
            if mesh is not None and mesh.num_faces:
                uv = camera.project(mesh.positions)[0]
                below.triplot(uv[:, 0], uv[:, 1], mesh.faces, color="tab:orange", lw=0.4)
                visible = mesh.visibility if mesh.visibility is not None else np.ones(mesh.num_vertices, bool)
                below.plot(*uv[visible].T, ".", color="tab:blue", markersize=2)
                below.plot(*uv[~visible].T, ".", color="tab:red", markersize=2)
                below.set_title(f"{mesh.source or 'mesh'}: {mesh.num_vertices} vertices "
                                f"({int((~visible).sum())} occluded)", fontsize=8)
            below.set_xlim(-0.5, frame.intrinsics.width - 0.5)
            below.set_ylim(frame.intrinsics.height - 0.5, -0.5)
            below.axis("off")
    fig.suptitle(suptitle, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
