"""Sim in the loop: sim_node, dynamics_node and planner_node as three processes (started by
medor-graph) close the loop: the planner's goal is executed and a fresh observation follows.

Not yet covered: that the planned action improves the coverage of a folded garment. With the XPBD
model it does not reliably (its predictions miss the simulator by ~64 mm per vertex), and the
trained GNN does not exist yet (issue 4 is open)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_three_node_processes_plan_execute_and_observe(tmp_path):
    command = [sys.executable, "-m", "medor_planner.graph_runner", "--category", "Skirt", "--seed", "1",
               "--initial-state-mode", "folded", "--actions", "1", "--candidates", "60", "--resolution", "0.025",
               "--timeout", "240", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["states"] == ["succeeded"]
    # the folded garment hides about half the table area of its flattened pose
    assert 0.35 < summary["coverage_0"] / summary["coverage_max"] < 0.7
    assert len(summary["coverage"]) == 1 and summary["coverage"][0] > 0
    assert (tmp_path / "graph.png").stat().st_size > 10_000
