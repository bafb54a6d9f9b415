"""``medor-garments``: statistics table (laid out like the paper's Table 4) and a PNG preview grid.

Usage:
  medor-garments --stats [--instances 20] [--resolution 0.015]
  medor-garments --preview garments.png [--instances 4]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

from medor_core.types import CATEGORIES
from medor_sim_bridge.garments import (
    DEFAULT_RESOLUTION_M,
    PAPER_DOWNSAMPLED_VERTICES,
    PAPER_SIZE_STATS,
    PLANNING_VOXEL_M,
    downsample,
    make_garment,
)


def stats_table(instances: int, resolution: float, voxel: float) -> str:
    """Markdown table: one column per category, mean +- std over ``instances`` seeds (paper in brackets)."""
    rows = {"No. of meshes": [], "Avg. No. of vertices": [], "Avg. No. of vertices (downsampled)": [],
            "Avg. X (m)": [], "Avg. Y (m)": [], "Avg. Z (m)": []}
    for category in CATEGORIES:
        dense, down, sizes = [], [], []
        for seed in tqdm(range(instances), desc=category, leave=False):
            garment = make_garment(category, seed, resolution)
            dense.append(garment.num_vertices)
            down.append(downsample(garment, voxel).num_vertices)
            sizes.append(garment.extents())
        sizes = np.array(sizes)
        rows["No. of meshes"].append(str(instances))
        rows["Avg. No. of vertices"].append(f"{np.mean(dense):.0f} ± {np.std(dense):.0f}")
        rows["Avg. No. of vertices (downsampled)"].append(
            f"{np.mean(down):.0f} ± {np.std(down):.0f} [{PAPER_DOWNSAMPLED_VERTICES[category]}]")
        for axis, name in enumerate("XYZ"):
            paper_mean, paper_std = PAPER_SIZE_STATS[category][axis]
            rows[f"Avg. {name} (m)"].append(f"{sizes[:, axis].mean():.2f} ± {sizes[:, axis].std():.2f} "
                                            f"[{paper_mean:.2f} ± {paper_std:.2f}]")
    lines = ["| | " + " | ".join(CATEGORIES) + " |", "|---" * (len(CATEGORIES) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(values) + " |" for name, values in rows.items()]
    lines.append(f"\nSim-mesh resolution {resolution} m, planning voxel {voxel} m; [paper Table 4]. X across, "
                 "Y front-back, Z up, in the canonical (as-worn) pose.")
    return "\n".join(lines)


def preview(path: str, instances: int, resolution: float) -> None:
    """PNG grid: a row per category, each garment laid flat (its pattern), openings in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(CATEGORIES), instances, figsize=(2.6 * instances, 2.6 * len(CATEGORIES)),
                             squeeze=False)
    for row, category in enumerate(CATEGORIES):
        for seed in range(instances):
            garment = make_garment(category, seed, resolution)
            ax = axes[row, seed]
            front = garment.layer >= 0
            faces = garment.faces[front[garment.faces].all(axis=1)]
            uv = garment.pattern_uv
            ax.triplot(uv[:, 0], uv[:, 1], faces, color="0.6", linewidth=0.3)
            ax.tripcolor(uv[:, 0], uv[:, 1], faces, facecolors=garment.canonical_coords[faces].mean(axis=1)[:, 2],
                         cmap="Blues", alpha=0.5, edgecolors="none")
            for opening in garment.openings:
                ends = opening.vertices[garment.layer[opening.vertices] > 0]
                ax.plot(uv[ends, 0], uv[ends, 1], "r.", markersize=3)
            ax.set_aspect("equal")
            ax.set_xlim(-0.27, 0.27)
            ax.set_ylim(-0.02, 0.44)
            ax.set_title(f"{category} #{seed}: {garment.num_vertices} v", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.suptitle("Procedural garments laid flat (front layer; red: openings; shade: canonical z)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stats", action="store_true", help="print the Table 4 style statistics")
    parser.add_argument("--preview", metavar="PNG", help="write a PNG grid of flattened garments")
    parser.add_argument("--instances", type=int, default=None, help="instances per category (20 / 4)")
    parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION_M, help="sim-mesh edge length, m")
    parser.add_argument("--voxel", type=float, default=PLANNING_VOXEL_M, help="planning-mesh voxel, m")
    args = parser.parse_args(argv)
    if not (args.stats or args.preview):
        parser.error("give --stats and/or --preview PNG")
    if args.stats:
        print(stats_table(args.instances or 20, args.resolution, args.voxel))
    if args.preview:
        preview(args.preview, args.instances or 4, args.resolution)
        print(f"wrote {args.preview}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
