"""Benchmark: the VCD-style perception (``point_cloud_mesh``: the visible point cloud as a mesh).

Prints the best and median milliseconds over ``--repeats`` calls on the paper's 200 x 200 top-down
depth frame of each category's garment laid flat (seed 0), the size of the mesh, and its vertex
count (the VCD-style row of medor-eval plans on it each decision).

Usage: ``.venv/bin/python bench/bench_point_cloud_mesh.py [--repeats 20] [--categories Shirt Trousers]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose
from medor_core.raycast import render
from medor_core.types import DepthFrame
from medor_perception.point_cloud_mesh import point_cloud_mesh
from medor_sim_bridge.garments import CATEGORIES, make_garment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--categories", nargs="+", default=list(CATEGORIES))
    args = parser.parse_args()
    camera = PinholeCamera.top_down()
    print("| category | mesh vertices | best ms | median ms |")
    print("|---|---|---|---|")
    for category in args.categories:
        garment = make_garment(category, 0)
        positions = lying_pose(garment.rest_positions, height=0.004)
        frame = DepthFrame(render(camera, positions, garment.faces).depth, camera.intrinsics)
        mesh = point_cloud_mesh(frame, camera)  # warm-up
        seconds = []
        for _ in range(args.repeats):
            begin = time.perf_counter()
            point_cloud_mesh(frame, camera)
            seconds.append(time.perf_counter() - begin)
        print(f"| {category} | {mesh.num_vertices} | {1000 * min(seconds):.1f} | {1000 * np.median(seconds):.1f} |")


if __name__ == "__main__":
    main()
