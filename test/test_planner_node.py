"""planner_node in its own process: its time-outs (a late dynamics service, a goal that hears nothing)
and its recovery from a dynamics_node or sim_node killed with SIGKILL and restarted."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

from conftest import call_until_answered, spin_until, stop_process


def start_planner(overrides: dict) -> subprocess.Popen:
    from medor_bringup.processes import node_command

    params = {"mesh_topic": "/test/mesh", "num_candidates": 20, **overrides}
    return subprocess.Popen(node_command("planner_node", params), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


class Feeder:
    """A test node that latches the camera and a resting test sheet (as the simulator would) and records the
    planner's decisions and /rosout lines."""

    def __init__(self, context):
        import rclpy
        from geometry_msgs.msg import TransformStamped
        from medor_msgs.msg import ClothMesh, PlannerDecision
        from rcl_interfaces.msg import Log
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile
        from sensor_msgs.msg import CameraInfo

        from medor_core import codecs, qos, topics
        from medor_core.camera import PinholeCamera
        from medor_core.types import CameraPose
        from test_xpbd import flat_sheet

        self.node = rclpy.create_node("test_planner_node", context=context)
        self.executor = MultiThreadedExecutor(num_threads=8, context=context)
        self.executor.add_node(self.node)
        self.decisions, self.logs = [], []
        self.node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                                      lambda m: self.decisions.append(codecs.planner_decision_from_msg(m)),
                                      qos.EVENT_QOS)
        # transient local, as /rosout is published: lines logged before this subscription matched arrive too
        rosout_qos = QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(Log, "/rosout", lambda m: self.logs.append(m.msg), rosout_qos)
        self.mesh_pub = self.node.create_publisher(ClothMesh, "/test/mesh", qos.LATCHED_STATE_QOS)
        info_pub = self.node.create_publisher(CameraInfo, topics.CAMERA_INFO_TOPIC, qos.LATCHED_STATE_QOS)
        pose_pub = self.node.create_publisher(TransformStamped, topics.CAMERA_POSE_TOPIC, qos.LATCHED_STATE_QOS)
        camera = PinholeCamera.top_down()
        info_pub.publish(codecs.camera_info_to_msg(camera.intrinsics))
        pose_pub.publish(codecs.camera_pose_to_msg(CameraPose(camera.world_from_camera)))
        self.sheet = flat_sheet(6, 0.1)
        self.publish_mesh()

    def publish_mesh(self) -> None:
        from medor_core import codecs

        stamp = self.node.get_clock().now().nanoseconds
        self.mesh_pub.publish(codecs.cloth_mesh_to_msg(dataclasses.replace(self.sheet, stamp_ns=stamp)))

    def said(self, words: str) -> bool:
        return any(words in line for line in self.logs)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture
def feeder(ros_context):
    feeder = Feeder(ros_context)
    yield feeder
    feeder.close()


def test_a_late_dynamics_service_is_logged_and_the_planner_plans_again(feeder):
    from medor_msgs.srv import PredictRollouts

    calls = []

    def late(request, response):
        calls.append(time.monotonic())
        time.sleep(2.0)  # the planner waits 1 s
        response.success, response.error = False, "too late"
        return response

    feeder.node.create_service(PredictRollouts, "/medor/predict_rollouts", late)
    process = start_planner({"rollouts_timeout_s": 1.0, "dry_run": True})
    try:
        said = lambda: feeder.said("did not answer within 1.0 s")  # noqa: E731
        spin_until(feeder.executor, lambda: (said() and len(calls) >= 2) or process.poll() is not None, 90.0)
    finally:
        output = stop_process(process)
    assert said(), output
    assert len(calls) >= 2, "the planner did not plan again after the time-out"
    assert not feeder.decisions, "a decision without rollouts"


def test_a_goal_that_hears_nothing_is_given_up_and_planned_again(feeder):
    from medor_msgs.action import PickPlace
    from rclpy.action import ActionServer, CancelResponse, GoalResponse

    from medor_core.types import DecisionState

    def silent(goal_handle):  # accepts, then says nothing until the planner cancels
        while not goal_handle.is_cancel_requested:
            time.sleep(0.05)
        goal_handle.canceled()
        return PickPlace.Result()

    server = ActionServer(feeder.node, PickPlace, "/medor/pick_place", execute_callback=silent,
                          goal_callback=lambda _r: GoalResponse.ACCEPT, cancel_callback=lambda _g: CancelResponse.ACCEPT)
    process = start_planner({"in_process": True, "goal_timeout_s": 2.0, "retry_delay_s": 0.1})
    try:
        lost = lambda: [d for d in feeder.decisions if d.state == DecisionState.LOST]  # noqa: E731
        spin_until(feeder.executor, lambda: len(lost()) >= 2 or process.poll() is not None, 90.0)
    finally:
        output = stop_process(process)
        server.destroy()
    assert len(lost()) >= 2, output
    assert "nothing heard from the executor for 2.0 s" in lost()[0].reason
    assert lost()[0].index == 0 and lost()[1].index == 1


