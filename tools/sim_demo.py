"""Sim-in-the-loop demo: sim_node in its own process, driven over its real topics and service.

Starts sim_node with its installed config/sim.yaml, resets an episode over /sim/reset, then sends
``--actions`` random pick-and-places (pick: a random visible vertex of the ground-truth
/sim/cloth_state; place: the planner's random direction and distance, DESIGN.md section 9) as
goals of the /medor/pick_place action, waits for each result, and writes a PNG strip of the depth
frames each result names, with the action drawn on the frame before it. Prints the coverage of the
ground-truth mesh after each action.

Usage: ``python tools/sim_demo.py [--category Shirt] [--seed 1] [--actions 4] [--out runs/demo]``
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent


def spin_until(executor, condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return bool(condition())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--category", default="Shirt")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--actions", type=int, default=4)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "runs" / "demo")
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for each step")
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    import rclpy
    from medor_msgs.action import PickPlace
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.srv import ResetEpisode
    from medor_core.action_client import RaceFreeActionClient
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from medor_bringup.processes import node_command
    from medor_core import codecs, qos, topics
    from medor_core.depth_strip import write_depth_strip
    from medor_core.metrics import coverage
    from medor_core.service_calls import call_until_answered
    from medor_core.types import EpisodeRequest, PickPlaceAction
    from medor_core.workspace import WORKSPACE_HALF_EXTENT_M

    sim = subprocess.Popen(node_command("sim_node", {"category": args.category}))
    rclpy.init()
    node = rclpy.create_node("medor_sim_demo")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    images, infos, meshes = [], [], []
    node.create_subscription(Image, topics.DEPTH_IMAGE_TOPIC, images.append, qos.DEPTH_IMAGE_QOS)
    node.create_subscription(CameraInfo, topics.CAMERA_INFO_TOPIC, infos.append, qos.LATCHED_STATE_QOS)
    node.create_subscription(ClothMeshMsg, topics.CLOTH_STATE_TOPIC, meshes.append, qos.LATCHED_STATE_QOS)
    gripper = RaceFreeActionClient(node, PickPlace, topics.PICK_PLACE_ACTION)
    rng = np.random.default_rng(args.seed)
    try:
        reset = node.create_client(ResetEpisode, topics.RESET_SERVICE)
        if not reset.wait_for_service(timeout_sec=args.timeout):
            raise RuntimeError("sim_node did not offer /sim/reset")
        # resent after 120 s without an answer (Fast DDS may drop the first answers of a fresh node);
        # the same seed makes the same episode, so a second reset is harmless
        answer = call_until_answered(executor, reset, lambda: codecs.episode_request_to_msg(
            EpisodeRequest(category=args.category, seed=args.seed, initial_state_mode="random")), args.timeout,
            attempt_s=120.0)
        if answer is None or not answer.success:
            raise RuntimeError(f"reset failed: {answer.message if answer is not None else 'timed out'}")
        print(f"demo: reset: {answer.message}")

        def observation_at(stamp_ns: int):
            """The latched frame of ``stamp_ns`` or later."""
            fresh = lambda: (images and infos and meshes  # noqa: E731
                             and codecs.stamp_from_msg(images[-1].header.stamp) >= stamp_ns
                             and codecs.stamp_from_msg(meshes[-1].header.stamp) >= stamp_ns)
            if not spin_until(executor, fresh, args.timeout):
                raise RuntimeError("no frame from sim_node")
            return (codecs.depth_from_image_msg(images[-1], infos[-1]), codecs.cloth_mesh_from_msg(meshes[-1]))

        frame, mesh = observation_at(0)
        frames, actions = [frame], []
        titles = [f"initial: coverage {coverage(mesh.positions):.4f} m²"]
        print(f"demo: {titles[0]}")
        for k in range(args.actions):
            candidates = np.flatnonzero(mesh.visibility) if mesh.visibility.any() else np.arange(mesh.num_vertices)
            pick = mesh.positions[rng.choice(candidates)]
            direction = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.0, 0.5)])
            place = pick + direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.2)
            place[:2] = np.clip(place[:2], -WORKSPACE_HALF_EXTENT_M, WORKSPACE_HALF_EXTENT_M)
            action = PickPlaceAction(pick=pick, place=place, method="random")
            sent = gripper.send_goal_async(codecs.pick_place_goal_to_msg(action))
            if not spin_until(executor, sent.done, args.timeout) or not sent.result().accepted:
                raise RuntimeError(f"goal {k + 1} was not accepted")
            done = sent.result().get_result_async()
            if not spin_until(executor, done.done, args.timeout):
                raise RuntimeError(f"no result for goal {k + 1}")
            result = codecs.pick_place_result_from_msg(done.result().result)
            frame, mesh = observation_at(result.first_frame_stamp_ns)
            actions.append(action)
            frames.append(frame)
            outcome = result.outcome.name.lower()
            titles.append(f"after {k + 1}: {outcome}, coverage {coverage(mesh.positions):.4f} m²")
            print(f"demo: action {k + 1}: {outcome} {result.reason}; coverage {coverage(mesh.positions):.4f} m²")
        args.out.mkdir(parents=True, exist_ok=True)
        strip = args.out / "sim_demo.png"
        write_depth_strip(strip, frames, actions, titles, "sim_node depth frames (red: the next pick-and-place)")
        print(f"demo: wrote {strip}")
        return 0
    finally:
        gripper.destroy()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=15)
        except subprocess.TimeoutExpired:
            sim.kill()


if __name__ == "__main__":
    sys.exit(main())
