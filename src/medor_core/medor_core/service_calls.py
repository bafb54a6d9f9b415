"""A service call that is sent again when its answer does not come: the first call to a fresh node.

``wait_for_service`` says only that the client has matched the server. Fast DDS drops a response
when the server has not matched the client's response reader within 100 ms of sending it ("client
will not receive response", ros2/rmw_fastrtps#390), which a loaded 2-core machine can take just
after start-up: the call then never completes. :func:`call_until_answered` sends the request again
after ``attempt_s`` without an answer, until one comes. Only for requests that are harmless to
repeat (a reset to the same state, a refused request).
"""

from __future__ import annotations

import time
from typing import Callable


def call_until_answered(executor, client, make_request: Callable[[], object], timeout_s: float,
                        attempt_s: float = 10.0, check: Callable[[], None] = lambda: None):
    """Send ``make_request()`` through ``client`` (spinning ``executor``) until one is answered; returns
    the answer, or None when none came within ``timeout_s``. ``check()`` is called while waiting and
    may raise to stop (a node that died). The caller waits for the service first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        future = client.call_async(make_request())
        attempt_end = min(deadline, time.monotonic() + attempt_s)
        while not future.done() and time.monotonic() < attempt_end:
            check()
            executor.spin_once(timeout_sec=0.05)
        if future.done():
            return future.result()
        client.remove_pending_request(future)  # its answer, should it come after all, is not wanted
    return None
