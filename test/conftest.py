"""Test-wide set-up: isolated, localhost-only DDS for this run and one torch/BLAS thread."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent

# One DDS domain per test run, claimed with a lock file so that no other test run or medor-eval on
# this machine holds it (medor_core.domain; 0 is left to people's own graphs), and discovery only on
# this machine, so parallel runs never see each other.
from medor_core.domain import claim_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(claim_domain(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def ros_context():
    """A private rclpy context, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


@pytest.fixture
def tools_path(monkeypatch):
    """Make the repository's tools/ importable."""
    monkeypatch.syspath_prepend(str(REPO_ROOT / "tools"))
    return REPO_ROOT / "tools"


def spin_until(executor, condition, timeout: float) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout`` seconds pass; returns whether it held."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return bool(condition())


def call_until_answered(executor, client, make_request, timeout: float = 60.0, attempt_s: float = 10.0):
    """Wait for the service of ``client``, then send ``make_request()`` until one is answered
    (``medor_core.service_calls``: Fast DDS may drop the first answers of a fresh node); returns the
    answer (None if none came within ``timeout``). The request must be harmless to repeat. A test's
    first call through this makes its later calls safe."""
    from medor_core.service_calls import call_until_answered as call

    deadline = time.monotonic() + timeout
    if not client.wait_for_service(timeout_sec=timeout):
        return None
    return call(executor, client, make_request, max(0.0, deadline - time.monotonic()), attempt_s)


def stop_process(process: subprocess.Popen, grace_s: float = 15.0, read: bool = True) -> str:
    """Stop a node process with SIGINT (SIGKILL after ``grace_s``); returns what it printed, if piped
    and ``read`` (False: a test's own reader thread owns the pipe; only wait for the exit)."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    finish = process.communicate if read else process.wait
    try:
        output = finish(timeout=grace_s)
    except subprocess.TimeoutExpired:
        process.kill()
        output = finish()
    return (output[0] or "") if read else ""
