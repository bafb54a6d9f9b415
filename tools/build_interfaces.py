"""Build the rosidl interface package src/medor_msgs into the active virtual environment.

There is no colcon in the venv, so this does by hand what colcon would do for one ament_cmake
package (recipe verified in DESIGN.md section 3):

1. The ROS 2 wheels' exported CMake targets hard-code their build host's Python and numpy include
   directories (``/opt/python/cp3XX-cp3XX/...``); rewrite those strings in
   ``$VIRTUAL_ENV/share/**/*.cmake`` to this interpreter's directories (idempotent).
2. Configure with CMake (Ninja generator) and install into the venv prefix.

Usage: ``.venv/bin/python tools/build_interfaces.py [--package src/medor_msgs] [--build-dir build]``
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
# e.g. /opt/python/cp311-cp311/include/python3.11 and
#      /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include
_HOST_PYTHON_INCLUDE = re.compile(r"/opt/python/cp3\d+-cp3\d+/include/python3\.\d+")
_HOST_NUMPY_INCLUDE = re.compile(
    r"/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/(?:_core|core)/include"
)


def fail(message: str) -> None:
    print(f"build_interfaces: error: {message}", file=sys.stderr)
    raise SystemExit(1)


def venv_prefix() -> Path:
    if sys.prefix == sys.base_prefix:
        fail("run this with the virtual environment's python (.venv/bin/python), not the system one")
    return Path(sys.prefix)


def rewrite_cmake_include_paths(prefix: Path) -> int:
    """Point the wheels' CMake exports at this interpreter's include dirs; returns files changed."""
    import numpy

    python_include = sysconfig.get_paths()["include"]
    numpy_include = numpy.get_include()
    changed = 0
    for cmake_file in (prefix / "share").rglob("*.cmake"):
        text = cmake_file.read_text(errors="surrogateescape")
        if "/opt/python/" not in text:
            continue
        new_text = _HOST_NUMPY_INCLUDE.sub(numpy_include, text)
        new_text = _HOST_PYTHON_INCLUDE.sub(python_include, new_text)
        if new_text != text:
            tmp = cmake_file.with_suffix(cmake_file.suffix + ".tmp")
            tmp.write_text(new_text, errors="surrogateescape")
            os.replace(tmp, cmake_file)
            changed += 1
    return changed


def find_tool(name: str, prefix: Path) -> str:
    """Prefer the venv's PyPI build of a tool, then the system's."""
    candidate = prefix / "bin" / name
    if candidate.exists():
        return str(candidate)
    found = shutil.which(name)
    if found is None:
        fail(f"'{name}' not found: install it (pip install {name}) or with the system package manager")
    return found


def build(package_dir: Path, build_root: Path, prefix: Path) -> None:
    build_dir = build_root / package_dir.name
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["CMAKE_PREFIX_PATH"] = str(prefix)
    cmake = find_tool("cmake", prefix)
    ninja = find_tool("ninja", prefix)
    configure = [
        cmake, "-S", str(package_dir), "-B", str(build_dir), "-G", "Ninja",
        f"-DCMAKE_MAKE_PROGRAM={ninja}",
        f"-DCMAKE_INSTALL_PREFIX={prefix}",
        f"-DPython3_EXECUTABLE={prefix / 'bin' / 'python'}",
        "-DBUILD_TESTING=OFF",
        "-DCMAKE_BUILD_TYPE=Release",
    ]
    # an interface removed from the package must not linger in the venv from an earlier build
    for installed in (prefix / "share" / package_dir.name,
                      Path(sysconfig.get_paths()["purelib"]) / package_dir.name):
        shutil.rmtree(installed, ignore_errors=True)
    for command in (configure, [ninja, "-C", str(build_dir), "install"]):
        print("+", " ".join(command), flush=True)
        result = subprocess.run(command, env=env)
        if result.returncode != 0:
            fail(f"command failed with exit code {result.returncode}: {' '.join(command)}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--package", type=Path, default=REPO_ROOT / "src" / "medor_msgs")
    parser.add_argument("--build-dir", type=Path, default=REPO_ROOT / "build")
    args = parser.parse_args(argv)
    prefix = venv_prefix()
    if not (args.package / "package.xml").exists():
        fail(f"{args.package}/package.xml not found")
    changed = rewrite_cmake_include_paths(prefix)
    print(f"build_interfaces: rewrote host include paths in {changed} CMake files")
    build(args.package.resolve(), args.build_dir.resolve(), prefix)
    print(f"build_interfaces: installed {args.package.name} into {prefix}")


if __name__ == "__main__":
    main()
