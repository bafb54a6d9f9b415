"""sim_node: the simulated cloth world standing in for the depth camera and the gripper.

Publishes /camera/depth/image_raw (32FC1) + /camera/depth/camera_info after every reset and every
executed goal (and at ``idle_publish_hz`` when idle), and the ground truth /sim/cloth_state
(medor_msgs/ClothMesh, planning mesh). Subscribes /medor/pick_place_goal and reports each goal on
/gripper/status (accepted / rejected with a reason / executing / succeeded / failed); goals run one
at a time on a worker thread, a goal arriving while one runs is rejected. Serves /sim/reset.

Run: ``python -m medor_sim_bridge.sim_node --ros-args --params-file config/sim.yaml``
(``ros2 run medor_sim_bridge sim_node ...`` on a ROS install).
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import uuid

import rclpy
from medor_msgs.msg import ClothMesh as ClothMeshMsg
from medor_msgs.msg import ExecutionStatus as ExecutionStatusMsg
from medor_msgs.msg import PickPlace
from medor_msgs.srv import ResetEpisode
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from medor_core import codecs
from medor_core.types import EpisodeRequest, ExecutionState, ExecutionStatus, InvalidDataError, PickPlaceAction
from medor_sim_bridge.sim_session import NothingToGrabError, SimConfig, SimSession, SimulationDivergedError
from medor_sim_bridge.world import PrimitiveParams

_PARAMETERS = {  # name: (default, description)
    "backend": (SimConfig.backend, "cloth simulator: mujoco (default, meets the quality bar) or pybullet"),
    "category": (SimConfig.category, "garment category of the first episode and of resets that name none"),
    "seed": (SimConfig.seed, "seed of the first episode"),
    "task": (SimConfig.task, "flattening or canonicalization"),
    "initial_state_mode": (SimConfig.initial_state_mode, "random, drop, flat, folded or test_set"),
    "resolution": (SimConfig.resolution, "sim-mesh edge length, m"),
    "image_width": (SimConfig.image_width, "depth image width, px"),
    "image_height": (SimConfig.image_height, "depth image height, px"),
    "fov_deg": (SimConfig.fov_deg, "horizontal field of view, degrees"),
    "camera_height": (SimConfig.camera_height, "camera height above the table, m"),
    "workspace_half_extent": (SimConfig.workspace_half_extent, "goals beyond this |x| or |y| are rejected, m"),
    "max_place_height": (SimConfig.max_place_height, "goals above this z are rejected, m"),
    "test_state_file": (SimConfig.test_state_file, "saved test states (.npz) for initial_state_mode test_set"),
    "move_steps": (PrimitiveParams.move_steps, "primitive steps from pick to place"),
    "settle_steps": (PrimitiveParams.settle_steps, "primitive steps of settling after the release"),
    "idle_publish_hz": (1.0, "rate of republishing the last frame while idle (0 = never)"),
    "camera_frame_id": ("camera_depth_optical_frame", "frame_id of the depth image and CameraInfo"),
}


class SimNode(Node):
    def __init__(self):
        super().__init__("sim_node")
        for name, (default, description) in _PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=description))
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        primitive = PrimitiveParams(move_steps=value("move_steps"), settle_steps=value("settle_steps"))
        config = SimConfig(**{f: value(f) for f in ("backend", "category", "seed", "task", "initial_state_mode",
                                                    "resolution", "image_width", "image_height", "fov_deg",
                                                    "camera_height", "workspace_half_extent", "max_place_height",
                                                    "test_state_file")}, primitive=primitive)
        self.camera_frame_id = value("camera_frame_id")
        self.session = SimSession(config)
        self.depth_pub = self.create_publisher(Image, "/camera/depth/image_raw", 10)
        self.info_pub = self.create_publisher(CameraInfo, "/camera/depth/camera_info", 10)
        self.cloth_pub = self.create_publisher(ClothMeshMsg, "/sim/cloth_state", 10)
        self.status_pub = self.create_publisher(ExecutionStatusMsg, "/gripper/status", 10)
        self.create_subscription(PickPlace, "/medor/pick_place_goal", self.on_goal, 10)
        self.create_service(ResetEpisode, "/sim/reset", self.on_reset)
        self.goals: queue.Queue[PickPlaceAction] = queue.Queue(maxsize=1)
        self.busy = threading.Event()
        self.worker = threading.Thread(target=self.run_goals, daemon=True)
        self.worker.start()
        if value("idle_publish_hz") > 0:
            self.create_timer(1.0 / value("idle_publish_hz"), self.publish_if_idle)
        result = self.session.reset(EpisodeRequest(category=config.category, seed=config.seed, task=config.task,
                                                   initial_state_mode=config.initial_state_mode))
        self.get_logger().info(f"first episode: {result.message}" if result.success else
                               f"first episode failed: {result.message}")
        self.publish_observation()

    # -- publishing ----------------------------------------------------------------------------
    def publish_observation(self) -> None:
        if self.session.garment is None:
            return
        stamp = self.get_clock().now().nanoseconds
        observation = self.session.observe(stamp)
        image = codecs.depth_to_image_msg(observation.depth)
        image.header.frame_id = self.camera_frame_id
        self.depth_pub.publish(image)
        self.info_pub.publish(codecs.camera_info_to_msg(observation.depth.intrinsics, self.camera_frame_id, stamp))
        self.cloth_pub.publish(codecs.cloth_mesh_to_msg(observation.cloth))

    def publish_if_idle(self) -> None:
        if not self.busy.is_set():
            self.publish_observation()

    def report(self, goal_id: str, state: ExecutionState, reason: str = "") -> None:
        status = ExecutionStatus(goal_id, state, reason, self.get_clock().now().nanoseconds)
        self.status_pub.publish(codecs.execution_status_to_msg(status))
        text = f"goal '{goal_id}': {state.name.lower()}" + (f": {reason}" if reason else "")
        if state in (ExecutionState.REJECTED, ExecutionState.FAILED):
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    # -- callbacks -----------------------------------------------------------------------------
    def on_goal(self, msg: PickPlace) -> None:
        goal_id = msg.goal_id or uuid.uuid4().hex[:8]
        try:
            action = codecs.pick_place_from_msg(msg)
        except codecs.MessageFormatError as error:
            self.report(goal_id, ExecutionState.REJECTED, f"malformed goal: {error}")
            return
        problem = self.session.goal_problem(action)
        if problem is not None:
            self.report(goal_id, ExecutionState.REJECTED, problem)
            return
        if self.busy.is_set():
            self.report(goal_id, ExecutionState.REJECTED, "busy: another goal is executing")
            return
        self.busy.set()
        self.report(goal_id, ExecutionState.ACCEPTED)  # before the worker can report executing
        self.goals.put_nowait(dataclasses.replace(action, goal_id=goal_id))  # empty: busy was clear

    def run_goals(self) -> None:
        while rclpy.ok():
            try:
                action = self.goals.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.report(action.goal_id, ExecutionState.EXECUTING)
                self.session.execute(action)
                self.publish_observation()
                self.report(action.goal_id, ExecutionState.SUCCEEDED)
            except NothingToGrabError as error:
                self.report(action.goal_id, ExecutionState.FAILED, f"nothing to pick: {error}")
            except SimulationDivergedError as error:
                self.publish_observation()
                self.report(action.goal_id, ExecutionState.FAILED, f"simulation diverged (state restored): {error}")
            except Exception as error:  # noqa: BLE001 - the node must survive any goal
                self.report(action.goal_id, ExecutionState.FAILED, f"{type(error).__name__}: {error}")
            finally:
                self.busy.clear()

    def on_reset(self, request: ResetEpisode.Request, response: ResetEpisode.Response) -> ResetEpisode.Response:
        try:
            episode = codecs.episode_request_from_msg(request)
        except InvalidDataError as error:
            response.success, response.message = False, f"malformed reset request: {error}"
            self.get_logger().warning(response.message)
            return response
        result = self.session.reset(episode)
        self.get_logger().info(f"reset: {result.message}")
        codecs.episode_result_to_response(result, response)
        if result.success:
            self.publish_observation()
        return response

    def destroy_node(self):
        self.session.close()
        return super().destroy_node()


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = SimNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
