"""Packaging: every package would build with colcon and run with ros2 run on a ROS 2 install."""

from __future__ import annotations

import shutil

import pytest

from conftest import REPO_ROOT

PACKAGES = sorted(p.name for p in (REPO_ROOT / "src").iterdir() if (p / "package.xml").exists())
EXPECTED = {"medor_msgs", "medor_core", "medor_sim_bridge", "medor_perception", "medor_dynamics", "medor_planner",
            "medor_bringup"}
PYTHON_PACKAGES = sorted(EXPECTED - {"medor_msgs"})


def test_layout_has_every_package_of_the_design():
    assert set(PACKAGES) == EXPECTED
    assert not (REPO_ROOT / "setup.py").exists(), "no setup.py at the repository root (DESIGN.md section 2)"


@pytest.mark.parametrize("package", PACKAGES)
def test_package_is_buildable_and_its_console_scripts_import(package, tools_path):
    from check_packaging import package_problems

    assert package_problems(REPO_ROOT / "src" / package) == []


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_package_xml_declares_exactly_what_the_package_imports(package, tools_path):
    """Every import has its <exec_depend>, every exec dependency is imported (or allow-listed), and
    no package imports what DESIGN forbids (package_problems runs this too; here it is by name)."""
    from check_packaging import import_problems

    assert import_problems(REPO_ROOT / "src" / package) == []


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_installed_entry_points_match_setup_py(package, tools_path):
    """The venv's editable install is in step with setup.py (else make setup was not re-run)."""
    import importlib.metadata

    from check_packaging import console_scripts

    installed = {ep.name: ep.value for ep in importlib.metadata.distribution(package).entry_points
                 if ep.group == "console_scripts"}
    assert installed == console_scripts(REPO_ROOT / "src" / package)


def test_checker_reports_a_broken_package(tmp_path, tools_path):
    """The checker is not vacuous: break a copy of a real package in every way it checks."""
    from check_packaging import package_problems

    broken = tmp_path / "medor_core"
    shutil.copytree(REPO_ROOT / "src" / "medor_core", broken, ignore=shutil.ignore_patterns("*.egg-info"))
    (broken / "resource" / "medor_core").unlink()
    (broken / "setup.cfg").write_text("[develop]\nscript_dir=$base/bin\n")
    setup_py = (broken / "setup.py").read_text()
    setup_py = setup_py.replace('"console_scripts": []', '"console_scripts": ["ghost = medor_core.no_such_module:main"]')
    (broken / "setup.py").write_text(setup_py)
    problems = "\n".join(package_problems(broken))
    assert "missing marker file resource/medor_core" in problems
    assert "[develop] script_dir is '$base/bin'" in problems
    assert "[install] install_scripts is None" in problems
    assert "console script ghost: cannot import medor_core.no_such_module" in problems


def test_checker_reports_an_invalid_package_xml(tmp_path, tools_path):
    from check_packaging import package_problems

    broken = tmp_path / "medor_core"
    shutil.copytree(REPO_ROOT / "src" / "medor_core", broken, ignore=shutil.ignore_patterns("*.egg-info"))
    xml = (broken / "package.xml").read_text().replace('email="medor-dev@example.com"', 'email="nobody"')
    (broken / "package.xml").write_text(xml)
    assert "package.xml" in package_problems(broken)[0]


def broken_copy(tmp_path, package):
    copy = tmp_path / package
    shutil.copytree(REPO_ROOT / "src" / package, copy, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    return copy


def test_checker_reports_undeclared_and_unused_dependencies(tmp_path, tools_path):
    """The checker is not vacuous: imports of every kind in a module written into a copy of medor_core."""
    from check_packaging import package_problems

    broken = broken_copy(tmp_path, "medor_core")
    (broken / "medor_core" / "extra.py").write_text(
        "import json\n"                        # stdlib: no dependency
        "from . import types\n"                # relative: no dependency
        "from medor_core import codecs\n"      # the package itself
        "from nav_msgs.msg import Odometry\n"  # a ROS package, undeclared
        "\n\n"
        "def lazy():\n"
        "    import tqdm.auto\n"               # a lazy import of a rosdep library, undeclared
        "    import pandas\n"                  # a library the checker has no key for
        "    return importlib.import_module('skimage.io')\n")
    xml = (broken / "package.xml").read_text()
    xml = xml.replace("<exec_depend>python3-yaml</exec_depend>",
                      "<exec_depend>python3-yaml</exec_depend>\n  <exec_depend>python3-trimesh-unused</exec_depend>"
                      "\n  <exec_depend>rosidl_default_runtime</exec_depend>")
    (broken / "package.xml").write_text(xml)
    # only what the edits added (the real package's own problems, if any, fail the test above)
    baseline = set(package_problems(REPO_ROOT / "src" / "medor_core", import_scripts=False))
    problems = [problem for problem in package_problems(broken, import_scripts=False) if problem not in baseline]
    text = "\n".join(problems)
    assert "medor_core/extra.py:4 imports nav_msgs, but package.xml has no <exec_depend>nav_msgs</exec_depend>" in text
    assert "medor_core/extra.py:8 imports tqdm, but package.xml has no <exec_depend>python3-tqdm</exec_depend>" in text
    assert "medor_core/extra.py:10 imports skimage, but package.xml has no <exec_depend>python3-skimage" in text
    assert "medor_core/extra.py:9 imports pandas, which check_packaging cannot map" in text
    assert "declares exec dependency python3-trimesh-unused but no module of medor_core/ imports it" in text
    assert "rosidl_default_runtime" not in text, "allow-listed as needed at run time without an import"
    assert not any(word in text for word in ("json", "types", "codecs")), text
    assert len(problems) == 5, text


def test_checker_reports_forbidden_imports(tmp_path, tools_path):
    """DESIGN: robot-side packages never import the simulator; medor_core imports no medor package
    but medor_msgs. Declared or not, lazy or not, such an import is reported."""
    from check_packaging import package_problems

    dynamics = broken_copy(tmp_path, "medor_dynamics")
    (dynamics / "medor_dynamics" / "cheat.py").write_text(
        "def ground_truth():\n    from medor_sim_bridge.world import make_world\n    return make_world\n")
    xml = (dynamics / "package.xml").read_text()
    (dynamics / "package.xml").write_text(
        xml.replace("<exec_depend>rclpy</exec_depend>", "<exec_depend>rclpy</exec_depend>\n"
                    "  <exec_depend>medor_sim_bridge</exec_depend>"))
    problems = "\n".join(package_problems(dynamics, import_scripts=False))
    assert ("medor_dynamics: medor_dynamics/cheat.py:2 imports medor_sim_bridge: robot-side packages never "
            "import the simulator") in problems
    assert "no <exec_depend>medor_sim_bridge" not in problems, "declared: only the design rule is broken"

    core = broken_copy(tmp_path / "core", "medor_core")
    (core / "medor_core" / "shortcut.py").write_text("import medor_dynamics.xpbd\nimport medor_sim_bridge\n")
    problems = "\n".join(package_problems(core, import_scripts=False))
    assert ("medor_core: medor_core/shortcut.py:1 imports medor_dynamics: medor_core imports no medor package but "
            "medor_msgs") in problems
    assert "medor_core/shortcut.py:2 imports medor_sim_bridge: robot-side packages never import" in problems
    assert "shortcut.py:1 imports medor_dynamics, but package.xml has no <exec_depend>medor_dynamics" in problems
