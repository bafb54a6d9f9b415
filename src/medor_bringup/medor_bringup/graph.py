"""``medor-graph``: start, watch and stop the node graph (one process per node, no launch system).

Starts the recorder (``medor-record`` into ``<out>/bag``, unless ``--no-record``), sim_node (its
first episode: a crumpled ``--category`` garment of ``--seed``; its episode saved to a state file
so that a restarted sim_node goes on with it), dynamics_node and, when a perception model of the
category is installed (perception.yaml's ``checkpoints.<category>``) and ``--oracle`` is not
given, perception_node; takes the first frame as the initial state, then starts planner_node on
/medor/mesh (MEDOR: the reconstruction from the depth frames) or on the ground-truth
/sim/cloth_state (oracle perception). It follows /medor/decision: after each finished decision it
takes the frame the pick-and-place result named and prints the coverage and the flattening
NI = (C_t - C_0) / (C_max - C_0). Coverage is the evaluation's (``medor_core.metrics.projected_area``
of the simulator's full mesh, /sim/cloth_state_full: the table area its triangles cover seen from
above); C_max is that of the same garment's flattened pose, computed here as the simulator does. Writes
a PNG strip of the depth frames with each chosen action (and, with perception, the reconstructed
planning mesh of each frame below it) and ``summary.json``, then stops every process. A node that dies, or a step that times out, stops the graph with its output shown.

The planner plans with the shipped configuration (planner.yaml, dynamics.yaml: per category its
dynamics model, candidates and flattening reward, ``flattening_models``); ``--model`` or
``--candidates`` give every category that model and count instead.

Usage: ``medor-graph [--category Shirt] [--seed 5] [--actions 3] [--candidates 500] [--model xpbd]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from medor_bringup.processes import NodeProcess, parse_node_params, start_node, start_program, stop_nodes
from medor_core.types import DYNAMICS_MODELS, finished_decisions

#: Topics the graph records, with their types: the recorder subscribes to them before any node starts
#: (with the graph's own QoS, medor_core.qos), so it misses nothing.
RECORDED_TOPICS = {
    "/camera/depth/image_raw": "sensor_msgs/msg/Image",
    "/camera/depth/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/depth/camera_pose": "geometry_msgs/msg/TransformStamped",
    "/sim/cloth_state": "medor_msgs/msg/ClothMesh",
    "/sim/cloth_state_full": "medor_msgs/msg/ClothMesh",
    "/medor/mesh": "medor_msgs/msg/ClothMesh",
    "/medor/mesh_raw": "medor_msgs/msg/ClothMesh",
    "/medor/decision": "medor_msgs/msg/PlannerDecision",
    "/medor/markers": "visualization_msgs/msg/MarkerArray",
}


def flat_coverage(category: str, seed: int, resolution: float, bending_stiffness: float | None = None,
                  bending_rigidity: float = 0.0) -> float:
    """C_max: the covered area seen by the camera of the garment's flattened pose (episodes), under
    sim_node's physics (``bending_stiffness``, None: the default; ``bending_rigidity``)."""
    from medor_core.metrics import projected_area
    from medor_sim_bridge.episodes import EpisodeParams, flattened_pose
    from medor_sim_bridge.garments import make_garment
    from medor_sim_bridge.world import DEFAULT_BENDING_STIFFNESS, WorldConfig, make_world

    garment = make_garment(category, seed, resolution)
    stiffness = DEFAULT_BENDING_STIFFNESS if bending_stiffness is None else bending_stiffness
    world = make_world(WorldConfig.with_bending("mujoco", stiffness, bending_rigidity))
    world.load(garment)
    flat = flattened_pose(world, garment, EpisodeParams())
    world.close()
    return projected_area(flat, garment.faces)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--category", default="Shirt")
    parser.add_argument("--seed", type=int, default=5)  # a crumpled start under the default physics (C_0 / C_max 0.54)
    parser.add_argument("--actions", type=int, default=3)
    parser.add_argument("--initial-state-mode", default="random", choices=("random", "drop", "flat", "folded"))
    parser.add_argument("--candidates", type=int,
                        help="candidates per decision (default: planner.yaml's, 500, or its per-category choice)")
    parser.add_argument("--model", choices=DYNAMICS_MODELS,
                        help="dynamics_node's model (default: dynamics.yaml's, xpbd, or planner.yaml's per-category "
                             "choice, flattening_models); with mujoco use --candidates in the tens (one simulation each)")
    parser.add_argument("--checkpoint", default="")
    parser.add_argument("--dynamics-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="another dynamics_node parameter, e.g. dtype:=bfloat16 or compile:=true (repeatable)")
    parser.add_argument("--sim-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="another sim_node parameter, e.g. idle_publish_hz:=1.0 (repeatable)")
    parser.add_argument("--perception-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="another perception_node parameter, e.g. finetune_iterations:=0 (repeatable)")
    parser.add_argument("--oracle", action="store_true",
                        help="plan on the simulator's ground-truth mesh, even where a perception model exists")
    parser.add_argument("--resolution", type=float, default=0.018, help="sim-mesh edge length, m")
    parser.add_argument("--move-steps", type=int, default=50)
    parser.add_argument("--settle-steps", type=int, default=30)
    parser.add_argument("--out", type=Path, default=Path("runs") / "graph")
    parser.add_argument("--no-record", action="store_true", help="do not record the graph's topics to <out>/bag")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds allowed for each action")
    args = parser.parse_args(argv)
    dynamics_params = parse_node_params(args.dynamics_param, parser, "--dynamics-param")
    sim_params = parse_node_params(args.sim_param, parser, "--sim-param")
    perception_params = parse_node_params(args.perception_param, parser, "--perception-param")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    args.out.mkdir(parents=True, exist_ok=True)
    log_dir = Path(tempfile.mkdtemp(prefix="medor-graph-"))

    import rclpy
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import PlannerDecision as PlannerDecisionMsg
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from medor_core import codecs
    from medor_core.depth_strip import write_depth_strip
    from medor_core.metrics import normalized_improvement_flattening, projected_area
    from medor_core.qos import DEPTH_IMAGE_QOS, EVENT_QOS, LATCHED_STATE_QOS
    from medor_core.topics import (
        CAMERA_INFO_TOPIC,
        CLOTH_FULL_TOPIC,
        CLOTH_STATE_TOPIC,
        DECISION_TOPIC,
        DEPTH_IMAGE_TOPIC,
        MESH_TOPIC,
    )
    from medor_core.types import CATEGORIES
    from medor_perception.perception_node import configured_checkpoint

    def coverage(full) -> float:
        return projected_area(full.positions, full.faces)

    model = None if args.oracle or args.category not in CATEGORIES else configured_checkpoint(args.category)
    perception = model is not None
    print(f"medor-graph: {'perception ' + str(model) if perception else 'oracle perception (the ground-truth mesh)'}"
          + ("" if perception or args.oracle else f": no perception model of {args.category} is installed"),
          flush=True)
    print(f"medor-graph: C_max of {args.category} seed {args.seed} ...", flush=True)
    physics = {}
    for name in ("bending_stiffness", "bending_rigidity"):
        try:
            if name in sim_params:
                physics[name] = float(sim_params[name])
        except ValueError:
            parser.error(f"--sim-param {name}:={sim_params[name]!r}: not a number")
    try:
        coverage_max = flat_coverage(args.category, args.seed, args.resolution, **physics)
    except ValueError as error:  # physics the world refuses
        parser.error(f"--sim-param: {error}")
    nodes: list[NodeProcess] = []
    bag = args.out / "bag"
    rclpy.init(args=sys.argv[:1])  # NAME:=VALUE arguments are for the nodes, not ROS remaps here
    node = rclpy.create_node("medor_graph")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if not args.no_record:
        shutil.rmtree(bag, ignore_errors=True)  # this run's own output replaces the last run's
        topics = [f"{topic}:{type_name}" for topic, type_name in RECORDED_TOPICS.items()]
        nodes.append(start_program("medor-record", [sys.executable, "-m", "medor_bringup.record", "--out", str(bag),
                                                    "--topics", *topics], log_dir))
        recording = lambda: all(any(info.node_name == "medor_record"  # noqa: E731
                                    for info in node.get_subscriptions_info_by_topic(topic))
                                for topic in RECORDED_TOPICS)
        deadline = time.monotonic() + 60.0
        while not recording() and nodes[0].process.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if not recording():
            stop_nodes(nodes)
            print(f"medor-graph: error: medor-record did not start:\n{nodes[0].tail()}", file=sys.stderr)
            return 1
    nodes += [
        start_node("sim_node", {"category": args.category, "seed": args.seed, "initial_state_mode": args.initial_state_mode,
                                "resolution": args.resolution, "move_steps": args.move_steps,
                                "settle_steps": args.settle_steps, "state_file": log_dir / "sim_state.npz",
                                **sim_params}, log_dir),
        start_node("dynamics_node", {**({"model": args.model} if args.model else {}),
                                     "checkpoint": args.checkpoint or '""',
                                     # the mujoco model runs sim_node's cloth
                                     **{f"mujoco_{name}": value for name, value in physics.items()},
                                     **dynamics_params}, log_dir),
    ]
    if perception:
        nodes.append(start_node("perception_node", {"category": args.category, **perception_params}, log_dir))
    meshes, images, infos, decisions, reconstructions = [], [], [], [], {}
    node.create_subscription(ClothMeshMsg, MESH_TOPIC,
                             lambda msg: reconstructions.__setitem__(codecs.stamp_from_msg(msg.header.stamp), msg),
                             LATCHED_STATE_QOS)
    node.create_subscription(ClothMeshMsg, CLOTH_FULL_TOPIC, meshes.append, LATCHED_STATE_QOS)
    node.create_subscription(Image, DEPTH_IMAGE_TOPIC, images.append, DEPTH_IMAGE_QOS)
    node.create_subscription(CameraInfo, CAMERA_INFO_TOPIC, infos.append, LATCHED_STATE_QOS)
    node.create_subscription(PlannerDecisionMsg, DECISION_TOPIC,
                             lambda msg: decisions.append(codecs.planner_decision_from_msg(msg)), EVENT_QOS)

    def wait_for(condition, what: str) -> None:
        deadline = time.monotonic() + args.timeout
        while not condition():
            for n in nodes:
                if n.exited():
                    raise RuntimeError(f"{n.name} exited ({n.process.returncode}) while waiting for {what}:\n{n.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            executor.spin_once(timeout_sec=0.1)

    def observation_at(stamp_ns: int):
        """The newest frame stamped at or after ``stamp_ns``: the full ground-truth mesh and the depth image."""
        wait_for(lambda: meshes and images and infos and codecs.stamp_from_msg(meshes[-1].header.stamp) >= stamp_ns
                 and codecs.stamp_from_msg(images[-1].header.stamp) >= stamp_ns, "a fresh frame")
        return codecs.cloth_mesh_from_msg(meshes[-1]), codecs.depth_from_image_msg(images[-1], infos[-1])

    def finished() -> list:
        return finished_decisions(decisions)

    def reconstruction_of(frame):
        """The perception mesh of ``frame`` (its stamp), or None when the graph runs without perception."""
        if not perception:
            return None
        wait_for(lambda: frame.stamp_ns in reconstructions, "the reconstruction of a frame")
        return codecs.cloth_mesh_from_msg(reconstructions[frame.stamp_ns])

    try:
        mesh, frame = observation_at(0)
        # the planner starts only now, so that this first frame is the state before any action
        planner = {"mesh_topic": MESH_TOPIC if perception else CLOTH_STATE_TOPIC, "max_actions": args.actions,
                   "method": "medor" if perception else "oracle"}
        if args.model or args.candidates:  # the graph's model and candidates for every category
            planner.update({"flattening_models": '""', **({"num_candidates": args.candidates} if args.candidates
                                                            else {})})
        nodes.append(start_node("planner_node", planner, log_dir))
        coverage_0 = coverage(mesh)
        coverages, states, timings = [], [], []
        frames, titles, actions = [frame], [f"start: C {coverage_0:.4f} m², C_max {coverage_max:.4f}"], []
        seen = []  # the reconstruction of each frame the planner planned on
        print(f"medor-graph: start: coverage {coverage_0:.4f} m^2, C_max {coverage_max:.4f} m^2"
              + ("" if coverage_max > coverage_0 else " (the start covers C_max already: NI is undefined)"), flush=True)
        for k in range(args.actions):
            wait_for(lambda: len(finished()) > k, f"the end of action {k + 1}")
            decision = finished()[k]
            mesh, frame = observation_at(decision.first_frame_stamp_ns or decision.stamp_ns + 1)
            value = coverage(mesh)
            coverages.append(value)
            states.append(decision.state.name.lower())
            timings.append({"sampling_s": decision.sampling_s, "rollouts_s": decision.rollouts_s,
                            "scoring_s": decision.scoring_s, "execution_s": decision.execution_s})
            # a start covering C_max already (a random drop that stayed open) has no NI
            ni = normalized_improvement_flattening(value, coverage_0, coverage_max) if coverage_max > coverage_0 \
                else float("nan")
            actions.append(decision.action)
            frames.append(frame)
            titles.append(f"after {k + 1}: C {value:.4f}, NI {ni:+.2f}")
            seen.append(reconstruction_of(frames[-2]))
            print(f"medor-graph: action {k + 1} {states[-1]}: coverage {value:.4f} m^2, NI {ni:+.3f} "
                  f"(rollouts {decision.rollouts_s:.1f} s, execution {decision.execution_s:.1f} s)", flush=True)
        strip = args.out / "graph.png"
        if perception:
            seen.append(reconstruction_of(frames[-1]))
        write_depth_strip(strip, frames, actions, titles,
                          "medor-graph: depth frames (red: the planner's next pick-and-place)"
                          + ("; below: the reconstructed planning mesh (red: occluded vertices)" if perception else ""),
                          meshes=seen if perception else None)
        summary = {"category": args.category, "seed": args.seed, "perception": str(model) if perception else "oracle",
                   "coverage_0": coverage_0, "coverage_max": coverage_max,
                   "coverage": coverages, "states": states, "timings": timings,
                   "bag": None if args.no_record else str(bag)}
        (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(f"medor-graph: wrote {strip}" + ("" if args.no_record else f" and the bag {bag}")
              + f"; node logs in {log_dir}")
        return 0
    except RuntimeError as error:
        print(f"medor-graph: error: {error}", file=sys.stderr)
        return 1
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        stop_nodes([n for n in nodes if n.name != "medor-record"])
        stop_nodes([n for n in nodes if n.name == "medor-record"])  # last: it has seen everything


if __name__ == "__main__":
    sys.exit(main())
