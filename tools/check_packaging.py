"""Check that every package under src/ builds with colcon and runs with ``ros2 run`` on a ROS 2 install.

For each package: package.xml parses with catkin_pkg (format 3, valid maintainer e-mail, build type);
for ament_python packages also: ``resource/<pkg>`` marker, setup.cfg ``script_dir`` and
``install_scripts`` = ``$base/lib/<pkg>``, setup.py installs the marker and package.xml, and every
console script ``name = module:main`` imports and has a callable ``main``.

Usage: ``python tools/check_packaging.py [src]``: prints the problems, exits 1 if there are any.
"""

from __future__ import annotations

import ast
import configparser
import importlib
import sys
from pathlib import Path

from catkin_pkg.package import InvalidPackage, parse_package

REPO_ROOT = Path(__file__).resolve().parent.parent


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
    if not (package_dir / name / "__init__.py").is_file():
        problems.append(f"{name}: missing Python package {name}/__init__.py")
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