def test_the_planner_recovers_within_seconds_from_a_killed_and_restarted_dynamics_node(feeder, tmp_path):
    from medor_msgs.srv import PredictRollouts

    from medor_bringup.processes import start_node
    from medor_core.types import DecisionState

    slow = {"pull_steps": 50, "settle_steps": 50, "chunk_size": 4}  # a request takes several seconds
    dynamics = start_node("dynamics_node", slow, tmp_path)
    client = feeder.node.create_client(PredictRollouts, "/medor/predict_rollouts")
    assert client.wait_for_service(timeout_sec=60.0), dynamics.tail()
    planner = start_planner({"num_candidates": 300, "dry_run": True, "rollouts_timeout_s": 120.0})
    try:
        assert spin_until(feeder.executor, lambda: feeder.said("planning flattening") or planner.poll() is not None,
                          60.0)
        time.sleep(3.0)  # the first request is being rolled out now
        dynamics.process.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        assert spin_until(feeder.executor, lambda: feeder.said("the dynamics service vanished"), 10.0), feeder.logs
        noticed = time.monotonic() - killed
        assert not feeder.decisions
        restarted = time.monotonic()
        dynamics = start_node("dynamics_node", {}, tmp_path)
        assert spin_until(feeder.executor, lambda: feeder.decisions or planner.poll() is not None, 60.0)
        answered = time.monotonic() - restarted
    finally:
        output = stop_process(planner)
        dynamics.process.kill()
    assert feeder.decisions and feeder.decisions[0].state == DecisionState.NOT_SENT, output
    assert noticed < 5.0 and answered < 30.0, (noticed, answered)  # not the 120 s time-out
    print(f"noticed the kill after {noticed:.1f} s, answered {answered:.1f} s after the restart")


