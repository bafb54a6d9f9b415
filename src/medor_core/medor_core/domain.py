"""A ROS domain id that no other medor run on this machine holds, claimed with a file lock.

Test runs and medor-eval's workers each start their own nodes and must not hear each other. Picking
the domain from the process id (as they did) collides: a test run and an evaluation on one machine
once shared domain 20, and the test's stand-in dynamics service answered the evaluation's planner.
DDS cannot say whether a domain is in use before joining it, so the claim is a lock file per id
(``<tmp>/medor-ros-domain-<id>.lock``, ``flock``): held while the claiming process lives, released by
the kernel when it exits, however it exits. Only medor processes take these locks; graphs of other
software are kept apart by ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the ids they use.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path
from typing import IO

# With Fast DDS's default port mapping, ids up to 101 are valid on one machine; 0 is left to people's
# own graphs (it is the default), and ids are taken from 1 upwards.
FIRST_DOMAIN_ID = 1
LAST_DOMAIN_ID = 101

_held: dict[Path, IO] = {}  # lock path -> the open lock file of this process's claim (closing releases it)


def lock_path(domain_id: int, lock_dir: Path | None = None) -> Path:
    return Path(lock_dir or tempfile.gettempdir()) / f"medor-ros-domain-{domain_id}.lock"


def claim_domain(preferred: int | None = None, lock_dir: Path | None = None) -> int:
    """Claim a free domain id, starting the search at ``preferred``; held until :func:`release_domain`
    or the end of this process. Raises RuntimeError when every id from 1 to 101 is held."""
    count = LAST_DOMAIN_ID - FIRST_DOMAIN_ID + 1
    start = (preferred if preferred is not None else FIRST_DOMAIN_ID) - FIRST_DOMAIN_ID
    for offset in range(count):
        domain_id = FIRST_DOMAIN_ID + (start + offset) % count
        path = lock_path(domain_id, lock_dir)
        if path in _held:
            continue
        handle = open(path, "a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        _held[path] = handle
        return domain_id
    raise RuntimeError(f"every ROS domain id from {FIRST_DOMAIN_ID} to {LAST_DOMAIN_ID} is held by another "
                       f"medor process (lock files {lock_path(0, lock_dir).parent}/medor-ros-domain-*.lock)")


def release_domain(domain_id: int, lock_dir: Path | None = None) -> None:
    """Give a claimed id back (closing its lock file releases the lock)."""
    handle = _held.pop(lock_path(domain_id, lock_dir), None)
    if handle is not None:
        handle.close()
