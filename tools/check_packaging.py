"""Check that every package under src/ builds with colcon and runs with ``ros2 run`` on a ROS 2 install.

For each package: package.xml parses with catkin_pkg (format 3, valid maintainer e-mail, build type);
for ament_python packages also: ``resource/<pkg>`` marker, setup.cfg ``script_dir`` and
``install_scripts`` = ``$base/lib/<pkg>``, setup.py installs the marker and package.xml, and every
console script ``name = module:main`` imports and has a callable ``main``.

Dependencies of ament_python packages (``import_problems``): every ``.py`` file of the package's
Python module is parsed with ``ast`` and its absolute imports collected (lazy imports inside
functions and ``importlib.import_module("literal")`` included; the stdlib, ``__future__``, relative
imports and the package itself left out). Each imported top-level module is mapped to the
package.xml key that provides it (``module_key``) and the checker reports

- an import without a matching ``<depend>`` / ``<exec_depend>`` (naming the file, line and module),
- a declared exec dependency that nothing imports, unless ``RUN_TIME_ONLY`` lists it with a reason,
- a forbidden import (DESIGN): a robot-side package importing medor_sim_bridge, or medor_core
  importing a medor package other than medor_msgs,
- an import the checker cannot map, and a pip-only library missing from requirements-libs.in.

Usage: ``python tools/check_packaging.py [src]``: prints the problems, exits 1 if there are any.
"""

from __future__ import annotations

import ast
import configparser
import functools
import importlib
import os
import re
import sys
from pathlib import Path

from catkin_pkg.package import InvalidPackage, parse_package

REPO_ROOT = Path(__file__).resolve().parent.parent
REQUIREMENTS_LIBS = REPO_ROOT / "requirements-libs.in"

# Third-party Python modules -> rosdep keys. Checked against rosdistro's rosdep/python.yaml
# (ros/rosdistro master at 8468e88, 2026-08-22): all of these keys exist there and resolve on
# Ubuntu 24.04 noble, Jazzy's platform. python3-torch is Ubuntu's python3-torch (not in bionic and
# focal); the venv and requirements-libs.in pin torch==2.13.0 from PyPI.
ROSDEP_KEYS = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "matplotlib": "python3-matplotlib",
    "tqdm": "python3-tqdm",
    "cv2": "python3-opencv",
    "yaml": "python3-yaml",
    "torch": "python3-torch",
    "skimage": "python3-skimage",
    "catkin_pkg": "python3-catkin-pkg",
    "pytest": "python3-pytest",
}
# Third-party Python modules without a rosdep key that installs on noble -> their name in
# requirements-libs.in (``python3 -m pip install -r requirements-libs.in``; package.xml says so in a
# comment). Not in python.yaml: python3-pybullet, python3-mujoco, python3-trimesh, python3-libigl,
# python3-rosbags. python3-open3d is there but null on noble (Ubuntu 24.04 has no open3d package).
# python.yaml does have pip keys python3-{open3d,pybullet,mujoco,trimesh,rosbags}-pip (rosdep runs pip
# for them); they are not used here: bloom cannot turn them into Debian dependencies of a release,
# and requirements-libs.in already pins what the venv runs.
PIP_ONLY = {
    "open3d": "open3d",
    "pybullet": "pybullet",
    "mujoco": "mujoco",
    "trimesh": "trimesh",
    "igl": "libigl",
    "rosbags": "rosbags",
}
# ROS packages whose Python module has another name than the package (the rest import under theirs).
ROS_MODULE_PACKAGES = {"tf2_ros": "tf2_ros_py"}

# Declared exec dependencies that no module imports but that are needed at run time, with the
# reason: {package or "*": {key: reason}}.
RUN_TIME_ONLY: dict[str, dict[str, str]] = {
    "*": {
        "rosidl_default_runtime": "runtime of generated interfaces, loaded by rclpy, never imported",
        "rmw_implementation": "the middleware, loaded by rcl at rclpy.init(), never imported",
    },
    "medor_bringup": {
        "medor_dynamics": "medor-graph starts dynamics_node as a process (python -m), never imports it",
        "medor_planner": "medor-graph starts planner_node as a process (python -m), never imports it",
        # medor-replay imports each recorded topic's message module by its type name
        # (bag.message_class: importlib.import_module(f"{package}.msg")); the graph's topics use these:
        "geometry_msgs": "message types of the graph's topics, imported by name by medor-replay",
        "std_msgs": "message types of the graph's topics, imported by name by medor-replay",
        "visualization_msgs": "message types of the graph's topics, imported by name by medor-replay",
    },
}

# DESIGN: the robot-side packages never import the simulator; medor_core (the shared library) imports
# only ROS interface packages / rclpy, and of the medor packages only medor_msgs.
SIMULATOR = "medor_sim_bridge"
ROBOT_SIDE = ("medor_core", "medor_perception", "medor_dynamics", "medor_planner")
CORE = "medor_core"
CORE_MAY_IMPORT = {"medor_msgs"}


