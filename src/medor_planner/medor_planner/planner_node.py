"""planner_node: random-shooting pick-and-place planning over predicted mesh rollouts.

Subscribes the mesh (``mesh_topic``: /medor/mesh from perception, or /sim/cloth_state for oracle
perception) and /camera/depth/camera_info; for a mesh newer than the last finished goal it samples
``num_candidates`` actions + a no-op, asks /medor/predict_rollouts for their final meshes (or runs
the rollout engine in-process when ``in_process`` is true), publishes the best on
/medor/pick_place_goal with RViz markers on /medor/markers (the pick-place arrow, the predicted
final mesh), and waits for its final /gripper/status before planning again. A dynamics service
that does not answer within ``service_timeout_s``, or a goal that hears no /gripper/status for
``gripper_timeout_s``, is logged as an error and planning restarts on the next mesh.

Run: ``python -m medor_planner.planner_node --ros-args --params-file config/planner.yaml``
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import rclpy
from geometry_msgs.msg import Point
from medor_msgs.msg import ClothMesh as ClothMeshMsg
from medor_msgs.msg import ExecutionStatus as ExecutionStatusMsg
from medor_msgs.msg import PickPlace
from medor_msgs.srv import PredictRollouts
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import CameraInfo
from visualization_msgs.msg import Marker, MarkerArray

from medor_core import codecs
from medor_core.camera import PinholeCamera, top_down_pose
from medor_core.types import InvalidDataError
from medor_planner.planner import Plan, PlannerConfig, best_plan, rollout_request
from medor_planner.sampler import SamplerConfig, sample_actions

#: QoS of /medor/pick_place_goal: the last 10 goals, kept for subscribers that match late.
GOAL_QOS = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)

_PARAMETERS = {
    "mesh_topic": ("/medor/mesh", "mesh to plan on: /medor/mesh, or /sim/cloth_state for oracle perception"),
    "task": ("flattening", "flattening or canonicalization"),
    "num_candidates": (500, "sampled actions per decision (paper: 500), plus a no-op"),
    "seed": (0, "seed of the action sampler"),
    "in_process": (False, "run the rollout engine in this process instead of calling the dynamics service"),
    "model": ("xpbd", "in-process model: xpbd or gnn"),
    "checkpoint": ("", "in-process gnn checkpoint"),
    "service_timeout_s": (120.0, "give up on a dynamics answer after this long"),
    "gripper_timeout_s": (300.0, "plan again when a goal has had no /gripper/status for this long"),
    "camera_height": (0.65, "camera height above the table, m (the optical frame looks straight down)"),
    "max_actions": (0, "stop planning after this many goals (0 = never)"),
}

IDLE, WAITING_DYNAMICS, WAITING_GRIPPER, DONE = "idle", "waiting for dynamics", "waiting for the gripper", "done"


class PlannerNode(Node):
    def __init__(self):
        super().__init__("planner_node")
        for name, (default, description) in _PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=description))
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        self.config = PlannerConfig(task=value("task"), sampler=SamplerConfig(num_candidates=value("num_candidates")))
        self.rng = np.random.default_rng(value("seed"))
        self.timeout = value("service_timeout_s")
        self.gripper_timeout = value("gripper_timeout_s")
        self.max_actions = value("max_actions")
        self.camera_height = value("camera_height")
        self.local_predict = None
        if value("in_process"):
            from medor_dynamics.predictor import RolloutPredictor, make_model

            self.local_predict = RolloutPredictor(make_model(value("model"), value("checkpoint")))
        self.camera: PinholeCamera | None = None
        self.state, self.pending, self.goal_id = IDLE, None, ""
        self.actions_sent, self.ready_after_ns = 0, 0
        self.goal_heard_at = 0.0  # monotonic time of the goal, or of its latest status
        self.create_subscription(ClothMeshMsg, value("mesh_topic"), self.on_mesh, 1)
        self.create_subscription(CameraInfo, "/camera/depth/camera_info", self.on_camera_info, 1)
        self.create_subscription(ExecutionStatusMsg, "/gripper/status", self.on_status, 10)
        # transient local: a watcher or recorder that matches late still gets the last goals (the
        # executor subscribes volatile, so it never runs an old goal again)
        self.goal_pub = self.create_publisher(PickPlace, "/medor/pick_place_goal", GOAL_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, "/medor/markers", 10)
        self.dynamics = self.create_client(PredictRollouts, "/medor/predict_rollouts")
        self.create_timer(0.5, self.check_timeout)
        self.get_logger().info(f"planning {self.config.task} on {value('mesh_topic')} with "
                               f"{self.config.sampler.num_candidates} candidates")

    def on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self.camera = PinholeCamera(codecs.intrinsics_from_camera_info(msg), top_down_pose(self.camera_height))
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a CameraInfo: {error}")

    def on_mesh(self, msg: ClothMeshMsg) -> None:
        if self.state != IDLE or self.camera is None:
            return
        try:
            mesh = codecs.cloth_mesh_from_msg(msg)
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a mesh: {error}")
            return
        if mesh.stamp_ns <= self.ready_after_ns:
            return  # taken before the last action finished
        candidates = sample_actions(mesh, self.camera, self.rng, self.config.sampler)
        request = rollout_request(mesh, candidates)
        if self.local_predict is not None:
            self.finish(mesh, candidates, self.local_predict(request))
            return
        if not self.dynamics.service_is_ready():
            self.get_logger().warning("waiting for /medor/predict_rollouts", throttle_duration_sec=5.0)
            return
        self.state = WAITING_DYNAMICS
        future = self.dynamics.call_async(codecs.rollout_request_to_msg(request))
        self.pending = (future, time.monotonic(), mesh, candidates)
        future.add_done_callback(self.on_rollouts)

    def on_rollouts(self, future) -> None:
        if self.pending is None or self.pending[0] is not future:
            return  # timed out earlier
        _, _, mesh, candidates = self.pending
        self.pending = None
        try:
            result = codecs.rollout_result_from_response(future.result())
        except (codecs.RolloutServiceError, InvalidDataError) as error:
            self.get_logger().error(f"the dynamics service failed: {error}")
            self.state = IDLE
            return
        self.finish(mesh, candidates, result)

    def finish(self, mesh, candidates, result) -> None:
        chosen = best_plan(mesh, candidates, result, self.config)
        stamp = self.get_clock().now().nanoseconds
        action = dataclasses.replace(chosen.action, stamp_ns=stamp)
        self.goal_pub.publish(codecs.pick_place_to_msg(action))
        self.marker_pub.publish(self.markers(chosen, mesh.frame_id))
        self.goal_id, self.state = action.goal_id, WAITING_GRIPPER
        self.goal_heard_at = time.monotonic()
        self.actions_sent += 1
        self.get_logger().info(f"goal {action.goal_id}: pick {np.round(action.pick, 3)} place "
                               f"{np.round(action.place, 3)}, predicted reward {chosen.reward:.4f} "
                               f"(no-op {chosen.rewards[-1]:.4f}), {result.compute_time_s:.1f} s of rollouts")

    def on_status(self, msg: ExecutionStatusMsg) -> None:
        try:
            status = codecs.execution_status_from_msg(msg)
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a status: {error}")
            return
        if self.state != WAITING_GRIPPER or status.goal_id != self.goal_id:
            return
        self.goal_heard_at = time.monotonic()
        if status.is_final:
            self.ready_after_ns = status.stamp_ns
            done = self.max_actions and self.actions_sent >= self.max_actions
            self.state = DONE if done else IDLE
            self.get_logger().info(f"goal {status.goal_id}: {status.state.name.lower()} {status.reason}")

    def check_timeout(self) -> None:
        if self.state == WAITING_DYNAMICS and self.pending and time.monotonic() - self.pending[1] > self.timeout:
            self.get_logger().error(f"/medor/predict_rollouts did not answer within {self.timeout} s; "
                                    "planning again on the next mesh")
            self.pending, self.state = None, IDLE
        if self.state == WAITING_GRIPPER and time.monotonic() - self.goal_heard_at > self.gripper_timeout:
            self.get_logger().error(f"goal {self.goal_id}: no /gripper/status for {self.gripper_timeout} s "
                                    "(no executor, or the goal was lost); planning again on the next mesh")
            self.actions_sent -= 1  # it never ran
            self.state = IDLE

    def markers(self, chosen: Plan, frame_id: str) -> MarkerArray:
        arrow = Marker(ns="medor_action", id=0, type=Marker.ARROW, action=Marker.ADD)
        arrow.header.frame_id = frame_id
        arrow.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (chosen.action.pick,
                                                                                       chosen.action.place)]
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.005, 0.01, 0.015
        arrow.color.r, arrow.color.a = 1.0, 1.0
        predicted = Marker(ns="medor_predicted_mesh", id=1, type=Marker.SPHERE_LIST, action=Marker.ADD)
        predicted.header.frame_id = frame_id
        predicted.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in chosen.predicted_final]
        predicted.scale.x = predicted.scale.y = predicted.scale.z = 0.006
        predicted.color.b, predicted.color.g, predicted.color.a = 1.0, 0.5, 0.8
        return MarkerArray(markers=[arrow, predicted])


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = PlannerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
