"""planner_node: random-shooting pick-and-place planning over predicted mesh rollouts.

Wires ROS to the pure ``medor_planner.loop.PlannerLoop``: callbacks decode what arrives (the mesh
on ``mesh_topic``: /medor/mesh from perception, or /sim/cloth_state for oracle perception; the
CameraInfo and the camera pose, which pair by the CameraInfo's frame id) and hand it to the node's
worker thread as an event; the worker runs the loop (sampling and scoring included) and carries out
its commands: a /medor/predict_rollouts call (or the rollout engine in-process when ``in_process``),
a /medor/pick_place action goal, /medor/decision messages, RViz markers on /medor/markers. Goal
responses, feedback and results come back as events through the action client's futures. The
heartbeats of dynamics_node and of the executor tell the loop within a second when either
vanishes (``kill -9`` included) and when it is back. ``dry_run: true`` plans and publishes
decisions without sending goals (replaying a bag). ``flattening_models`` / ``canonicalization_models``
(e.g. ``Shirt=mujoco:40``) give a garment category its own dynamics model and candidate count for
that task: the planner asks dynamics_node for that model (one of its ``model`` and
``extra_models``) and samples that many candidates.

Run: ``python -m medor_planner.planner_node --ros-args --params-file <share>/medor_planner/config/planner.yaml``
"""

from __future__ import annotations

import sys
import time
import traceback
from dataclasses import replace

import numpy as np
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import Point, TransformStamped
from medor_msgs.action import PickPlace
from medor_msgs.msg import ClothMesh as ClothMeshMsg
from medor_msgs.msg import PlannerDecision as PlannerDecisionMsg
from medor_msgs.srv import PredictRollouts
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from visualization_msgs.msg import Marker, MarkerArray

from medor_core import codecs
from medor_core.action_client import RaceFreeActionClient
from medor_core.camera import CameraPairing
from medor_core.heartbeat import PeerWatch
from medor_core.metrics import COVERAGE_RADIUS_M
from medor_core.node_main import run_node
from medor_core.parameters import ParameterError, ParameterSpec, declare_parameters, refuse_unappliable_changes
from medor_core.qos import EVENT_QOS, GOAL_SERVICE_QOS, LATCHED_STATE_QOS
from medor_core.topics import (
    CAMERA_INFO_TOPIC,
    CAMERA_POSE_TOPIC,
    DECISION_TOPIC,
    DYNAMICS_HEARTBEAT_TOPIC,
    MARKERS_TOPIC,
    MESH_TOPIC,
    PICK_PLACE_ACTION,
    PICK_PLACE_HEARTBEAT_TOPIC,
    PREDICT_ROLLOUTS_SERVICE,
)
from medor_core.types import (
    DYNAMICS_MODELS,
    TASKS,
    DecisionState,
    InvalidDataError,
    PickPlaceOutcome,
    PickPlaceResult,
    RequestRefusedError,
    RolloutResult,
)
from medor_core.worker import Worker
from medor_planner import loop as events
from medor_planner.loop import LoopConfig, MeshLimits, PlannerLoop, loop_config_from_parameters
from medor_planner.planner import FLATTENING_REWARDS, Plan
from medor_planner.sampler import PICK_STRATEGIES, SamplerConfig