def setup_keywords(setup_py: Path) -> dict:
    """The literal keyword arguments of the ``setup(...)`` call in setup.py (names resolved to
    module-level string constants)."""
    tree = ast.parse(setup_py.read_text(), filename=str(setup_py))
    constants = {node.targets[0].id: node.value.value for node in tree.body
                 if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)
                 and isinstance(node.value, ast.Constant)}

    class Resolve(ast.NodeTransformer):
        def visit_Name(self, node):
            return ast.Constant(constants[node.id]) if node.id in constants else node

    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setup":
            keywords = {}
            for keyword in node.keywords:
                try:
                    keywords[keyword.arg] = ast.literal_eval(_fold(Resolve().visit(keyword.value)))
                except ValueError:
                    keywords[keyword.arg] = None  # not a literal (e.g. find_packages())
            return keywords
    raise ValueError(f"{setup_py}: no setup(...) call")


def _fold(node):
    """Fold string concatenations ('a' + 'b') so that literal_eval accepts them."""
    class Fold(ast.NodeTransformer):
        def visit_BinOp(self, op):
            self.generic_visit(op)
            if isinstance(op.op, ast.Add) and isinstance(op.left, ast.Constant) and isinstance(op.right, ast.Constant):
                return ast.Constant(op.left.value + op.right.value)
            return op
    return Fold().visit(node)


def console_scripts(package_dir: Path) -> dict[str, str]:
    """``{executable: "module:function"}`` declared in the package's setup.py."""
    scripts = (setup_keywords(package_dir / "setup.py").get("entry_points") or {}).get("console_scripts", [])
    return {name.strip(): target.strip() for name, target in (line.split("=", 1) for line in scripts)}


def package_problems(package_dir: Path, import_scripts: bool = True) -> list[str]:
    """Everything that would stop ``colcon build`` + ``ros2 run`` for this package, as messages."""
    problems: list[str] = []
    try:
        package = parse_package(str(package_dir))
    except InvalidPackage as error:
        return [f"{package_dir}/package.xml: {error}"]
    name = package.name
    if package.package_format != 3:
        problems.append(f"{name}: package.xml format is {package.package_format}, expected 3")
    if name != package_dir.name:
        problems.append(f"{name}: package name differs from its folder {package_dir.name}")
    build_type = package.get_build_type()
    if build_type == "ament_cmake":
        if not (package_dir / "CMakeLists.txt").exists():
            problems.append(f"{name}: ament_cmake package without CMakeLists.txt")
        return problems
    if build_type != "ament_python":
        return problems + [f"{name}: unexpected build type {build_type!r}"]
    if not (package_dir / "resource" / name).is_file():
        problems.append(f"{name}: missing marker file resource/{name}")
    cfg = configparser.ConfigParser()
    cfg.read(package_dir / "setup.cfg")
    for section, key in (("develop", "script_dir"), ("install", "install_scripts")):
        value = cfg.get(section, key, fallback=None)
        if value != f"$base/lib/{name}":
            problems.append(f"{name}: setup.cfg [{section}] {key} is {value!r}, expected '$base/lib/{name}'")
    if not (package_dir / "setup.py").is_file():
        return problems + [f"{name}: missing setup.py"]
    keywords = setup_keywords(package_dir / "setup.py")
    if keywords.get("name") != name:
        problems.append(f"{name}: setup.py name is {keywords.get('name')!r}")
    installed = {dest: files for dest, files in (keywords.get("data_files") or [])}
    if f"resource/{name}" not in installed.get("share/ament_index/resource_index/packages", []):
        problems.append(f"{name}: setup.py does not install resource/{name} into the ament index")
    if "package.xml" not in installed.get(f"share/{name}", []):
        problems.append(f"{name}: setup.py does not install package.xml into share/{name}")
    config_dir = package_dir / "config"
    if config_dir.is_dir():  # nodes find their config through the ament index: all of it must be installed
        for config_file in sorted(p for p in config_dir.iterdir() if p.is_file()):
            if f"config/{config_file.name}" not in installed.get(f"share/{name}/config", []):
                problems.append(f"{name}: setup.py does not install config/{config_file.name} into "
                                f"share/{name}/config")
    if not (package_dir / name / "__init__.py").is_file():
        problems.append(f"{name}: missing Python package {name}/__init__.py")
    problems.extend(import_problems(package_dir, package))
    if import_scripts:
        for executable, target in console_scripts(package_dir).items():
            module_name, _, function = target.partition(":")
            try:
                module = importlib.import_module(module_name)
            except Exception as error:  # noqa: BLE001 - any import failure is the finding
                problems.append(f"{name}: console script {executable}: cannot import {module_name}: {error}")
                continue
            if not callable(getattr(module, function or "main", None)):
                problems.append(f"{name}: console script {executable}: {module_name} has no callable {function}")
    return problems


