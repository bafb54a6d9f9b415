"""medor_core.service_calls: a call whose answer is lost is sent again, and a dead peer stops the wait."""

from __future__ import annotations

from concurrent.futures import Future

import pytest

from medor_core.service_calls import call_until_answered


class LosingClient:
    """A service client whose first ``lost`` answers never come (as Fast DDS drops them for a fresh node)."""

    def __init__(self, lost: int):
        self.lost, self.sent, self.removed = lost, [], []

    def call_async(self, request) -> Future:
        future = Future()
        self.sent.append(request)
        if len(self.sent) > self.lost:
            future.set_result(f"answer to {request}")
        return future

    def remove_pending_request(self, future) -> None:
        self.removed.append(future)


class IdleExecutor:
    def __init__(self):
        self.spins = 0

    def spin_once(self, timeout_sec: float) -> None:
        self.spins += 1


def test_a_lost_answer_is_asked_again_until_one_comes_and_the_lost_calls_are_dropped():
    client, count = LosingClient(lost=2), iter(range(10))
    answer = call_until_answered(IdleExecutor(), client, lambda: f"request {next(count)}", timeout_s=5.0,
                                 attempt_s=0.05)
    assert answer == "answer to request 2" and client.sent == ["request 0", "request 1", "request 2"]
    assert len(client.removed) == 2  # the two unanswered calls are no longer pending


def test_no_answer_within_the_time_out_is_none_and_a_failing_check_stops_the_wait():
    executor = IdleExecutor()
    assert call_until_answered(executor, LosingClient(lost=10**6), lambda: "reset", timeout_s=0.2,
                               attempt_s=0.05) is None
    assert executor.spins > 0

    def dead():
        raise RuntimeError("sim_node exited")

    with pytest.raises(RuntimeError, match="sim_node exited"):
        call_until_answered(IdleExecutor(), LosingClient(lost=1), lambda: "reset", 5.0, 0.05, check=dead)
