"""Node processes for the runners (there is no launch system): start one per node, watch, stop.

``start_node`` runs ``python -m <module> --ros-args --params-file <the package's installed config>
-p name:=value ...`` with its output in a log file, in its own session (a Ctrl-C in the terminal
reaches the runner, which stops the nodes in order) and set to receive SIGTERM when the runner dies
(Linux ``PR_SET_PDEATHSIG``: a runner killed with SIGKILL leaves no node behind); ``stop_nodes``
sends SIGINT (rclpy shuts the node down and its main() joins the workers), then SIGKILL after a
grace period.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from medor_core.paths import package_config

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (no-op where prctl is missing)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass

#: The graph's nodes: name -> (package, module, config file).
NODES = {
    "sim_node": ("medor_sim_bridge", "medor_sim_bridge.sim_node", "sim.yaml"),
    "dynamics_node": ("medor_dynamics", "medor_dynamics.dynamics_node", "dynamics.yaml"),
    "planner_node": ("medor_planner", "medor_planner.planner_node", "planner.yaml"),
    "perception_node": ("medor_perception", "medor_perception.perception_node", "perception.yaml"),
}


@dataclass
class NodeProcess:
    name: str
    process: subprocess.Popen
    log: Path

    def tail(self, lines: int = 15) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])

    def exited(self) -> bool:
        return self.process.poll() is not None


def node_command(name: str, overrides: dict, params_file: Path | None = None) -> list[str]:
    package, module, config = NODES[name]
    params_file = params_file or package_config(package, config)
    command = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file)]
    for key, value in overrides.items():
        command += ["-p", f"{key}:={value}"]
    return command


def start_node(name: str, overrides: dict, log_dir: Path, params_file: Path | None = None,
               env: dict | None = None) -> NodeProcess:
    """Start node ``name`` of NODES with ``overrides`` (parameter -> value); output to ``log_dir/<name>.log``."""
    log = Path(log_dir) / f"{name}.log"
    with log.open("w") as out:
        process = subprocess.Popen(node_command(name, overrides, params_file), stdout=out, stderr=subprocess.STDOUT,
                                   start_new_session=True, env={**os.environ, **(env or {})},
                                   preexec_fn=_die_with_parent)
    return NodeProcess(name, process, log)


def start_program(name: str, command: list[str], log_dir: Path) -> NodeProcess:
    """Start any other program of the graph (the recorder) the same way."""
    log = Path(log_dir) / f"{name}.log"
    with log.open("w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                   preexec_fn=_die_with_parent)
    return NodeProcess(name, process, log)


def stop_nodes(nodes: list[NodeProcess], grace_s: float = 15.0) -> None:
    for node in nodes:
        if node.process.poll() is None:
            node.process.send_signal(signal.SIGINT)
    for node in nodes:
        try:
            node.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            node.process.kill()
            node.process.wait()


def parse_node_params(items: list[str], parser, flag: str) -> dict:
    """``NAME:=VALUE`` items of a runner's ``--*-param`` flag as node parameter overrides (strings)."""
    params = {}
    for item in items:
        name, separator, value = item.partition(":=")
        if not separator or not name:
            parser.error(f"{flag} {item!r}: expected NAME:=VALUE")
        params[name] = value
    return params
