"""Test-wide set-up: isolated, localhost-only DDS for this run and one torch/BLAS thread."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent

# One DDS domain per test run (0..101 are valid with the default port mapping; leave 0 to
# people's own graphs) and discovery only on this machine, so parallel runs never see each other.
os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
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


def python_executable() -> str:
    return sys.executable
