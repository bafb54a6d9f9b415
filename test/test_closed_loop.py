"""Sim in the loop: sim_node, dynamics_node and planner_node as three processes (started by
medor-graph); one planned pick-and-place improves the coverage of a garment folded in half."""

from __future__ import annotations

import json
import subprocess
import sys


def test_one_planned_pick_and_place_unfolds_a_folded_garment(tmp_path):
    command = [sys.executable, "-m", "medor_planner.graph_runner", "--category", "Skirt", "--seed", "1",
               "--initial-state-mode", "folded", "--actions", "1", "--candidates", "60", "--resolution", "0.025",
               "--move-steps", "25", "--settle-steps", "15", "--timeout", "240", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["states"] == ["succeeded"]
    assert summary["coverage"][0] > 1.05 * summary["coverage_0"], summary
    assert (tmp_path / "graph.png").stat().st_size > 10_000
