"""Make the venv an ament prefix for the workspace's ament_python packages (``make setup`` runs it).

``pip install -e`` installs the Python code but not a package's data files, so the venv's ament
index would not know the packages and ``share/<package>/config`` would not exist. For each
``src/<package>`` with a ``resource/<package>`` marker this links, as ``colcon build
--symlink-install`` does, into ``<venv>/share``:

- ``ament_index/resource_index/packages/<package>`` -> ``src/<package>/resource/<package>``
- ``<package>/package.xml`` -> ``src/<package>/package.xml``
- ``<package>/config`` -> ``src/<package>/config`` and ``<package>/models`` -> ``src/<package>/models``
  (when the package has them)

Symbolic links, so an edited config file takes effect without reinstalling. Idempotent.
Usage: ``.venv/bin/python tools/install_share.py [src]``
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def link(target: Path, link_path: Path) -> None:
    link_path.parent.mkdir(parents=True, exist_ok=True)
    if link_path.is_symlink() or link_path.exists():
        if link_path.is_symlink() and link_path.resolve() == target.resolve():
            return
        if link_path.is_dir() and not link_path.is_symlink():
            raise SystemExit(f"install_share: {link_path} is a directory; remove it to link {target}")
        link_path.unlink()
    os.symlink(target.resolve(), link_path)


def install(src: Path, prefix: Path) -> list[str]:
    installed = []
    for package_dir in sorted(p for p in src.iterdir() if (p / "resource" / p.name).is_file()):
        name = package_dir.name
        share = prefix / "share"
        link(package_dir / "resource" / name, share / "ament_index" / "resource_index" / "packages" / name)
        link(package_dir / "package.xml", share / name / "package.xml")
        for data in ("config", "models"):
            if (package_dir / data).is_dir():
                link(package_dir / data, share / name / data)
        installed.append(name)
    return installed


def main(argv: list[str] | None = None) -> int:
    if sys.prefix == sys.base_prefix:
        raise SystemExit("install_share: run this with the virtual environment's python (.venv/bin/python)")
    src = Path((argv or sys.argv[1:] or [str(REPO_ROOT / "src")])[0])
    names = install(src, Path(sys.prefix))
    print(f"install_share: {', '.join(names)} in the ament index of {sys.prefix}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
