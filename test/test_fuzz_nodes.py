"""Each node in its own process survives random and hand-made malformed messages and requests, says why
it dropped or refused them, and still answers the next valid one."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import time

import numpy as np
import pytest

from conftest import call_until_answered, spin_until, stop_process

RNG_SEED = 20261216
FLOATS = np.array([0.0, -0.0, 1e-30, 0.1, -0.3, 5.0, 20.0, 1e30, 3.4e38, -3.4e38, np.nan, np.inf, -np.inf])


def weird_floats(rng: np.random.Generator, n: int) -> np.ndarray:
    """n float32 values, half of them drawn from the edge cases above."""
    values = rng.uniform(-1.0, 1.0, n)
    edge = rng.random(n) < 0.5
    values[edge] = rng.choice(FLOATS, edge.sum())
    return values.astype(np.float32)


def weird_count(rng: np.random.Generator) -> int:
    return int(rng.choice([0, 1, 2, 3, 7, 100, 5000, 2**31 - 1, 2**32 - 1]))


def start(name: str, overrides: dict) -> subprocess.Popen:
    from medor_bringup.processes import node_command

    return subprocess.Popen(node_command(name, overrides), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def make_node(context, name: str):
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    node = rclpy.create_node(name, context=context)
    executor = MultiThreadedExecutor(num_threads=4, context=context)
    executor.add_node(node)
    return node, executor


def wait(executor, future, what: str = "", timeout: float = 60.0):
    assert spin_until(executor, future.done, timeout), f"no answer {what}".strip()
    return future.result()


def test_dynamics_node_survives_malformed_requests_and_answers_the_next_valid_one(ros_context):
    from medor_msgs.srv import PredictRollouts

    from medor_core import codecs
    from medor_core.types import RolloutRequest
    from test_xpbd import flat_sheet

    rng = np.random.default_rng(RNG_SEED)
    process = start("dynamics_node", {"pull_steps": 2, "settle_steps": 1})
    node, executor = make_node(ros_context, "fuzz_dynamics")
    i = -1  # the last request sent, for the failure's message
    try:
        client = node.create_client(PredictRollouts, "/medor/predict_rollouts")
        assert call_until_answered(executor, client, PredictRollouts.Request) is not None, "the service never answered"
        sheet = flat_sheet(4, 0.1)
        refused = 0
        for i in range(120):
            msg = codecs.rollout_request_to_msg(RolloutRequest(mesh=sheet, picks=sheet.positions[:2],
                                                               places=sheet.positions[:2] + 0.02))
            field = i % 6
            if field == 0:
                msg.num_actions = weird_count(rng)
            elif field == 1:
                msg.picks = weird_floats(rng, int(rng.integers(0, 12)))
            elif field == 2:
                msg.mesh.num_vertices = weird_count(rng)
            elif field == 3:
                msg.mesh.positions = weird_floats(rng, 48)
            elif field == 4:
                msg.num_pull_steps, msg.num_settle_steps = weird_count(rng), weird_count(rng)
            else:
                msg.mesh.faces = rng.integers(0, 2**32 - 1, int(rng.integers(0, 10)), dtype=np.uint32)
                msg.pick_vertices = rng.integers(-5, 40, 2, dtype=np.int32)
            response = wait(executor, client.call_async(msg), f"request {i}")
            refused += not response.success
            assert response.success or response.error
        valid = RolloutRequest(mesh=sheet, picks=sheet.positions[:3], places=sheet.positions[:3] + 0.02)
        result = codecs.rollout_result_from_response(wait(executor, client.call_async(
            codecs.rollout_request_to_msg(valid))))
        assert result.final_positions.shape == (3, 16, 3)
        assert process.poll() is None
    finally:
        executor.shutdown()
        node.destroy_node()
        output = stop_process(process)
        print(f"dynamics_node's output (the last request sent: {i}):\n{output}")  # shown if the test fails
    assert refused >= 100, refused
    assert "refused a PredictRollouts request" in output


def test_sim_node_survives_malformed_goals_resets_and_a_burst_and_answers_the_next_valid_one(ros_context):
    from medor_msgs.action import PickPlace
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.srv import ResetEpisode
    from rclpy.action import ActionClient

    from medor_core import codecs, qos, topics
    from medor_core.types import EpisodeRequest, PickPlaceAction, PickPlaceOutcome

    rng = np.random.default_rng(RNG_SEED)
    process = start("sim_node", {"category": "Sheet", "resolution": 0.03, "initial_state_mode": "flat",
                                 "move_steps": 10, "settle_steps": 2, "image_width": 48, "image_height": 48})
    node, executor = make_node(ros_context, "fuzz_sim")
    meshes = []
    node.create_subscription(ClothMeshMsg, topics.CLOTH_STATE_TOPIC, meshes.append, qos.LATCHED_STATE_QOS)
    client = ActionClient(node, PickPlace, topics.PICK_PLACE_ACTION, goal_service_qos_profile=qos.GOAL_SERVICE_QOS)
    reset = node.create_client(ResetEpisode, topics.RESET_SERVICE)
    try:
        assert client.wait_for_server(timeout_sec=60.0)
        assert call_until_answered(executor, reset, lambda: ResetEpisode.Request(category="Sock")) is not None
        outcomes = []
        for i in range(40):
            goal = codecs.pick_place_goal_to_msg(PickPlaceAction(pick=np.zeros(3), place=np.zeros(3)))
            goal.pick.x, goal.pick.y, goal.pick.z, goal.place.x, goal.place.y, goal.place.z = map(
                float, weird_floats(rng, 6))
            goal.header.frame_id = str(rng.choice(["world", "", "map", "world "]))
            goal.pick_vertex = int(rng.integers(-2**31, 2**31 - 1))
            goal.predicted_reward = float(weird_floats(rng, 1)[0])
            handle = wait(executor, client.send_goal_async(goal))
            if handle.accepted:
                result = codecs.pick_place_result_from_msg(wait(executor, handle.get_result_async()).result)
                outcomes.append(result.outcome)
        assert outcomes.count(PickPlaceOutcome.INVALID_GOAL) >= 20, outcomes
        for request in [ResetEpisode.Request(category="Sock"), ResetEpisode.Request(seed=2**32),
                        ResetEpisode.Request(seed=2**64 - 1), ResetEpisode.Request(task="folding"),
                        ResetEpisode.Request(task="flattening", initial_state_mode="juggle"),
                        ResetEpisode.Request(task="flattening", initial_state_mode="test_set",
                                             test_state_index=2**64 - 1)]:
            response = wait(executor, reset.call_async(request))
            assert not response.success and response.message, response
        # a burst of goals, back to back: every one is answered (accepted or rejected), none is dropped
        pick = codecs.cloth_mesh_from_msg(meshes[-1]).positions[0]
        burst = [client.send_goal_async(codecs.pick_place_goal_to_msg(PickPlaceAction(pick=pick, place=pick)))
                 for _ in range(60)]
        assert spin_until(executor, lambda: all(f.done() for f in burst), 60.0), sum(f.done() for f in burst)
        accepted = [f.result() for f in burst if f.result().accepted]
        assert 1 <= len(accepted) < 60
        for handle in accepted:
            wait(executor, handle.get_result_async())
        # and the next valid reset and goal work
        response = wait(executor, reset.call_async(codecs.episode_request_to_msg(
            EpisodeRequest(category="Sheet", seed=1, initial_state_mode="flat"))))
        assert response.success, response.message
        assert spin_until(executor, lambda: codecs.cloth_mesh_from_msg(meshes[-1]).num_vertices > 0, 10.0)
        pick = codecs.cloth_mesh_from_msg(meshes[-1]).positions[0]
        handle = wait(executor, client.send_goal_async(codecs.pick_place_goal_to_msg(
            PickPlaceAction(pick=pick, place=pick + [0.03, 0.0, 0.02]))))
        result = codecs.pick_place_result_from_msg(wait(executor, handle.get_result_async()).result)
        assert result.outcome == PickPlaceOutcome.SUCCEEDED, result
        assert process.poll() is None
    finally:
        client.destroy()
        executor.shutdown()
        node.destroy_node()
        output = stop_process(process)
    assert "invalid_goal" in output and "malformed reset request" in output


def random_mesh_msg(rng: np.random.Generator):
    """A ClothMesh message with random, mostly inconsistent fields."""
    from medor_msgs.msg import ClothMesh as ClothMeshMsg

    msg = ClothMeshMsg()
    msg.header.frame_id = str(rng.choice(["world", "", "map"]))
    msg.num_vertices = weird_count(rng) if rng.random() < 0.5 else int(rng.integers(0, 30))
    n = int(rng.integers(0, 40))
    msg.positions = weird_floats(rng, 3 * n) if rng.random() < 0.5 else rng.uniform(-0.2, 0.2, 3 * n).astype(np.float32)
    msg.faces = rng.integers(0, max(n, 1) + 3, 3 * int(rng.integers(0, 20)), dtype=np.uint32)
    if rng.random() < 0.3:
        msg.visibility = rng.integers(0, 3, n, dtype=np.uint8)
    if rng.random() < 0.3:
        msg.canonical_coords = weird_floats(rng, 3 * n)
    msg.category = str(rng.choice(["", "Shirt", "Sock"]))
    return msg


def test_planner_node_survives_malformed_meshes_cameras_and_rollout_answers_and_plans_on_the_next_valid_mesh(
        ros_context):
    from geometry_msgs.msg import TransformStamped
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import PlannerDecision
    from medor_msgs.srv import PredictRollouts
    from sensor_msgs.msg import CameraInfo

    from medor_core import codecs, qos, topics
    from medor_core.camera import PinholeCamera
    from medor_core.types import CameraPose, ClothMesh, DecisionState, RolloutResult
    from test_xpbd import flat_sheet

    rng = np.random.default_rng(RNG_SEED)
    node, executor = make_node(ros_context, "fuzz_planner")
    decisions, requests = [], []
    node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                             lambda m: decisions.append(codecs.planner_decision_from_msg(m)), qos.EVENT_QOS)
    answers = []  # malformed answers to give, in order; then good ones

    def serve(request, response):
        requests.append(request)
        k, n = request.num_actions, request.mesh.num_vertices
        if answers:
            return answers.pop(0)(k, n, response)
        finals = np.repeat(np.asarray(request.mesh.positions, np.float32).reshape(1, n, 3), k, axis=0)
        return codecs.rollout_result_to_response(RolloutResult(finals), response)

    def shaped(k_out, n_out, fill=0.0):
        def answer(_k, _n, response):
            response.success, response.num_actions, response.num_vertices = True, k_out, n_out
            response.final_positions = np.full(k_out * n_out * 3, fill, np.float32)
            return response
        return answer

    answers += [shaped(0, 16), lambda k, n, r: shaped(k, 0)(k, n, r), lambda k, n, r: shaped(k + 5, n)(k, n, r),
                lambda k, n, r: shaped(k, n, math.nan)(k, n, r), lambda k, n, r: shaped(k, n + 1)(k, n, r)]
    for _ in range(10):  # random lengths and sizes
        sizes = (weird_count(rng), weird_count(rng) % 100, int(rng.integers(0, 500)))

        def random_answer(_k, _n, response, sizes=sizes):
            response.success, response.num_actions, response.num_vertices = True, sizes[0], sizes[1]
            response.final_positions = weird_floats(rng, sizes[2])
            return response
        answers.append(random_answer)
    node.create_service(PredictRollouts, topics.PREDICT_ROLLOUTS_SERVICE, serve)
    mesh_pub = node.create_publisher(ClothMeshMsg, "/fuzz/mesh", qos.LATCHED_STATE_QOS)
    info_pub = node.create_publisher(CameraInfo, topics.CAMERA_INFO_TOPIC, qos.LATCHED_STATE_QOS)
    pose_pub = node.create_publisher(TransformStamped, topics.CAMERA_POSE_TOPIC, qos.LATCHED_STATE_QOS)
    process = start("planner_node", {"mesh_topic": "/fuzz/mesh", "num_candidates": 10, "dry_run": True,
                                     "retry_delay_s": 0.0, "max_failures": 0})  # 15 bad answers in a row: keep going
    camera = PinholeCamera.top_down()
    sheet = flat_sheet(4, 0.1)
    try:
        subscribed = lambda: min(p.get_subscription_count() for p in (mesh_pub, info_pub, pose_pub)) > 0  # noqa: E731
        assert spin_until(executor, subscribed, 60.0), stop_process(process)
        for i in range(10):  # malformed camera infos and poses
            info = codecs.camera_info_to_msg(camera.intrinsics)
            info.k = weird_floats(rng, 9).astype(np.float64).tolist()
            info.width = int(rng.choice([0, 200, 2**32 - 1]))
            info_pub.publish(info)
            pose = codecs.camera_pose_to_msg(CameraPose(camera.world_from_camera))
            pose.transform.rotation.x, pose.transform.rotation.w = map(float, weird_floats(rng, 2))
            pose.header.frame_id = str(rng.choice(["world", "map"]))
            pose_pub.publish(pose)
            spin_until(executor, lambda: False, 0.05)
        info_pub.publish(codecs.camera_info_to_msg(camera.intrinsics))
        pose_pub.publish(codecs.camera_pose_to_msg(CameraPose(camera.world_from_camera)))
        hand_made = [
            dataclasses.replace(sheet, positions=sheet.positions + [0.0, 0.0, 0.7]),  # above the camera
            dataclasses.replace(sheet, positions=sheet.positions * 1e30),
            dataclasses.replace(sheet, positions=np.vstack([sheet.positions[:-1], [[15.0, 0.0, 0.0]]])),
            dataclasses.replace(sheet, positions=np.vstack([sheet.positions[:-1], [[3.4e38, 0.0, 0.0]]])),
            ClothMesh(positions=np.zeros((0, 3)), faces=np.zeros((0, 3))),
        ]
        for mesh in hand_made:
            mesh_pub.publish(codecs.cloth_mesh_to_msg(mesh))
            spin_until(executor, lambda: False, 0.1)
        for _ in range(80):
            mesh_pub.publish(random_mesh_msg(rng))
            spin_until(executor, lambda: False, 0.02)
        assert process.poll() is None, stop_process(process)
        # valid meshes now: the malformed answers are dropped one by one, then a decision comes
        deadline = time.monotonic() + 120.0
        while not decisions and time.monotonic() < deadline and process.poll() is None:
            stamp = node.get_clock().now().nanoseconds
            mesh_pub.publish(codecs.cloth_mesh_to_msg(dataclasses.replace(sheet, stamp_ns=stamp)))
            spin_until(executor, lambda: bool(decisions), 0.5)
        assert decisions and decisions[0].state == DecisionState.NOT_SENT, stop_process(process)
        assert not answers, f"{len(answers)} malformed answers were never asked for"
        assert process.poll() is None
    finally:
        executor.shutdown()
        node.destroy_node()
        output = stop_process(process)
    assert "dropped a mesh" in output and "rollouts failed" in output and "dropped a CameraInfo" in output


def test_planner_node_publishes_a_failed_decision_after_max_failures_bad_answers_and_stops_asking(ros_context):
    from geometry_msgs.msg import TransformStamped
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import PlannerDecision
    from medor_msgs.srv import PredictRollouts
    from sensor_msgs.msg import CameraInfo

    from medor_core import codecs, qos, topics
    from medor_core.camera import PinholeCamera
    from medor_core.types import CameraPose, DecisionState
    from test_xpbd import flat_sheet

    node, executor = make_node(ros_context, "fuzz_planner_failures")
    decisions, requests = [], []
    node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                             lambda m: decisions.append(codecs.planner_decision_from_msg(m)), qos.EVENT_QOS)

    def serve(request, response):  # a dynamics service whose model breaks on this mesh: every answer wrong
        requests.append(request)
        response.success, response.num_actions, response.num_vertices = True, 0, request.mesh.num_vertices
        return response

    node.create_service(PredictRollouts, topics.PREDICT_ROLLOUTS_SERVICE, serve)
    mesh_pub = node.create_publisher(ClothMeshMsg, "/fuzz/mesh", qos.LATCHED_STATE_QOS)
    info_pub = node.create_publisher(CameraInfo, topics.CAMERA_INFO_TOPIC, qos.LATCHED_STATE_QOS)
    pose_pub = node.create_publisher(TransformStamped, topics.CAMERA_POSE_TOPIC, qos.LATCHED_STATE_QOS)
    process = start("planner_node", {"mesh_topic": "/fuzz/mesh", "num_candidates": 10, "dry_run": True,
                                     "retry_delay_s": 0.0, "max_failures": 3})
    camera = PinholeCamera.top_down()
    try:
        subscribed = lambda: min(p.get_subscription_count() for p in (mesh_pub, info_pub, pose_pub)) > 0  # noqa: E731
        assert spin_until(executor, subscribed, 60.0), stop_process(process)
        info_pub.publish(codecs.camera_info_to_msg(camera.intrinsics))
        pose_pub.publish(codecs.camera_pose_to_msg(CameraPose(camera.world_from_camera)))
        mesh_pub.publish(codecs.cloth_mesh_to_msg(flat_sheet(4, 0.1)))
        assert spin_until(executor, lambda: bool(decisions), 60.0), stop_process(process)
        spin_until(executor, lambda: False, 1.0)  # no more requests come
        [failed] = decisions
        assert failed.state == DecisionState.FAILED and len(requests) == 3
        assert failed.reason.startswith("3 decisions in a row failed, the last: rollouts failed: final_positions")
        assert process.poll() is None
    finally:
        executor.shutdown()
        node.destroy_node()
        output = stop_process(process)
    assert "decision 0: failed" in output and "Planning stopped" in output


@pytest.mark.parametrize("name, overrides", [
    ("sim_node", {"category": "Sheet", "resolution": 0.03, "initial_state_mode": "flat"}),
    ("dynamics_node", {}),
    ("planner_node", {"mesh_topic": "/nobody", "dry_run": True}),
])
def test_sigterm_ends_each_node_cleanly_leaving_no_child_behind(name, overrides, ros_context):
    import os
    import signal

    from medor_core.topics import DYNAMICS_HEARTBEAT_TOPIC, PICK_PLACE_HEARTBEAT_TOPIC

    process = start(name, overrides)
    node, executor = make_node(ros_context, "sigterm_watch")
    try:
        if name == "planner_node":
            time.sleep(8.0)  # no heartbeat: give it time to start its worker and executor
        else:
            from medor_core.heartbeat import PeerWatch

            watch = PeerWatch(node, PICK_PLACE_HEARTBEAT_TOPIC if name == "sim_node" else DYNAMICS_HEARTBEAT_TOPIC)
            assert spin_until(executor, lambda: watch.alive, 60.0), stop_process(process)
        children = [int(pid) for task in os.listdir(f"/proc/{process.pid}/task")
                    for pid in open(f"/proc/{process.pid}/task/{task}/children").read().split()]
        threads = len(os.listdir(f"/proc/{process.pid}/task"))
        process.send_signal(signal.SIGTERM)
        output = process.communicate(timeout=60)[0]  # 5 s alone; over 20 s once with two evaluations beside CI
    finally:
        executor.shutdown()
        node.destroy_node()
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert threads > 1  # it had its DDS and executor threads (the worker starts with a first job), and they ended with it
    for child in children:
        assert not os.path.exists(f"/proc/{child}"), f"child {child} of {name} outlived it"
    assert "Traceback" not in output, output
