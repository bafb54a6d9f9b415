"""Where installed package data lives: ``share/<package>/config`` through the ament index.

On a ROS install (colcon, ``source install/setup.bash``) ``AMENT_PREFIX_PATH`` lists the prefixes.
In the project's venv nothing is sourced: then the venv itself is the prefix (``make setup`` links
each package's ament-index marker, package.xml and config/ into ``.venv/share``, as colcon's
``--symlink-install`` does), and ``AMENT_PREFIX_PATH`` is set to it for this process and the node
processes it starts.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def package_share(package: str) -> Path:
    """``<prefix>/share/<package>``; raises LookupError naming the package when it is not installed."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    if not os.environ.get("AMENT_PREFIX_PATH"):
        os.environ["AMENT_PREFIX_PATH"] = sys.prefix
    try:
        return Path(get_package_share_directory(package))
    except PackageNotFoundError:
        raise LookupError(f"package '{package}' is not in the ament index of {os.environ['AMENT_PREFIX_PATH']} "
                          "(run make setup, or source the install space)") from None


def package_config(package: str, file_name: str) -> Path:
    """The installed ``share/<package>/config/<file_name>``."""
    path = package_share(package) / "config" / file_name
    if not path.is_file():
        raise LookupError(f"{path}: no such config file of package '{package}'")
    return path
