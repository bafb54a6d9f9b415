"""colcon builds the whole workspace as on a ROS 2 install, and a node runs from its install space.

The venv is the underlay (what ``/opt/ros/jazzy`` is on a robot): AMENT_PREFIX_PATH and
CMAKE_PREFIX_PATH are its prefix, and medor_msgs (ament_cmake, rosidl) is configured as
tools/build_interfaces.py does it (the venv's cmake and ninja, the venv's Python, no tests). That
script has already pointed the ROS wheels' CMake exports at this interpreter (``make setup``).

Choices (colcon 0.3.0 of colcon-common-extensions, colcon-core 0.21.3):
- colcon's default isolated layout (``install/<package>/...``), no ``--merge-install``, and no
  ``--symlink-install``: files are copied, so the import check below means something, and the
  ``setup.py develop --editable`` step that setuptools >= 80 no longer has is not used.
  (colcon-core caps setuptools < 80 for that step, colcon/colcon-core#696, so the lock pins 79.)
- colcon-ros (from colcon-common-extensions) reads package.xml and builds ament_python packages
  with ``setup.py egg_info / build / install`` into the build and install bases, not the source.
- ``--parallel-workers 1``: a 2-core CI machine; the build is dominated by medor_msgs' C code.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO_ROOT, stop_process

VENV = Path(sys.prefix)
PACKAGES = sorted(p.name for p in (REPO_ROOT / "src").iterdir() if (p / "package.xml").exists())


def tail(text: str, lines: int = 60) -> str:
    return "\n".join(text.splitlines()[-lines:])


def underlay_env(tmp_path: Path) -> dict[str, str]:
    """This process's environment with the venv as the only underlay and no colcon user settings."""
    env = dict(os.environ)
    for variable in ("COLCON_PREFIX_PATH", "COLCON_DEFAULTS_FILE", "PYTHONPATH", "AMENT_CURRENT_PREFIX"):
        env.pop(variable, None)
    env["AMENT_PREFIX_PATH"] = str(VENV)
    env["CMAKE_PREFIX_PATH"] = str(VENV)
    env["PATH"] = f"{VENV / 'bin'}{os.pathsep}{env.get('PATH', '')}"  # the venv's cmake and ninja
    env["COLCON_HOME"] = str(tmp_path / "colcon_home")  # no ~/.colcon/defaults.yaml or mixins
    return env


def sourced(install: Path, command: list[str]) -> list[str]:
    """``command`` in the environment that ``source install/setup.bash`` gives (as on a robot)."""
    return ["bash", "-c", f"source {shlex.quote(str(install / 'setup.bash'))} && exec {shlex.join(command)}"]