_LIMITS = MeshLimits()
PARAMETERS = [
    ParameterSpec("mesh_topic", MESH_TOPIC, "mesh to plan on: /medor/mesh, or /sim/cloth_state for oracle perception"),
    ParameterSpec("task", "flattening", "flattening or canonicalization", choices=TASKS),
    ParameterSpec("num_candidates", 500, "sampled actions per decision (paper: 500), plus a no-op", low=1, high=4096,
                  read_only=False),
    ParameterSpec("flattening_models", "", "flattening: CATEGORY=MODEL:CANDIDATES[:REWARD][:outward=P][:folds=P][:goals=P]"
                  "[:rerank=MODEL/K] "
                  "entries, comma-separated (e.g. Skirt=mujoco:40:area): that category's meshes are rolled out with "
                  "that dynamics model (dynamics_node's model or extra_models) and that many candidates, scored with "
                  "that reward (default flattening_reward), with that share of its places pulled outward (default "
                  "outward_probability), of its picks at fold edges (default fold_probability) and of its pulls "
                  "towards the goal (default goal_probability), and with rerank=MODEL/K the K candidates it rates best "
                  "rolled out again with that second model, whose rating chooses; other categories: dynamics_node's model, "
                  "num_candidates, flattening_reward, outward_probability, fold_probability and goal_probability"),
    ParameterSpec("canonicalization_models", "", "canonicalization: as flattening_models, without a reward"),
    ParameterSpec("seed", 0, "seed of the action sampler", low=0, high=2**32 - 1),
    ParameterSpec("flattening_reward", "discs", "flattening reward: discs (paper: a disc per vertex) or area (the "
                  "area of the predicted mesh's triangles, the evaluation's metric)", choices=FLATTENING_REWARDS),
    ParameterSpec("coverage_radius", COVERAGE_RADIUS_M, "discs reward: radius of each vertex's disc, m (paper: "
                  "0.01)", low=0.001, high=0.05),
    ParameterSpec("noop_resamples", 0, "when the no-op is predicted best, sample new candidates on the same mesh "
                  "up to this many times before sending it (0: at once, the paper)", low=0, high=10, read_only=False),
    ParameterSpec("include_noop", True, "add the no-op to the candidates (the paper does; Random does not)"),
    ParameterSpec("pick_strategy", SamplerConfig.pick_strategy, "picks: corners (Harris corners of the mesh's "
                  "silhouette 90% of the time, as the data collection) or bbox (reference code: uniform in the "
                  "projected bounding box)", choices=PICK_STRATEGIES),
    ParameterSpec("max_place_distance", SamplerConfig.distance_range[1], "places lie U[0.05 m, this] from their "
                  "picks (paper and reference code: 0.2 m)", low=0.06, high=0.6),
    ParameterSpec("outward_probability", SamplerConfig.outward_probability, "share of places pulled away from the "
                  "cloth's centre (heading turned within outward_spread_deg; 0: the paper's uniform headings)",
                  low=0.0, high=1.0),
    ParameterSpec("outward_spread_deg", SamplerConfig.outward_spread_deg, "outward pulls: the heading's largest "
                  "turn from straight away from the centre, degrees", low=0.0, high=180.0),
    ParameterSpec("fold_probability", SamplerConfig.fold_probability, "share of picks at fold edges of the mesh's "
                  "rendered depth (the free edge of a layer lying on other cloth), each pulled back over its layer "
                  "(0: none)", low=0.0, high=1.0),
    ParameterSpec("fold_spread_deg", SamplerConfig.fold_spread_deg, "fold picks: the heading's largest turn from "
                  "straight back over the layer, degrees", low=0.0, high=180.0),
    ParameterSpec("goal_probability", SamplerConfig.goal_probability, "share of pulls straight towards the picked "
                  "vertex's place in the goal, as far as max_place_distance: for canonicalization the nearest goal, "
                  "for flattening the flat pose fitted to where the cloth lies (meshes with canonical coordinates; 0: none)",
                  low=0.0, high=1.0),
    ParameterSpec("goal_pick_probability", SamplerConfig.goal_pick_probability, "share of those pulls picking, "
                  "instead, a visible vertex drawn by its distance from its place in the goal, so the pull puts "
                  "back what lies most wrong (0: none)", low=0.0, high=1.0),
    ParameterSpec("rollouts_service", PREDICT_ROLLOUTS_SERVICE,
                  "the dynamics service: /medor/predict_rollouts, or /sim/predict_rollouts (the simulator: a ceiling)"),
    ParameterSpec("method", "medor", "method name carried by goals and decisions (medor, oracle, vcd, ...)"),
    ParameterSpec("in_process", False, "run the rollout engine in this process instead of calling dynamics_node"),
    ParameterSpec("model", "xpbd", "in-process model (the models of the task's *_models are loaded too)",
                  choices=DYNAMICS_MODELS),
    ParameterSpec("checkpoint", "", "in-process gnn checkpoint"),
    ParameterSpec("xpbd_params_file", "xpbd_calibrated.yaml", "in-process xpbd: per-category parameters of "
                  "medor-calibrate-xpbd (as dynamics_node's; empty: the defaults)"),
    ParameterSpec("torch_threads", 1, "torch CPU threads of the in-process model", low=1, high=256),
    ParameterSpec("rollouts_timeout_s", 120.0, "give up on a dynamics answer after this long", low=0.1, high=3600.0,
                  read_only=False),
    ParameterSpec("goal_timeout_s", 300.0, "give up on a goal that has heard nothing for this long", low=0.1,
                  high=3600.0, read_only=False),
    ParameterSpec("retry_delay_s", 1.0, "wait this long before planning again after a failure", low=0.0, high=60.0,
                  read_only=False),
    ParameterSpec("max_failures", 3, "decisions in a row whose rollouts fail before a FAILED decision stops "
                  "planning (0 = retry for ever)", low=0, high=10**6, read_only=False),
    ParameterSpec("max_actions", 0, "stop planning after this many finished goals (0 = never)", low=0, high=10**6,
                  read_only=False),
    ParameterSpec("dry_run", False, "plan and publish decisions without sending goals (replaying a bag)"),
    ParameterSpec("max_vertices", _LIMITS.max_vertices, "meshes with more vertices are dropped", low=3, high=100_000),
    ParameterSpec("max_abs_coordinate", _LIMITS.max_abs_coordinate,
                  "meshes with a vertex further from the table origin are dropped, m", low=0.1, high=100.0),
]

