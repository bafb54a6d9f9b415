"""Two-process DDS check of the medor_msgs interfaces (foundation demo and integration test).

``serve``: publishes a flat square sheet as medor_msgs/ClothMesh on /sim/cloth_state (ground truth,
as the simulator will) and serves /medor/predict_rollouts with the "no motion" baseline: every
candidate's predicted final vertices are the current ones. It stands in for the simulator and the
dynamics model until those exist (issues 3 and 4) and exercises the same codecs and wire types.

``client``: waits for one mesh, prints it, asks for rollouts of K random pick-and-places, prints
the answer's shape and exits 0 (non-zero on a time-out).

Usage: ``python tools/dds_peer.py serve [--grid 11] [--side 0.3]`` / ``python tools/dds_peer.py client``
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import rclpy
from medor_msgs.msg import ClothMesh as ClothMeshMsg
from medor_msgs.srv import PredictRollouts
from rclpy.executors import ExternalShutdownException

from medor_core import codecs
from medor_core.types import ClothMesh, RolloutRequest, RolloutResult

MESH_TOPIC = "/sim/cloth_state"
ROLLOUT_SERVICE = "/medor/predict_rollouts"


def square_sheet(grid: int, side: float) -> ClothMesh:
    """A flat grid x grid vertex sheet of side ``side`` metres centred on the table origin."""
    coords = np.linspace(-side / 2, side / 2, grid)
    x, y = np.meshgrid(coords, coords, indexing="xy")
    positions = np.stack([x.ravel(), y.ravel(), np.zeros(grid * grid)], axis=1)
    index = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    canonical = (positions - positions.min(0)) / np.maximum(np.ptp(positions, 0), 1e-9)
    return ClothMesh(positions=positions, faces=faces, canonical_coords=canonical, rest_positions=positions,
                     visibility=np.ones(grid * grid, bool), category="", source="sim_ground_truth")


def serve(args: argparse.Namespace) -> None:
    node = rclpy.create_node("medor_dds_peer_server")
    mesh = square_sheet(args.grid, args.side)
    publisher = node.create_publisher(ClothMeshMsg, MESH_TOPIC, 10)

    def publish() -> None:
        msg = codecs.cloth_mesh_to_msg(mesh)
        msg.header.stamp = node.get_clock().now().to_msg()
        publisher.publish(msg)

    def predict(request, response):
        try:
            decoded = codecs.rollout_request_from_msg(request)
        except codecs.MessageFormatError as error:
            node.get_logger().warning(f"rejected PredictRollouts request: {error}")
            return codecs.rollout_error_to_response(str(error), response)
        start = time.perf_counter()
        final = np.repeat(decoded.mesh.positions[None], decoded.num_actions, axis=0)
        return codecs.rollout_result_to_response(RolloutResult(final, time.perf_counter() - start), response)

    node.create_timer(1.0 / args.rate, publish)
    node.create_service(PredictRollouts, ROLLOUT_SERVICE, predict)
    node.get_logger().info(f"publishing a {mesh.num_vertices}-vertex sheet on {MESH_TOPIC}, serving {ROLLOUT_SERVICE}")
    rclpy.spin(node)


def client(args: argparse.Namespace) -> int:
    node = rclpy.create_node("medor_dds_peer_client")
    received: list[ClothMesh] = []
    node.create_subscription(ClothMeshMsg, MESH_TOPIC, lambda msg: received.append(codecs.cloth_mesh_from_msg(msg)), 10)
    deadline = time.monotonic() + args.timeout
    while not received and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    if not received:
        print(f"client: no ClothMesh on {MESH_TOPIC} within {args.timeout} s", file=sys.stderr)
        return 1
    mesh = received[0]
    extent = np.ptp(mesh.positions, axis=0)
    print(f"client: received ClothMesh: {mesh.num_vertices} vertices, {mesh.num_faces} faces, "
          f"extent {extent[0]:.3f} x {extent[1]:.3f} x {extent[2]:.3f} m, source '{mesh.source}'")
    rollouts = node.create_client(PredictRollouts, ROLLOUT_SERVICE)
    if not rollouts.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic())):
        print(f"client: {ROLLOUT_SERVICE} not available", file=sys.stderr)
        return 1
    rng = np.random.default_rng(0)
    picks = mesh.positions[rng.integers(0, mesh.num_vertices, args.actions)]
    request = RolloutRequest(mesh=mesh, picks=picks, places=picks + rng.uniform(-0.1, 0.1, picks.shape))
    future = rollouts.call_async(codecs.rollout_request_to_msg(request))
    rclpy.spin_until_future_complete(node, future, timeout_sec=max(0.1, deadline - time.monotonic()))
    if future.result() is None:
        print("client: PredictRollouts did not answer in time", file=sys.stderr)
        return 1
    result = codecs.rollout_result_from_response(future.result())
    print(f"client: PredictRollouts answered {result.final_positions.shape[0]} rollouts of "
          f"{result.final_positions.shape[1]} vertices")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="role", required=True)
    serve_parser = sub.add_parser("serve")
    serve_parser.add_argument("--grid", type=int, default=11, help="vertices per side of the sheet")
    serve_parser.add_argument("--side", type=float, default=0.3, help="side of the sheet, metres")
    serve_parser.add_argument("--rate", type=float, default=5.0, help="publishing rate, Hz")
    client_parser = sub.add_parser("client")
    client_parser.add_argument("--actions", type=int, default=5, help="K candidate actions")
    client_parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait in all")
    args = parser.parse_args(argv)
    rclpy.init()
    try:
        if args.role == "serve":
            serve(args)
            return 0
        return client(args)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
