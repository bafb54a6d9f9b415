"""planner_node in its own process: it plans on the meshes it is sent, logs a dynamics service that
does not answer in time, and plans again when a goal hears nothing from the gripper."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import pytest

from conftest import REPO_ROOT, spin_until, stop_process


def start_planner(overrides: dict) -> subprocess.Popen:
    command = [sys.executable, "-m", "medor_planner.planner_node", "--ros-args", "--params-file",
               str(REPO_ROOT / "config" / "planner.yaml"), "-p", "mesh_topic:=/test/mesh", "-p", "num_candidates:=20"]
    for key, value in overrides.items():
        command += ["-p", f"{key}:={value}"]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture
def harness(ros_context):
    """A node that feeds camera info and a resting test sheet every 0.5 s (as the simulator would)
    and records the planner's goals and /rosout lines."""
    import rclpy
    from medor_msgs.msg import ClothMesh, PickPlace
    from rcl_interfaces.msg import Log
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo

    from medor_core import codecs
    from medor_core.camera import PinholeCamera
    from medor_planner.planner_node import GOAL_QOS
    from test_xpbd import flat_sheet

    node = rclpy.create_node("test_planner_node", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    goals, logs = [], []
    node.create_subscription(PickPlace, "/medor/pick_place_goal", goals.append, GOAL_QOS)
    node.create_subscription(Log, "/rosout", lambda msg: logs.append(msg.msg), 100)
    mesh_pub = node.create_publisher(ClothMesh, "/test/mesh", 1)
    info_pub = node.create_publisher(CameraInfo, "/camera/depth/camera_info", 1)
    sheet = flat_sheet(6, 0.1)
    camera = PinholeCamera.top_down(200, 200, 45.0, 0.65)

    def feed():
        stamp = node.get_clock().now().nanoseconds
        info_pub.publish(codecs.camera_info_to_msg(camera.intrinsics, "camera_depth_optical_frame", stamp))
        mesh_pub.publish(codecs.cloth_mesh_to_msg(dataclasses.replace(sheet, stamp_ns=stamp)))

    node.create_timer(0.5, feed)
    yield node, executor, goals, logs
    executor.shutdown()
    node.destroy_node()


def test_a_goal_without_gripper_status_is_logged_and_planned_again(harness):
    node, executor, goals, logs = harness
    process = start_planner({"in_process": True, "gripper_timeout_s": 2.0})
    try:
        spin_until(executor, lambda: len(goals) >= 2 or process.poll() is not None, 90.0)
    finally:
        output = stop_process(process)
    assert len(goals) >= 2, output
    assert goals[0].goal_id != goals[1].goal_id
    assert any("no /gripper/status for 2.0 s" in line for line in logs), output


def test_a_dynamics_service_that_does_not_answer_in_time_is_logged(harness):
    from medor_msgs.srv import PredictRollouts

    node, executor, goals, logs = harness
    calls = []

    def late(request, response):
        calls.append(time.monotonic())
        time.sleep(2.0)  # the planner waits 1 s
        response.success, response.error = False, "too late"
        return response

    node.create_service(PredictRollouts, "/medor/predict_rollouts", late)
    process = start_planner({"in_process": False, "service_timeout_s": 1.0})
    try:
        said = lambda: any("did not answer within 1.0 s" in line for line in logs)  # noqa: E731
        spin_until(executor, lambda: (said() and len(calls) >= 2) or process.poll() is not None, 90.0)
    finally:
        output = stop_process(process)
    assert said(), output
    assert len(calls) >= 2, "the planner did not plan again after the time-out"
    assert not goals, "a goal without rollouts"
