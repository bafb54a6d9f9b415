"""``medor-graph``: start, watch and stop the node graph (one process per node, no launch system).

Starts sim_node (its first episode: a random crumpled ``--category`` garment of ``--seed``) and
dynamics_node, takes the first frame as the initial state, then starts planner_node on the
ground-truth /sim/cloth_state (oracle perception, until the perception node exists). It watches /gripper/status and /sim/cloth_state,
prints the coverage and the flattening NI = (C_t - C_0) / (C_max - C_0) after each of ``--actions``
pick-and-places. Coverage here is the table area the cloth hides from the camera (cloth pixels of
the depth frame times their footprint), which does not depend on the mesh's resolution; C_max is
that of the same garment's flattened pose, computed here as the simulator does.
writes a PNG strip of the depth frames with each chosen action and ``summary.json``, then stops
every process. A node
that dies, or a step that times out, stops the graph with its output shown.

Usage: ``medor-graph [--category Shirt] [--seed 2] [--actions 3] [--candidates 500] [--model xpbd]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path


REPO_CONFIG = Path(__file__).resolve().parents[3] / "config"


@dataclass
class NodeProcess:
    name: str
    process: subprocess.Popen
    log: Path

    def tail(self, lines: int = 15) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])


def start(name: str, module: str, params_file: Path, overrides: dict, log_dir: Path) -> NodeProcess:
    command = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file)]
    for key, value in overrides.items():
        command += ["-p", f"{key}:={value}"]
    log = log_dir / f"{name}.log"
    process = subprocess.Popen(command, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)
    return NodeProcess(name, process, log)


def stop(nodes: list[NodeProcess]) -> None:
    for node in nodes:
        if node.process.poll() is None:
            node.process.send_signal(signal.SIGINT)
    for node in nodes:
        try:
            node.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            node.process.kill()


def flat_coverage(category: str, seed: int, resolution: float, camera_height: float = 0.65) -> float:
    """C_max: the covered area seen by the camera of the garment's flattened pose (episodes)."""
    from medor_core.camera import PinholeCamera
    from medor_core.metrics import depth_coverage
    from medor_sim_bridge.camera_render import render
    from medor_sim_bridge.episodes import EpisodeParams, flattened_pose
    from medor_sim_bridge.garments import make_garment
    from medor_sim_bridge.world import WorldConfig, make_world

    garment = make_garment(category, seed, resolution)
    world = make_world(WorldConfig())
    world.load(garment)
    flat = flattened_pose(world, garment, EpisodeParams())
    world.close()
    camera = PinholeCamera.top_down(camera_height_m=camera_height)
    return depth_coverage(render(camera, flat, garment.faces).depth, camera.intrinsics, camera_height)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--category", default="Shirt")
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--actions", type=int, default=3)
    parser.add_argument("--initial-state-mode", default="random", choices=("random", "drop", "flat", "folded"))
    parser.add_argument("--candidates", type=int, default=500)
    parser.add_argument("--model", default="xpbd", choices=("xpbd", "gnn"))
    parser.add_argument("--checkpoint", default="")
    parser.add_argument("--dynamics-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="another dynamics_node parameter, e.g. dtype:=bfloat16 or compile:=true (repeatable)")
    parser.add_argument("--resolution", type=float, default=0.018, help="sim-mesh edge length, m")
    parser.add_argument("--move-steps", type=int, default=50)
    parser.add_argument("--settle-steps", type=int, default=30)
    parser.add_argument("--config", type=Path, default=REPO_CONFIG, help="folder of sim/dynamics/planner.yaml")
    parser.add_argument("--out", type=Path, default=Path("runs") / "graph")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds allowed for each action")
    args = parser.parse_args(argv)
    dynamics_params = {}
    for item in args.dynamics_param:
        name, separator, value = item.partition(":=")
        if not separator or not name:
            parser.error(f"--dynamics-param {item!r}: expected NAME:=VALUE")
        dynamics_params[name] = value
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    args.out.mkdir(parents=True, exist_ok=True)
    log_dir = Path(tempfile.mkdtemp(prefix="medor-graph-"))

    import rclpy
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import ExecutionStatus as ExecutionStatusMsg
    from medor_msgs.msg import PickPlace
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from medor_core import codecs
    from medor_core.depth_strip import write_depth_strip
    from medor_core.metrics import depth_coverage, normalized_improvement_flattening
    from medor_planner.planner_node import GOAL_QOS

    def coverage(frame) -> float:
        return depth_coverage(frame.depth, frame.intrinsics, 0.65)

    print(f"medor-graph: C_max of {args.category} seed {args.seed} ...", flush=True)
    coverage_max = flat_coverage(args.category, args.seed, args.resolution)
    nodes = [
        start("sim_node", "medor_sim_bridge.sim_node", args.config / "sim.yaml",
              {"category": args.category, "seed": args.seed, "initial_state_mode": args.initial_state_mode,
               "resolution": args.resolution, "move_steps": args.move_steps, "settle_steps": args.settle_steps},
              log_dir),
        start("dynamics_node", "medor_dynamics.dynamics_node", args.config / "dynamics.yaml",
              {"model": args.model, "checkpoint": args.checkpoint or '""', **dynamics_params}, log_dir),
    ]
    rclpy.init(args=sys.argv[:1])  # NAME:=VALUE arguments are for the nodes, not ROS remaps here
    node = rclpy.create_node("medor_graph")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    meshes, images, infos, statuses, goals = [], [], [], [], []
    node.create_subscription(ClothMeshMsg, "/sim/cloth_state", meshes.append, 10)
    node.create_subscription(Image, "/camera/depth/image_raw", images.append, 10)
    node.create_subscription(CameraInfo, "/camera/depth/camera_info", infos.append, 10)
    node.create_subscription(ExecutionStatusMsg, "/gripper/status",
                             lambda msg: statuses.append(codecs.execution_status_from_msg(msg)), 10)
    # transient local, as the planner publishes: a goal sent before this subscription matched the
    # planner's publisher still arrives (it was lost now and then when a plan took only seconds)
    node.create_subscription(PickPlace, "/medor/pick_place_goal", lambda msg: goals.append(codecs.pick_place_from_msg(msg)),
                             GOAL_QOS)

    def wait_for(condition, what: str) -> None:
        deadline = time.monotonic() + args.timeout
        while not condition():
            for n in nodes:
                if n.process.poll() is not None:
                    raise RuntimeError(f"{n.name} exited ({n.process.returncode}) while waiting for {what}:\n{n.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            executor.spin_once(timeout_sec=0.1)

    def observation_after(stamp_ns: int):
        wait_for(lambda: meshes and images and infos and codecs.stamp_from_msg(meshes[-1].header.stamp) > stamp_ns
                 and codecs.stamp_from_msg(images[-1].header.stamp) > stamp_ns, "a fresh frame")
        return codecs.cloth_mesh_from_msg(meshes[-1]), codecs.depth_from_image_msg(images[-1], infos[-1])

    try:
        mesh, frame = observation_after(-1)
        # the planner starts only now, so that this first frame is the state before any action
        nodes.append(start("planner_node", "medor_planner.planner_node", args.config / "planner.yaml",
                           {"mesh_topic": "/sim/cloth_state", "num_candidates": args.candidates,
                            "max_actions": args.actions}, log_dir))
        coverage_0 = coverage(frame)
        coverages, states = [], []
        frames, titles, actions = [frame], [f"start: C {coverage_0:.4f} m², C_max {coverage_max:.4f}"], []
        print(f"medor-graph: start: coverage {coverage_0:.4f} m^2, C_max {coverage_max:.4f} m^2", flush=True)
        for k in range(args.actions):
            wait_for(lambda: len([s for s in statuses if s.is_final]) > k, f"the end of action {k + 1}")
            final = [s for s in statuses if s.is_final][k]
            mesh, frame = observation_after(final.stamp_ns)
            value = coverage(frame)
            coverages.append(value)
            states.append(final.state.name.lower())
            ni = normalized_improvement_flattening(value, coverage_0, coverage_max)
            actions.append(next(g for g in goals if g.goal_id == final.goal_id))
            frames.append(frame)
            titles.append(f"after {k + 1}: C {value:.4f}, NI {ni:+.2f}")
            print(f"medor-graph: action {k + 1} {final.state.name.lower()}: coverage {value:.4f} m^2, NI {ni:+.3f}",
                  flush=True)
        strip = args.out / "graph.png"
        write_depth_strip(strip, frames, actions, titles,
                          "medor-graph: depth frames (red: the planner's next pick-and-place)")
        summary = {"category": args.category, "seed": args.seed, "coverage_0": coverage_0, "coverage_max": coverage_max,
                   "coverage": coverages, "states": states}
        (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(f"medor-graph: wrote {strip}; node logs in {log_dir}")
        return 0
    except RuntimeError as error:
        print(f"medor-graph: error: {error}", file=sys.stderr)
        return 1
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        stop(nodes)


if __name__ == "__main__":
    sys.exit(main())
