"""Record -> replay -> the same decisions: medor-graph records its run to a bag; replaying the bag's
camera and ground-truth meshes into a fresh planner_node (dry run, same seed) and dynamics_node gives
the decisions the recorded planner made."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from conftest import spin_until, stop_process

CANDIDATES = 100


def recorded_decisions(bag) -> list:
    """The DECIDED messages of /medor/decision in ``bag``, read with rosbags."""
    from medor_msgs.msg import PlannerDecision
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from medor_core import codecs
    from medor_core.types import DecisionState

    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == "/medor/decision"]
        decisions = [codecs.planner_decision_from_msg(deserialize_message(bytes(raw), PlannerDecision))
                     for _, _, raw in reader.messages(connections=connections)]
    return [d for d in decisions if d.state == DecisionState.DECIDED]


def test_replaying_a_recorded_graph_into_the_planner_reproduces_its_decisions(tmp_path, ros_context):
    import rclpy
    from medor_msgs.msg import PlannerDecision
    from rclpy.executors import SingleThreadedExecutor

    from medor_bringup.processes import start_node
    from medor_core import codecs, qos, topics

    run = subprocess.run([sys.executable, "-m", "medor_bringup.graph", "--category", "Sheet", "--seed", "1",
                          "--initial-state-mode", "folded", "--actions", "2", "--candidates", str(CANDIDATES),
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    recorded = recorded_decisions(tmp_path / "run" / "bag")
    assert [d.index for d in recorded] == [0, 1]

    node = rclpy.create_node("test_replay_decisions", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    replayed = []
    node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                             lambda m: replayed.append(codecs.planner_decision_from_msg(m)), qos.EVENT_QOS)
    dynamics = start_node("dynamics_node", {}, tmp_path)
    planner = start_node("planner_node", {"mesh_topic": topics.CLOTH_STATE_TOPIC, "num_candidates": CANDIDATES,
                                          "dry_run": True, "method": "oracle"}, tmp_path)
    inputs = (topics.CLOTH_STATE_TOPIC, topics.CAMERA_INFO_TOPIC, topics.CAMERA_POSE_TOPIC)
    try:
        listening = lambda: all(any(i.node_name == "planner_node"  # noqa: E731
                                    for i in node.get_subscriptions_info_by_topic(t)) for t in inputs)
        assert spin_until(executor, listening, 60.0), planner.tail()
        # The planner keeps only the newest mesh: were it not ready for the first replayed one (its own
        # client yet to find the rollouts service), the second, played 1 s later, would take its place
        # and every decision would shift by one. So the replay starts once the planner says it is ready,
        # and its publishers get 2 s to match the planner's subscriptions before the first message.
        assert spin_until(executor, lambda: "the dynamics service is available" in planner.log.read_text(), 60.0), \
            planner.tail() + dynamics.tail()
        replay = subprocess.Popen([sys.executable, "-m", "medor_bringup.replay", str(tmp_path / "run" / "bag"),
                                   "--topics", *inputs, "--start-delay", "2.0"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        spin_until(executor, lambda: len(replayed) >= 2 and replay.poll() is not None, 120.0)
        replay_output = stop_process(replay)
    finally:
        executor.shutdown()
        node.destroy_node()
        planner_output = stop_process(planner.process)
        stop_process(dynamics.process)
    assert len(replayed) >= 2, replay_output + planner_output
    for live, again in zip(recorded, replayed[:2]):
        assert again.stamp_ns == live.stamp_ns  # planned on the same mesh
        np.testing.assert_array_equal(again.action.pick, live.action.pick)
        np.testing.assert_array_equal(again.action.place, live.action.place)
        assert again.action.pick_vertex == live.action.pick_vertex
        assert again.action.predicted_reward == live.action.predicted_reward
