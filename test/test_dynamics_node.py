"""dynamics_node in its own process: answers rollouts, refuses bad requests, fails fast on a bad checkpoint."""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import call_until_answered, stop_process


def node_command() -> list[str]:
    from medor_bringup.processes import node_command

    return node_command("dynamics_node", {})


@pytest.fixture
def node_process():
    process = subprocess.Popen(node_command() + ["-p", "pull_steps:=3", "-p", "settle_steps:=2"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield process
    stop_process(process)


def call(executor, client, request, timeout=60.0):
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    assert future.done(), "no answer"
    return future.result()


@contextlib.contextmanager
def rollouts_client(ros_context, name: str):
    """(executor, client) of /medor/predict_rollouts on a node of its own, once the service is up."""
    import rclpy
    from medor_msgs.srv import PredictRollouts
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node(name, context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    try:
        client = node.create_client(PredictRollouts, "/medor/predict_rollouts")
        assert call_until_answered(executor, client, PredictRollouts.Request) is not None  # a refusal
        yield executor, client
    finally:
        executor.shutdown()
        node.destroy_node()


def test_dynamics_node_answers_and_refuses_bad_requests(node_process, ros_context):
    from medor_core import codecs
    from medor_core.types import RolloutRequest
    from medor_msgs.srv import PredictRollouts
    from test_xpbd import flat_sheet

    MALFORMED, REFUSED = PredictRollouts.Response.ERROR_MALFORMED, PredictRollouts.Response.ERROR_REFUSED

    with rollouts_client(ros_context, "test_dynamics_node") as (executor, client):
        sheet = flat_sheet(6, 0.1)
        request = RolloutRequest(mesh=sheet, picks=sheet.positions[[0, 5, 10]], places=sheet.positions[[0, 5, 10]] + 0.03)
        result = codecs.rollout_result_from_response(call(executor, client, codecs.rollout_request_to_msg(request)))
        assert result.final_positions.shape == (3, 36, 3) and np.isfinite(result.final_positions).all()

        bad = []
        empty = codecs.rollout_request_to_msg(request)
        empty.num_actions = 0
        bad.append((empty, "K = 0", MALFORMED))
        short = codecs.rollout_request_to_msg(request)
        short.picks = np.zeros(4, np.float32)
        bad.append((short, "picks: expected 3 x 3", MALFORMED))
        nan = codecs.rollout_request_to_msg(request)
        nan.places = np.full(9, math.nan, np.float32)
        bad.append((nan, "non-finite", MALFORMED))
        faceless = codecs.rollout_request_to_msg(request)
        faceless.mesh.faces = np.zeros(0, np.uint32)
        bad.append((faceless, "no faces", MALFORMED))
        endless = codecs.rollout_request_to_msg(request)
        endless.num_pull_steps = 2**32 - 1  # accepted unchecked, it hung the node for good
        bad.append((endless, "exceeds max_steps", REFUSED))
        many = codecs.rollout_request_to_msg(RolloutRequest(mesh=sheet, picks=np.zeros((2048, 3)),
                                                            places=np.zeros((2048, 3))))
        bad.append((many, "exceeds max_actions", REFUSED))
        far = codecs.rollout_request_to_msg(request)
        far.places = np.full(9, 1e30, np.float32)
        bad.append((far, "beyond max_abs_coordinate", MALFORMED))
        unserved = codecs.rollout_request_to_msg(request)
        unserved.model = "gnn"
        bad.append((unserved, "'gnn' is not served here", REFUSED))
        for message, reason, code in bad:
            response = call(executor, client, message)
            assert not response.success and reason in response.error, response.error
            assert response.error_code == code, (reason, response.error_code)
        assert node_process.poll() is None, "dynamics_node died on a bad request"


def test_a_missing_checkpoint_fails_at_start_up_naming_the_file(tmp_path):
    missing = tmp_path / "nope.pt"
    result = subprocess.run(node_command() + ["-p", "model:=gnn", "-p", f"checkpoint:={missing}"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2 and str(missing) in result.stderr


@pytest.mark.parametrize("override, words", [
    ("model:=lstm", "parameter 'model' = 'lstm' (from -p model:=lstm): not one of ('xpbd', 'gnn', 'mujoco')"),
    ("chunk_size:=0", "parameter 'chunk_size' (from -p chunk_size:=0): outside [1, 4096]"),
    ("torch_threads:=two", "parameter 'torch_threads' (from -p torch_threads:=two): expected an integer"),
    ("mujoco_bending_rigidity:=0.01", "parameter 'mujoco_bending_rigidity' (from -p mujoco_bending_rigidity:=0.01): "
                                      "outside [0.0, 0.001]"),
])
def test_a_bad_parameter_fails_at_start_up_naming_it_its_value_and_source(override, words):
    result = subprocess.run(node_command() + ["-p", override], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "dynamics_node: error: " + words in result.stderr, result.stderr


def test_compile_with_the_xpbd_model_fails_at_start_up_naming_the_parameter():
    result = subprocess.run(node_command() + ["-p", "model:=xpbd", "-p", "compile:=true"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2 and "compile: only model 'gnn'" in result.stderr


def test_the_mujoco_model_simulates_each_candidate_on_two_workers_and_refuses_more_than_its_maximum(ros_context):
    from medor_core import codecs
    from medor_core.types import RolloutRequest
    from test_xpbd import flat_sheet

    process = subprocess.Popen(node_command() + ["-p", "model:=mujoco", "-p", "mujoco_max_candidates:=3",
                                                 "-p", "mujoco_workers:=2"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with rollouts_client(ros_context, "test_dynamics_node_mujoco") as (executor, client):
            sheet = flat_sheet(6, 0.1)
            corner = sheet.positions[0].astype(np.float64)
            places = np.stack([corner, corner + [-0.04, 0.0, 0.02]])  # a no-op, then a pull outward
            request = RolloutRequest(mesh=sheet, picks=np.stack([corner, corner]), places=places)
            response = call(executor, client, codecs.rollout_request_to_msg(request))
            result = codecs.rollout_result_from_response(response)
            assert result.final_positions.shape == (2, 36, 3)
            np.testing.assert_array_equal(result.final_positions[0], sheet.positions)
            assert result.final_positions[1, 0, 0] < corner[0] - 0.02, "the pulled corner did not follow the picker"
            many = RolloutRequest(mesh=sheet, picks=np.repeat(corner[None], 4, 0), places=np.repeat(places[1:], 4, 0))
            response = call(executor, client, codecs.rollout_request_to_msg(many))
            assert not response.success and "max_candidates 3" in response.error, response.error
            assert response.error_code == response.ERROR_REFUSED
            assert process.poll() is None
    finally:
        stop_process(process)
