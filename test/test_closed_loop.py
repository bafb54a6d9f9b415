"""Sim in the loop: sim_node, dynamics_node (XPBD) and planner_node as three processes (started by
medor-graph, sim_node with its default ``idle_publish_hz: 0``: frames only on events, so every
decision starts from the frame the last action's result named) close the loop on a folded-in-half
square sheet: the planner's best of 500 candidate pick-and-places, executed by the simulator,
uncovers part of the folded half.

Measured NI after one action with K = 500: +0.11 to +0.21 over 8 runs; with K = 100 it is
-0.16 to +0.03, so the bar below fails when the planner ranks candidates no better than a small
random sample would.
"""

from __future__ import annotations

import json
import subprocess
import sys


def test_one_planned_pick_and_place_improves_the_coverage_of_a_folded_sheet(tmp_path):
    command = [sys.executable, "-m", "medor_bringup.graph", "--category", "Sheet", "--seed", "1",
               "--initial-state-mode", "folded", "--actions", "1", "--candidates", "500", "--model", "xpbd",
               "--timeout", "240", "--out", str(tmp_path), "--no-record", "--sim-param", "idle_publish_hz:=0.0"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["states"] == ["succeeded"]
    coverage_0, coverage_max = summary["coverage_0"], summary["coverage_max"]
    # folded in half: about half the table area of the flat sheet
    assert 0.4 < coverage_0 / coverage_max < 0.6
    improvement = (summary["coverage"][0] - coverage_0) / (coverage_max - coverage_0)
    assert improvement > 0.05, f"NI {improvement:+.3f} after one planned pick-and-place"
    assert (tmp_path / "graph.png").stat().st_size > 10_000


def test_medor_graph_passes_dynamics_parameters_through(tmp_path):
    command = [sys.executable, "-m", "medor_bringup.graph", "--category", "Sheet", "--actions", "1",
               "--model", "xpbd", "--out", str(tmp_path), "--no-record"]
    bad = subprocess.run(command + ["--dynamics-param", "compile"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "expected NAME:=VALUE" in bad.stderr
    # dynamics_node refuses compile with xpbd at start-up, and medor-graph reports why it stopped
    result = subprocess.run(command + ["--dynamics-param", "compile:=true"], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode != 0
    assert "dynamics_node exited (2)" in result.stderr and "compile: only model 'gnn'" in result.stderr


def test_the_graph_with_perception_closes_the_loop_from_depth_frames_alone(tmp_path):
    """Four node processes: sim_node, perception_node (the shipped Shirt model), dynamics_node and
    planner_node, which plans on /medor/mesh: the reconstruction, not the ground truth."""
    command = [sys.executable, "-m", "medor_bringup.graph", "--category", "Shirt", "--seed", "1_000_004",
               "--actions", "1", "--candidates", "100", "--model", "xpbd", "--resolution", "0.03",
               "--move-steps", "20", "--settle-steps", "10", "--timeout", "300", "--out", str(tmp_path),
               "--perception-param", "grid_resolution:=64", "--perception-param", "finetune_iterations:=20"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["perception"].endswith("perception_cpu_shirt.pt") and summary["states"] == ["succeeded"]
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from medor_msgs.msg import PlannerDecision

    with Reader(tmp_path / "bag") as reader:
        decisions = [deserialize_message(bytes(raw), PlannerDecision) for connection, _, raw in reader.messages()
                     if connection.topic == "/medor/decision"]
        meshes = sum(1 for connection, _, _ in reader.messages() if connection.topic == "/medor/mesh")
    assert decisions and all(d.mesh_source == "perception" and d.method == "medor" for d in decisions)
    assert meshes >= 2  # the reconstruction of the first frame and of the frame after the action
    assert (tmp_path / "graph.png").stat().st_size > 20_000