#: How often the loop checks its time-outs and its peers, seconds.
TICK_PERIOD_S = 0.25


class PlannerNode(Node):
    def __init__(self, argv: list[str] | None = None):
        super().__init__("planner_node")
        values = declare_parameters(self, PARAMETERS, argv)
        refuse_unappliable_changes(self, PARAMETERS)
        self.values = values
        config = self.loop_config(values)
        category_models = config.planner.category_models
        self.predict_locally = None
        if values["in_process"]:
            import torch

            from medor_dynamics.predictor import RolloutPredictor, make_model

            torch.set_num_threads(values["torch_threads"])
            load = lambda name: make_model(name, values["checkpoint"],  # noqa: E731
                                           xpbd_params_file=values["xpbd_params_file"])
            self.predict_locally = RolloutPredictor.serving(
                (values["model"], *(choice.model for choice in category_models.values())), load)
        self.loop = PlannerLoop(config, np.random.default_rng(values["seed"]), time.monotonic,
                                dynamics_available=self.predict_locally is not None)
        self.worker = Worker("planner_node worker")
        self.cameras = CameraPairing()
        self.goal_handles: dict[int, object] = {}
        group = MutuallyExclusiveCallbackGroup()  # callbacks only decode and queue: one at a time is plenty
        self.create_subscription(ClothMeshMsg, values["mesh_topic"], self.on_mesh, LATCHED_STATE_QOS,
                                 callback_group=group)
        self.create_subscription(CameraInfo, CAMERA_INFO_TOPIC, self.on_camera_info, LATCHED_STATE_QOS,
                                 callback_group=group)
        self.create_subscription(TransformStamped, CAMERA_POSE_TOPIC, self.on_camera_pose, LATCHED_STATE_QOS,
                                 callback_group=group)
        self.decision_pub = self.create_publisher(PlannerDecisionMsg, DECISION_TOPIC, EVENT_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, MARKERS_TOPIC, LATCHED_STATE_QOS)
        self.dynamics = None if self.predict_locally else self.create_client(
            PredictRollouts, values["rollouts_service"], callback_group=MutuallyExclusiveCallbackGroup())
        self.executor_client = None if values["dry_run"] else RaceFreeActionClient(
            self, PickPlace, PICK_PLACE_ACTION, callback_group=MutuallyExclusiveCallbackGroup(),
            goal_service_qos_profile=GOAL_SERVICE_QOS, cancel_service_qos_profile=GOAL_SERVICE_QOS)
        self.dynamics_watch = PeerWatch(self, DYNAMICS_HEARTBEAT_TOPIC, callback_group=group)
        self.executor_watch = PeerWatch(self, PICK_PLACE_HEARTBEAT_TOPIC, callback_group=group)
        self.peers = (self.predict_locally is not None, bool(values["dry_run"]))
        self.create_timer(TICK_PERIOD_S, self.on_tick, callback_group=group)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        chosen = "".join(f", {category}: {choice.model} with {choice.candidates}"
                         + (f" and the {choice.reward} reward" if choice.reward else "")
                         + (f", {choice.outward_probability:.0%} of its places pulled outward"
                            if choice.outward_probability is not None else "")
                         + (f", {choice.fold_probability:.0%} of its picks at fold edges"
                            if choice.fold_probability is not None else "")
                         + (f", {choice.goal_probability:.0%} of its pulls towards the goal"
                            if choice.goal_probability is not None else "")
                         for category, choice in category_models.items())
        self.get_logger().info(f"planning {values['task']} on {values['mesh_topic']} with "
                               f"{values['num_candidates']} candidates{chosen}"
                               + (f", {values['outward_probability']:.0%} of the places pulled outward"
                                  if values["outward_probability"] > 0 else "")
                               + (f", {values['fold_probability']:.0%} of the picks at fold edges"
                                  if values["fold_probability"] > 0 else "")
                               + (f", {values['goal_probability']:.0%} of the pulls towards the goal"
                                  if values["goal_probability"] > 0 else "")
                               + (f", {values['goal_pick_probability']:.0%} of the goal pulls picking what lies "
                                  "most out of place" if values["goal_pick_probability"] > 0 else "")
                               + (" (dry run)" if values["dry_run"] else ""))

    @staticmethod
    def loop_config(values: dict) -> LoopConfig:
        """The loop's configuration from the parameter values; ParameterError naming a bad table entry."""
        try:
            return loop_config_from_parameters(values)
        except ValueError as error:
            raise ParameterError(f"parameter {error}") from None

    # -- the worker runs the loop ----------------------------------------------------------------
    def post(self, event) -> None:
        self.worker.submit(self.handle_event, event)

    def handle_event(self, event) -> None:
        self.run_loop(lambda: self.loop.handle(event), type(event).__name__)

    def reconfigure(self, config: LoopConfig) -> None:
        self.run_loop(lambda: self.loop.update_config(config), "a parameter change")

    def run_loop(self, step, what: str) -> None:
        """Carry out the commands of ``step()`` (a loop call, on the worker thread)."""
        try:
            for command in step():
                self.carry_out(command)
        except Exception:  # noqa: BLE001 - a bug must be seen in the log, and the node go on
            self.get_logger().error(f"while handling {what}:\n{traceback.format_exc()}")

    def carry_out(self, command) -> None:
        if isinstance(command, events.Log):
            self.log(command.level, command.text)
        elif isinstance(command, events.RequestRollouts):
            self.request_rollouts(command)
        elif isinstance(command, events.SendGoal):
            self.send_goal(command)
        elif isinstance(command, events.CancelGoal):
            handle = self.goal_handles.pop(command.request_id, None)
            if handle is not None:
                handle.cancel_goal_async()
        elif isinstance(command, events.PublishDecision):
            self.decision_pub.publish(codecs.planner_decision_to_msg(command.decision))
        elif isinstance(command, events.PublishPlan):
            self.marker_pub.publish(self.markers(command.plan, command.frame_id))

    def log(self, level: str, text: str) -> None:
        # one call site per severity: rclpy refuses a call site whose severity changes
        if level == "error":
            self.get_logger().error(text)
        elif level == "warning":
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    def request_rollouts(self, command: events.RequestRollouts) -> None:
        request_id = command.request_id
        if self.predict_locally is not None:  # in-process: this is the worker thread already
            try:
                result = self.predict_locally(command.request)
            except RequestRefusedError as error:
                self.handle_event(events.RolloutsDone(request_id, error=str(error), refused=True))
            except Exception as error:  # noqa: BLE001 - reported to the loop as a failed rollout
                self.handle_event(events.RolloutsDone(request_id, error=f"{type(error).__name__}: {error}"))
            else:
                self.handle_event(events.RolloutsDone(request_id, result))
            return
        future = self.dynamics.call_async(codecs.rollout_request_to_msg(command.request))
        future.add_done_callback(lambda f: self.worker.submit(self.decode_rollouts, request_id, f))

    def decode_rollouts(self, request_id: int, future) -> None:
        try:
            result: RolloutResult = codecs.rollout_result_from_response(future.result())
        except codecs.RolloutsRefusedError as error:
            self.handle_event(events.RolloutsDone(request_id, error=str(error), refused=True))
        except (codecs.RolloutServiceError, InvalidDataError) as error:
            self.handle_event(events.RolloutsDone(request_id, error=str(error)))
        except Exception as error:  # noqa: BLE001 - a failed call (e.g. the client was destroyed)
            self.handle_event(events.RolloutsDone(request_id, error=f"{type(error).__name__}: {error}"))
        else:
            self.handle_event(events.RolloutsDone(request_id, result))

    def send_goal(self, command: events.SendGoal) -> None:
        request_id = command.request_id
        goal = codecs.pick_place_goal_to_msg(replace(command.action, stamp_ns=self.get_clock().now().nanoseconds))
        future = self.executor_client.send_goal_async(
            goal, feedback_callback=lambda _f: self.post(events.GoalFeedback(request_id)))
        future.add_done_callback(lambda f: self.on_goal_response(request_id, f))

    def on_goal_response(self, request_id: int, future) -> None:
        handle = future.result() if future.exception() is None else None
        if handle is None or not handle.accepted:
            self.post(events.GoalRejected(request_id))
            return
        self.goal_handles[request_id] = handle
        self.post(events.GoalAccepted(request_id, bytes(handle.goal_id.uuid).hex()))
        handle.get_result_async().add_done_callback(lambda f: self.on_goal_result(request_id, f))

    def on_goal_result(self, request_id: int, future) -> None:
        self.goal_handles.pop(request_id, None)
        response = future.result()
        state = {GoalStatus.STATUS_SUCCEEDED: DecisionState.SUCCEEDED,
                 GoalStatus.STATUS_CANCELED: DecisionState.CANCELED}.get(response.status, DecisionState.ABORTED)
        try:
            result = codecs.pick_place_result_from_msg(response.result)
        except InvalidDataError as error:
            self.get_logger().warning(f"a malformed PickPlace result: {error}")
            result = PickPlaceResult(PickPlaceOutcome.ERROR, f"malformed result: {error}")
        self.post(events.GoalFinished(request_id, state, result))

    # -- callbacks: decode and queue ---------------------------------------------------------------
    def on_mesh(self, msg: ClothMeshMsg) -> None:
        try:
            mesh = codecs.cloth_mesh_from_msg(msg)
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a mesh: {error}")
            return
        self.post(events.MeshUpdate(mesh))

    def on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self.cameras.update_intrinsics(codecs.intrinsics_from_camera_info(msg), msg.header.frame_id)
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a CameraInfo: {error}")
            return
        self.update_camera()

    def on_camera_pose(self, msg: TransformStamped) -> None:
        try:
            self.cameras.update_pose(codecs.camera_pose_from_msg(msg))
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a camera pose: {error}")
            return
        self.update_camera()

    def update_camera(self) -> None:
        camera = self.cameras.camera()
        if camera is not None:
            self.post(events.CameraUpdate(camera))
        elif self.cameras.intrinsics is not None and self.cameras.pose is not None:
            self.get_logger().warning(self.cameras.problem(), throttle_duration_sec=10.0)

    def on_tick(self) -> None:
        dynamics = self.predict_locally is not None or (
            self.dynamics.service_is_ready() and (self.dynamics_watch.alive or not self.dynamics_watch.seen))
        executor = self.values["dry_run"] or (
            self.executor_client.server_is_ready() and (self.executor_watch.alive or not self.executor_watch.seen))
        if (dynamics, executor) != self.peers:
            self.peers = (dynamics, executor)
            self.post(events.PeersChanged(dynamics, executor))
        if self.worker.pending() < 2:  # do not let ticks pile up behind a long scoring
            self.post(events.Tick())

    def on_parameters_set(self, parameters) -> None:
        self.values = {**self.values, **{p.name: p.value for p in parameters}}
        config = self.loop_config(self.values)
        self.worker.submit(self.reconfigure, config)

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

    def destroy_node(self):
        self.worker.stop()
        if self.executor_client is not None:
            self.executor_client.destroy()
        return super().destroy_node()


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(PlannerNode, "planner_node", args))


if __name__ == "__main__":
    main()