def test_colcon_builds_the_workspace_and_a_node_runs_from_the_install_space(tmp_path, ros_context):
    import rclpy
    from medor_msgs.srv import PredictRollouts

    started = time.monotonic()
    # A copy of src/: the build then depends on nothing else in the checkout, and the source the
    # venv's editable installs point at (REPO_ROOT/src) is neither the build's source nor its output.
    src = tmp_path / "src"
    shutil.copytree(REPO_ROOT / "src", src, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__", "build"))
    build, install, log = tmp_path / "build", tmp_path / "install", tmp_path / "log"
    env = underlay_env(tmp_path)
    command = [
        str(VENV / "bin" / "colcon"), "--log-base", str(log), "build",
        "--base-paths", str(src), "--build-base", str(build), "--install-base", str(install),
        "--parallel-workers", "1",
        # output grouped per package into the captured text; no desktop notification or status line
        "--event-handlers", "console_cohesion+", "console_direct-", "desktop_notification-", "status-",
        "terminal_title-",
        "--cmake-args", "-G", "Ninja", f"-DCMAKE_MAKE_PROGRAM={VENV / 'bin' / 'ninja'}",
        f"-DPython3_EXECUTABLE={VENV / 'bin' / 'python'}", "-DBUILD_TESTING=OFF", "-DCMAKE_BUILD_TYPE=Release",
    ]
    result = subprocess.run(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, timeout=480)
    built_in = time.monotonic() - started
    assert result.returncode == 0, f"colcon build failed ({built_in:.0f} s):\n{tail(result.stdout)}"
    assert f"{len(PACKAGES)} packages finished" in result.stdout, tail(result.stdout)
    for package in PACKAGES:
        assert (install / package / "share" / package / "package.xml").is_file(), package

    executable = install / "medor_dynamics" / "lib" / "medor_dynamics" / "dynamics_node"
    params = install / "medor_dynamics" / "share" / "medor_dynamics" / "config" / "dynamics.yaml"
    assert executable.is_file() and os.access(executable, os.X_OK), sorted(os.listdir(executable.parent.parent))
    assert params.is_file()

    # The run environment: the venv as underlay, then install/setup.bash on top of it. The pytest
    # process was re-executed once by the ROS wheels' bootstrapper (ros_wheels_bootstrapper.pth sets
    # LD_LIBRARY_PATH and _ROS_WHEELS_BOOTSTRAP_COMPLETE), so children inherit LD_LIBRARY_PATH as is
    # and setup.bash's install/medor_msgs/lib stays in front of the venv's copies of those libraries.
    run_env = underlay_env(tmp_path)
    run_env.pop("CMAKE_PREFIX_PATH")
    where = subprocess.run(sourced(install, [sys.executable, "-c", (
        "import ament_index_python, medor_core, medor_dynamics, medor_msgs\n"
        "for module in (medor_core, medor_dynamics, medor_msgs): print(module.__file__)\n"
        "print(ament_index_python.get_package_share_directory('medor_dynamics'))")]),
        env=run_env, capture_output=True, text=True, timeout=120)
    assert where.returncode == 0, where.stderr
    for path in where.stdout.split():
        assert Path(path).is_relative_to(install), f"{path} is not in the install space {install}"

    # PYTHONVERBOSE: the node itself says from which file it loaded each module (into a file, not a
    # pipe: its output is large and a full pipe would block it).
    node_log = tmp_path / "dynamics_node.log"
    with node_log.open("w") as out:
        process = subprocess.Popen(sourced(install, [str(executable), "--ros-args", "--params-file", str(params)]),
                                   env={**run_env, "PYTHONVERBOSE": "1"}, stdout=out, stderr=subprocess.STDOUT)
    node = rclpy.create_node("test_colcon_build", context=ros_context)
    try:
        client = node.create_client(PredictRollouts, "/medor/predict_rollouts")
        ready = client.wait_for_service(timeout_sec=60.0)
        maps = Path(f"/proc/{process.pid}/maps").read_text() if process.poll() is None else ""
    finally:
        node.destroy_node()
        # 0.5 s alone; a clean-clone CI beside an evaluation on 2 cores once took over 15 s
        stop_process(process, grace_s=60.0)
    output = node_log.read_text(errors="replace")
    assert ready, f"/medor/predict_rollouts not available within 60 s:\n{tail(output)}"
    assert process.returncode == 0, f"dynamics_node exited with {process.returncode} on SIGINT:\n{tail(output)}"

    loaded = [line.split()[-1].strip("'") for line in output.splitlines()
              if line.startswith("# code object from ") and "medor_" in line]
    for package in ("medor_dynamics", "medor_core", "medor_msgs"):
        from_package = [path for path in loaded if f"/{package}/" in path]
        assert from_package, f"the node loaded no module of {package}:\n{tail(output)}"
        outside = [path for path in from_package if not Path(path).is_relative_to(install / package)]
        assert not outside, f"the node loaded {package} from outside the install space: {outside[:5]}"
    # The message libraries medor_msgs' Python extensions link and rmw loads come from the install space too.
    libraries = {line.split()[-1] for line in maps.splitlines() if "medor_msgs" in line.split()[-1]}
    assert libraries and all(Path(lib).is_relative_to(install / "medor_msgs") for lib in libraries), sorted(libraries)
    print(f"colcon build {built_in:.0f} s, whole test {time.monotonic() - started:.0f} s")