def test_the_planner_gives_up_the_goal_of_a_killed_sim_node_and_goes_on_with_the_restarted_one(ros_context, tmp_path):
    import rclpy
    from medor_msgs.msg import PlannerDecision
    from rclpy.executors import SingleThreadedExecutor

    from medor_bringup.processes import start_node
    from medor_core import codecs, qos, topics
    from medor_core.types import DecisionState

    node = rclpy.create_node("test_sim_restart", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    decisions = []
    node.create_subscription(PlannerDecision, topics.DECISION_TOPIC,
                             lambda m: decisions.append(codecs.planner_decision_from_msg(m)), qos.EVENT_QOS)
    sim = {"category": "Sheet", "seed": 1, "initial_state_mode": "folded", "resolution": 0.03,
           "state_file": tmp_path / "sim_state.npz", "image_width": 64, "image_height": 64}
    first = start_node("sim_node", {**sim, "move_steps": 1000}, tmp_path)  # a goal that lasts
    planner = start_planner({"mesh_topic": topics.CLOTH_STATE_TOPIC, "in_process": True, "max_actions": 2})
    second = None
    try:
        states = lambda: [d.state for d in decisions]  # noqa: E731
        assert spin_until(executor, lambda: DecisionState.DECIDED in states(), 90.0), first.tail()
        time.sleep(1.0)
        first.process.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        assert spin_until(executor, lambda: DecisionState.LOST in states(), 10.0), states()
        noticed = time.monotonic() - killed
        (tmp_path / "second").mkdir()
        second = start_node("sim_node", {**sim, "move_steps": 20}, tmp_path / "second")  # its own log file
        # a success after the lost goal: the first goal may have succeeded before the kill on a fast machine
        succeeded_after_loss = lambda: DecisionState.SUCCEEDED in states()[states().index(DecisionState.LOST):]  # noqa: E731
        assert spin_until(executor, lambda: succeeded_after_loss() or planner.poll() is not None, 90.0)
    finally:
        output = stop_process(planner)
        if second is not None:
            stop_process(second.process)  # SIGINT: it ends and its log is complete before it is read
        for sim_process in (first, second):
            if sim_process is not None and sim_process.process.poll() is None:
                sim_process.process.kill()
        executor.shutdown()
        node.destroy_node()
    lost = next(d for d in decisions if d.state == DecisionState.LOST)
    assert "the executor vanished" in lost.reason and noticed < 5.0, (lost.reason, noticed)
    assert succeeded_after_loss(), (states(), output)
    assert "resumed Sheet seed 1" in second.log.read_text()


def test_parameters_that_cannot_change_at_run_time_are_refused_and_the_others_apply(feeder):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    process = start_planner({"dry_run": True})
    try:
        client = feeder.node.create_client(SetParameters, "/planner_node/set_parameters")
        assert call_until_answered(feeder.executor, client, SetParameters.Request) is not None, stop_process(process)

        def set_parameter(name, value) -> tuple[bool, str]:
            request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            future = client.call_async(request)
            assert spin_until(feeder.executor, future.done, 30.0)
            result = future.result().results[0]
            return result.successful, result.reason

        assert set_parameter("num_candidates", 50) == (True, "")
        refused = {"task": set_parameter("task", "canonicalization"),  # read-only
                   "range": set_parameter("num_candidates", 0),
                   "type": set_parameter("goal_timeout_s", "soon")}
        assert process.poll() is None
    finally:
        stop_process(process)
    assert not any(ok for ok, _ in refused.values()), refused
    assert "read-only" in refused["task"][1].lower() or "read only" in refused["task"][1].lower(), refused


def test_a_category_with_its_own_model_is_rolled_out_by_that_model_of_dynamics_node(feeder, tmp_path):
    from medor_bringup.processes import start_node, stop_nodes

    feeder.sheet = dataclasses.replace(feeder.sheet, category="Shirt")
    feeder.publish_mesh()
    dynamics = start_node("dynamics_node", {"extra_models": "mujoco"}, tmp_path)
    planner = start_planner({"flattening_models": "Shirt=mujoco:3:area, Dress=xpbd:20:outward=1:folds=0.25",
                             "outward_probability": 0.5, "fold_probability": 0.5, "dry_run": True})
    try:
        spin_until(feeder.executor, lambda: feeder.decisions or planner.poll() is not None, 120.0)
    finally:
        output = stop_process(planner)
        stop_nodes([dynamics])
    assert feeder.decisions and feeder.decisions[0].num_candidates == 3 + 1, output  # + the no-op
    assert "Shirt: mujoco with 3 and the area reward" in output, output
    assert "50% of the places pulled outward, 50% of the picks at fold edges" in output, output
    assert "Dress: xpbd with 20, 100% of its places pulled outward, 25% of its picks at fold edges" in output, output
    assert "4 candidates rolled out with mujoco" in output and "(area reward)" in output, output
    assert "predicted 4 rollouts with mujoco" in dynamics.tail(), dynamics.tail()


@pytest.mark.parametrize("node, override, words", [
    ("planner_node", "flattening_models:=Sock=mujoco:40", "parameter flattening_models: entry 'Sock=mujoco:40'"),
    ("planner_node", "flattening_models:=Shirt=mujoco", "parameter flattening_models: entry 'Shirt=mujoco': "
                                                        "candidates '' is not a number"),
    ("planner_node", "flattening_models:=Shirt=mujoco:40:paint", "parameter flattening_models: entry "
                                                                 "'Shirt=mujoco:40:paint': reward 'paint' is not one of"),
    ("dynamics_node", "extra_models:=physx", "parameter extra_models: 'physx' is not one of"),
])
def test_a_bad_per_category_model_fails_at_start_up_naming_the_parameter_and_entry(node, override, words):
    from medor_bringup.processes import node_command

    result = subprocess.run(node_command(node, {}) + ["-p", override], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and f"{node}: error: {words}" in result.stderr, result.stderr


def test_max_place_distance_sets_the_samplers_longest_pull():
    from medor_planner.planner_node import PARAMETERS, PlannerNode

    values = {spec.name: spec.default for spec in PARAMETERS}
    assert PlannerNode.loop_config(values).planner.sampler.distance_range == (0.05, 0.2)  # the paper's
    values["max_place_distance"] = 0.3
    assert PlannerNode.loop_config(values).planner.sampler.distance_range == (0.05, 0.3)


def test_outward_parameters_set_the_samplers_outward_pulls():
    from medor_planner.planner_node import PARAMETERS, PlannerNode

    values = {spec.name: spec.default for spec in PARAMETERS}
    sampler = PlannerNode.loop_config(values).planner.sampler
    assert (sampler.outward_probability, sampler.outward_spread_deg) == (0.0, 45.0)  # the paper's uniform headings
    values.update(outward_probability=0.5, outward_spread_deg=30.0)
    sampler = PlannerNode.loop_config(values).planner.sampler
    assert (sampler.outward_probability, sampler.outward_spread_deg) == (0.5, 30.0)


def test_fold_parameters_set_the_samplers_fold_picks():
    from medor_planner.planner_node import PARAMETERS, PlannerNode

    values = {spec.name: spec.default for spec in PARAMETERS}
    sampler = PlannerNode.loop_config(values).planner.sampler
    assert (sampler.fold_probability, sampler.fold_spread_deg) == (0.0, 45.0)  # none: the paper's picks
    values.update(fold_probability=0.5, fold_spread_deg=20.0)
    sampler = PlannerNode.loop_config(values).planner.sampler
    assert (sampler.fold_probability, sampler.fold_spread_deg) == (0.5, 20.0)


def test_goal_probability_sets_the_samplers_pulls_towards_the_goal():
    from medor_planner.planner_node import PARAMETERS, PlannerNode

    values = {spec.name: spec.default for spec in PARAMETERS}
    assert PlannerNode.loop_config(values).planner.sampler.goal_probability == 0.0  # none: the paper's pulls
    values.update(goal_probability=0.5, task="canonicalization", canonicalization_models="Shirt=xpbd:500:goals=1")
    planner = PlannerNode.loop_config(values).planner
    assert planner.sampler_for("Trousers").goal_probability == 0.5 and planner.sampler_for("Shirt").goal_probability == 1.0
    values.update(task="flattening", flattening_models="Dress=xpbd:500:goals=0.25")
    planner = PlannerNode.loop_config(values).planner
    assert planner.sampler_for("Trousers").goal_probability == 0.5 and planner.sampler_for("Dress").goal_probability == 0.25
    assert planner.sampler_for("Dress").goal_pick_probability == 0.0  # none: the pick strategy's picks
    values.update(goal_pick_probability=1.0)
    assert PlannerNode.loop_config(values).planner.sampler_for("Dress").goal_pick_probability == 1.0


@pytest.mark.parametrize("overrides", [
    {},
    {"fold_probability": "0.5", "num_candidates": "40", "max_place_distance": "0.3", "include_noop": "false",
     "flattening_models": "Trousers=xpbd:500:area:folds=0.5, Shirt=mujoco:40", "canonicalization_models": '""',
     "goal_probability": "0.25", "goal_pick_probability": "1.0"},
])
def test_the_values_resolved_without_a_node_are_those_the_node_declares(ros_context, overrides):
    """medor-eval says what planner_node plans with from resolve_parameters: the same values, read
    from the same planner.yaml and -p overrides, as a node declaring PARAMETERS gets."""
    from rclpy.node import Node

    from medor_core.parameters import command_line_value, declare_parameters, resolve_parameters
    from medor_core.paths import package_config
    from medor_planner.loop import loop_config_from_parameters
    from medor_planner.planner_node import PARAMETERS

    shipped = package_config("medor_planner", "planner.yaml")
    arguments = ["--ros-args", "--params-file", str(shipped)]
    for name, value in overrides.items():
        arguments += ["-p", f"{name}:={value}"]
    node = Node("planner_node", context=ros_context, cli_args=arguments)
    try:
        declared = declare_parameters(node, PARAMETERS, arguments)
    finally:
        node.destroy_node()
    file_values = yaml.safe_load(shipped.read_text())["planner_node"]["ros__parameters"]
    resolved = resolve_parameters(PARAMETERS, [(str(shipped), file_values),
                                               ("-p", {k: command_line_value(v) for k, v in overrides.items()})])
    assert resolved == declared
    assert all(type(resolved[name]) is type(declared[name]) for name in declared)  # 40 stays an int, 0.3 a float
    assert loop_config_from_parameters(resolved) == loop_config_from_parameters(declared)


@pytest.mark.parametrize("override, words", [
    ("fold_probability:=1", "expected a number like the default 0.0"),
    ("num_candidates:=0", "outside"),
    ("pick_strategy:=edges", "not one of ('bbox', 'corners')"),
])
def test_what_the_node_refuses_resolve_parameters_refuses_naming_the_parameter(ros_context, override, words):
    from rclpy.node import Node

    from medor_core.parameters import ParameterError, command_line_value, declare_parameters, resolve_parameters
    from medor_planner.planner_node import PARAMETERS

    name, _, value = override.partition(":=")
    node = Node("planner_node", context=ros_context, cli_args=["--ros-args", "-p", override])
    try:
        with pytest.raises(ParameterError, match=f"parameter '{name}'"):
            declare_parameters(node, PARAMETERS, ["--ros-args", "-p", override])
    finally:
        node.destroy_node()
    with pytest.raises(ParameterError, match=f"parameter '{name}'") as refused:
        resolve_parameters(PARAMETERS, [("-p", {name: command_line_value(value)})])
    assert words in str(refused.value) and "(from -p)" in str(refused.value)
