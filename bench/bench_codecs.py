"""Benchmark: cost of moving MEDOR data across a node boundary (encode + CDR + decode) and of coverage.

Prints one line per case: median milliseconds over repeats of encode -> serialize -> deserialize
-> decode, and the serialized size. Cases are the sizes the graph carries: a planning mesh
(~300 vertices), a dense sim mesh, a K = 500 PredictRollouts answer, and depth images.

Usage: ``.venv/bin/python bench/bench_codecs.py [--repeats 20]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from medor_core import codecs
from medor_core.camera import PinholeCamera
from medor_core.metrics import coverage
from medor_core.types import ClothMesh, DepthFrame, RolloutResult


def median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def wire_case(name: str, encode, decode, repeats: int) -> None:
    msg = encode()
    data = serialize_message(msg)

    def round_trip():
        decode(deserialize_message(serialize_message(encode()), type(msg)))

    print(f"{name:<44} {median_ms(round_trip, repeats):9.2f} ms  {len(data) / 1e6:8.3f} MB")


def random_mesh(n: int, rng) -> ClothMesh:
    return ClothMesh(positions=rng.uniform(-0.2, 0.2, (n, 3)), faces=rng.integers(0, n, (2 * n, 3)),
                     canonical_coords=rng.uniform(0, 1, (n, 3)), rest_positions=rng.uniform(-0.2, 0.2, (n, 3)),
                     visibility=rng.integers(0, 2, n).astype(bool))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'case':<44} {'round trip':>12}  {'size':>11}")
    for n in (300, 5000):
        mesh = random_mesh(n, rng)
        wire_case(f"ClothMesh N={n}", lambda: codecs.cloth_mesh_to_msg(mesh), codecs.cloth_mesh_from_msg,
                  args.repeats)
    result = RolloutResult(rng.uniform(-0.2, 0.2, (500, 300, 3)))
    wire_case("PredictRollouts response K=500 N=300", lambda: codecs.rollout_result_to_response(result),
              codecs.rollout_result_from_response, args.repeats)
    for size in (200, 720):
        camera = PinholeCamera.top_down(size, size)
        frame = DepthFrame(rng.uniform(0.5, 0.65, (size, size)).astype(np.float32), camera.intrinsics)
        info = codecs.camera_info_to_msg(camera.intrinsics)
        for encoding in codecs.DEPTH_ENCODINGS:
            wire_case(f"depth {size}x{size} {encoding} (+ CameraInfo)",
                      lambda: codecs.depth_to_image_msg(frame, encoding),
                      lambda image: codecs.depth_from_image_msg(image, info), args.repeats)
    for n in (300, 5000):
        points = rng.uniform(-0.15, 0.15, (n, 3))
        print(f"{f'coverage N={n} (radius 0.01 m)':<44} {median_ms(lambda: coverage(points), args.repeats):9.2f} ms")


if __name__ == "__main__":
    main()
