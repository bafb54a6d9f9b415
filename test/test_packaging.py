"""Packaging: every package would build with colcon and run with ros2 run on a ROS 2 install."""

from __future__ import annotations

import shutil

import pytest

from conftest import REPO_ROOT

PACKAGES = sorted(p.name for p in (REPO_ROOT / "src").iterdir() if (p / "package.xml").exists())
EXPECTED = {"medor_msgs", "medor_core", "medor_sim_bridge", "medor_perception", "medor_dynamics", "medor_planner"}


def test_layout_has_every_package_of_the_design():
    assert set(PACKAGES) == EXPECTED
    assert not (REPO_ROOT / "setup.py").exists(), "no setup.py at the repository root (DESIGN.md section 2)"


@pytest.mark.parametrize("package", PACKAGES)
def test_package_is_buildable_and_its_console_scripts_import(package, tools_path):
    from check_packaging import package_problems

    assert package_problems(REPO_ROOT / "src" / package) == []


@pytest.mark.parametrize("package", sorted(EXPECTED - {"medor_msgs"}))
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
