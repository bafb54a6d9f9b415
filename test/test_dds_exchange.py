"""Two processes exchange a medor_msgs/ClothMesh and a PredictRollouts call over DDS.

The peer process is ``tools/dds_peer.py serve``; this test process is the other participant. The
DDS domain is private to this test run and discovery stays on localhost (see conftest.py).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, call_until_answered, spin_until, stop_process

GRID = 7
SIDE = 0.21


@pytest.fixture
def peer_process():
    process = subprocess.Popen([sys.executable, str(REPO_ROOT / "tools" / "dds_peer.py"), "serve",
                                "--grid", str(GRID), "--side", str(SIDE), "--rate", "10"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield process
    stop_process(process)



def test_mesh_and_rollout_service_cross_process_boundary(peer_process, ros_context):
    import rclpy
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.srv import PredictRollouts
    from rclpy.executors import SingleThreadedExecutor

    from medor_core import codecs
    from medor_core.types import RolloutRequest

    node = rclpy.create_node("test_dds_exchange", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    try:
        meshes = []
        node.create_subscription(ClothMeshMsg, "/sim/cloth_state",
                                 lambda msg: meshes.append(codecs.cloth_mesh_from_msg(msg)), 10)
        assert spin_until(executor, lambda: meshes, timeout=30.0), (
            "no ClothMesh from the peer process; its output:\n" + stop_process(peer_process))
        mesh = meshes[0]
        assert mesh.num_vertices == GRID * GRID and mesh.num_faces == 2 * (GRID - 1) ** 2
        np.testing.assert_allclose(np.ptp(mesh.positions, axis=0), [SIDE, SIDE, 0.0], atol=1e-6)
        assert mesh.source == "sim_ground_truth" and mesh.visibility.all()

        client = node.create_client(PredictRollouts, "/medor/predict_rollouts")
        k = 4
        request = RolloutRequest(mesh=mesh, picks=mesh.positions[:k], places=mesh.positions[:k] + 0.05)
        answer = call_until_answered(executor, client, lambda: codecs.rollout_request_to_msg(request))
        assert answer is not None
        result = codecs.rollout_result_from_response(answer)
        assert result.final_positions.shape == (k, GRID * GRID, 3)
        np.testing.assert_array_equal(result.final_positions[2], mesh.positions)  # no-motion baseline

        bad = codecs.rollout_request_to_msg(request)
        bad.num_actions = 0
        future = client.call_async(bad)
        assert spin_until(executor, future.done, timeout=30.0)
        assert not future.result().success and "K = 0" in future.result().error
        assert peer_process.poll() is None, "the peer crashed on a malformed request"
    finally:
        executor.shutdown()
        node.destroy_node()



def test_foundation_demo_runs_two_processes_end_to_end():
    result = subprocess.run([sys.executable, str(REPO_ROOT / "tools" / "mesh_exchange_demo.py")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "received ClothMesh: 121 vertices, 200 faces" in result.stdout
    assert "answered 5 rollouts of 121 vertices" in result.stdout