def imported_modules(source: Path) -> list[tuple[str, int]]:
    """``(top-level module, line)`` of every absolute import in a Python file, lazy ones included."""
    tree = ast.parse(source.read_text(), filename=str(source))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, node.lineno))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and (getattr(node.func, "attr", None) == "import_module"
                   or getattr(node.func, "id", None) in ("import_module", "__import__"))):
            found.append((node.args[0].value, node.lineno))
    return [(name.split(".")[0], line) for name, line in found
            if name.split(".")[0] not in sys.stdlib_module_names and name != "__future__"]


@functools.lru_cache(maxsize=None)
def _indexed_ros_packages(prefixes: tuple[str, ...]) -> frozenset[str]:
    names = set()
    for prefix in prefixes:
        index = Path(prefix) / "share" / "ament_index" / "resource_index" / "packages"
        if index.is_dir():
            names.update(entry.name for entry in index.iterdir())
    return frozenset(names)


def ros_packages(src: Path) -> frozenset[str]:
    """ROS packages known here: the ament index of this prefix and of AMENT_PREFIX_PATH, and src/."""
    prefixes = [sys.prefix, *filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    siblings = {p.name for directory in (src, REPO_ROOT / "src") if directory.is_dir()
                for p in directory.iterdir() if (p / "package.xml").exists()}
    return _indexed_ros_packages(tuple(prefixes)) | siblings


def requirement_names(requirements: Path = REQUIREMENTS_LIBS) -> set[str]:
    """Normalised distribution names listed in a requirements file."""
    names = set()
    for line in requirements.read_text().splitlines():
        match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", line.split("#", 1)[0])
        if match:
            names.add(re.sub(r"[-_.]+", "-", match.group(1)).lower())
    return names


def module_key(module: str, known_ros_packages: frozenset[str]) -> str | None:
    """The package.xml key that provides an imported top-level module; None when not known."""
    if module in ROSDEP_KEYS:
        return ROSDEP_KEYS[module]
    if module in ROS_MODULE_PACKAGES:
        return ROS_MODULE_PACKAGES[module]
    if module in known_ros_packages:
        return module
    return None


def import_problems(package_dir: Path, package=None) -> list[str]:
    """Undeclared, unused and forbidden dependencies of an ament_python package, as messages."""
    package = package or parse_package(str(package_dir))
    name = package.name
    module_dir = package_dir / name
    declared = {dependency.name for dependency in package.exec_depends}
    known = ros_packages(package_dir.parent)
    pip_requirements = requirement_names()
    problems: list[str] = []
    used: set[str] = set()
    undeclared: dict[tuple[str, str], dict[str, int]] = {}  # (key, module) -> {file: first line}
    for source in sorted(module_dir.rglob("*.py")):
        where_file = source.relative_to(package_dir).as_posix()
        for module, line in imported_modules(source):
            if module == name:
                continue
            where = f"{where_file}:{line}"
            if module == SIMULATOR and name in ROBOT_SIDE:
                problems.append(f"{name}: {where} imports {SIMULATOR}: robot-side packages never import the "
                                "simulator (DESIGN)")
            elif name == CORE and module.startswith("medor_") and module not in CORE_MAY_IMPORT:
                problems.append(f"{name}: {where} imports {module}: medor_core imports no medor package but "
                                "medor_msgs (DESIGN)")
            if module in PIP_ONLY:
                if re.sub(r"[-_.]+", "-", PIP_ONLY[module]).lower() not in pip_requirements:
                    problems.append(f"{name}: {where} imports {module}, which has no rosdep key, and "
                                    f"{REQUIREMENTS_LIBS.name} does not list {PIP_ONLY[module]}")
                continue
            key = module_key(module, known)
            if key is None:
                problems.append(f"{name}: {where} imports {module}, which check_packaging cannot map to a "
                                "package.xml key: add it to ROSDEP_KEYS (rosdep key) or PIP_ONLY")
                continue
            used.add(key)
            if key not in declared:
                undeclared.setdefault((key, module), {}).setdefault(where_file, line)
    for (key, module), files in sorted(undeclared.items()):
        wheres = ", ".join(f"{file}:{line}" for file, line in files.items())
        problems.append(f"{name}: {wheres} imports {module}, but package.xml has no "
                        f"<exec_depend>{key}</exec_depend> (or <depend>)")
    allowed = {**RUN_TIME_ONLY.get("*", {}), **RUN_TIME_ONLY.get(name, {})}
    for key in sorted(declared - used - set(allowed)):
        problems.append(f"{name}: package.xml declares exec dependency {key} but no module of {name}/ "
                        "imports it (remove it, or list it in check_packaging.RUN_TIME_ONLY with the reason)")
    return problems


def main(argv: list[str] | None = None) -> int:
    src = Path((argv or sys.argv[1:] or [str(REPO_ROOT / "src")])[0])
    problems = [p for package_dir in sorted(src.iterdir()) if (package_dir / "package.xml").exists()
                for p in package_problems(package_dir)]
    for problem in problems:
        print(problem)
    print(f"check_packaging: {len(problems)} problems")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
