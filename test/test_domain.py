"""medor_core.domain: a claimed ROS domain id is never handed to another process until it is given back
or its holder exits."""

from __future__ import annotations

import subprocess
import sys

import pytest

from medor_core.domain import LAST_DOMAIN_ID, claim_domain, release_domain

CLAIM = "import sys; from pathlib import Path; from medor_core.domain import claim_domain; " \
        "print(claim_domain(int(sys.argv[1]), Path(sys.argv[2])))"


def claim_in_another_process(preferred: int, lock_dir) -> int:
    return int(subprocess.run([sys.executable, "-c", CLAIM, str(preferred), str(lock_dir)], check=True,
                              capture_output=True, text=True).stdout)


def test_a_held_domain_is_skipped_and_free_again_once_released(tmp_path):
    first = claim_domain(40, tmp_path)
    assert first == 40
    assert claim_in_another_process(40, tmp_path) == 41  # another process skips the held id
    assert claim_domain(40, tmp_path) == 41  # this process never claims one id twice
    release_domain(first, tmp_path)
    assert claim_in_another_process(40, tmp_path) == 40
    release_domain(41, tmp_path)


def test_a_holder_that_exits_releases_its_domain(tmp_path):
    # the child claims and exits: the kernel releases its lock, whatever the exit
    assert claim_in_another_process(LAST_DOMAIN_ID, tmp_path) == LAST_DOMAIN_ID
    assert claim_in_another_process(LAST_DOMAIN_ID, tmp_path) == LAST_DOMAIN_ID


def test_the_search_wraps_and_fails_when_every_id_is_held(tmp_path):
    held = [claim_domain(None, tmp_path) for _ in range(LAST_DOMAIN_ID)]
    try:
        assert sorted(held) == list(range(1, LAST_DOMAIN_ID + 1))
        with pytest.raises(RuntimeError, match="every ROS domain id"):
            claim_domain(50, tmp_path)
    finally:
        for domain_id in held:
            release_domain(domain_id, tmp_path)
