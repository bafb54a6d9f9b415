"""sim_node in its own process: reset, a depth frame, a valid and an invalid goal over DDS."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, spin_until, stop_process

PARAMS = ["category:=Skirt", "seed:=3", "resolution:=0.03", "initial_state_mode:=flat", "move_steps:=20",
          "settle_steps:=5", "image_width:=64", "image_height:=64", "idle_publish_hz:=2.0"]


@pytest.fixture
def sim_process():
    command = [sys.executable, "-m", "medor_sim_bridge.sim_node", "--ros-args",
               "--params-file", str(REPO_ROOT / "config" / "sim.yaml")]
    for param in PARAMS:
        command += ["-p", param]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield process
    stop_process(process)



def test_sim_node_resets_publishes_and_executes_goals(sim_process, ros_context):
    import rclpy
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import ExecutionStatus as ExecutionStatusMsg
    from medor_msgs.msg import PickPlace
    from medor_msgs.srv import ResetEpisode
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from medor_core import codecs
    from medor_core.types import EpisodeRequest, ExecutionState, PickPlaceAction

    node = rclpy.create_node("test_sim_node", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    images, infos, meshes, statuses = [], [], [], []
    node.create_subscription(Image, "/camera/depth/image_raw", images.append, 10)
    node.create_subscription(CameraInfo, "/camera/depth/camera_info", infos.append, 10)
    node.create_subscription(ClothMeshMsg, "/sim/cloth_state", meshes.append, 10)
    node.create_subscription(ExecutionStatusMsg, "/gripper/status",
                             lambda msg: statuses.append(codecs.execution_status_from_msg(msg)), 10)
    goals = node.create_publisher(PickPlace, "/medor/pick_place_goal", 10)
    try:
        reset = node.create_client(ResetEpisode, "/sim/reset")
        assert reset.wait_for_service(timeout_sec=60.0), sim_process.stdout.read() if sim_process.poll() else ""
        future = reset.call_async(codecs.episode_request_to_msg(
            EpisodeRequest(category="Skirt", seed=4, initial_state_mode="flat")))
        assert spin_until(executor, future.done, 120.0)
        result = codecs.episode_result_from_response(future.result())
        assert result.success, result.message
        assert result.initial_mesh.category == "Skirt" and result.initial_mesh.num_vertices > 20

        images.clear()
        assert spin_until(executor, lambda: images and infos and meshes, 30.0)
        frame = codecs.depth_from_image_msg(images[-1], infos[-1])
        assert frame.depth.shape == (64, 64) and np.nanmin(frame.depth) < 0.64  # the cloth is above the table
        mesh = codecs.cloth_mesh_from_msg(meshes[-1])
        assert mesh.source == "sim_ground_truth" and mesh.visibility.any()

        pick = mesh.positions[int(np.argmax(mesh.positions[:, 0]))]
        good = PickPlaceAction(pick=pick, place=pick + [-0.05, 0.0, 0.03], goal_id="good")
        goals.publish(codecs.pick_place_to_msg(good))
        assert spin_until(executor, lambda: any(s.goal_id == "good" and s.is_final for s in statuses), 120.0)
        states = [s.state for s in statuses if s.goal_id == "good"]
        assert states == [ExecutionState.ACCEPTED, ExecutionState.EXECUTING, ExecutionState.SUCCEEDED], statuses

        outside = PickPlaceAction(pick=np.array([0.5, 0.0, 0.0]), place=np.zeros(3), goal_id="outside")
        goals.publish(codecs.pick_place_to_msg(outside))
        malformed = codecs.pick_place_to_msg(PickPlaceAction(pick=pick, place=pick, goal_id="nan"))
        malformed.place.x = math.nan
        goals.publish(malformed)
        assert spin_until(executor, lambda: {"outside", "nan"} <= {s.goal_id for s in statuses if s.is_final}, 30.0), (
            statuses, stop_process(sim_process))
        final = {s.goal_id: s for s in statuses if s.is_final}
        assert final["outside"].state == ExecutionState.REJECTED and "outside" in final["outside"].reason
        assert final["nan"].state == ExecutionState.REJECTED and "malformed" in final["nan"].reason
        assert sim_process.poll() is None, "sim_node died"
    finally:
        executor.shutdown()
        node.destroy_node()

