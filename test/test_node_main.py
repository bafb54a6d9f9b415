"""run_node and Worker: a node ends cleanly on SIGTERM or SIGINT at any moment of its life, rclpy.init
and its constructor included, and leaves no thread behind."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import pytest

from medor_core.worker import Worker, await_job

# A node built like the real ones (a worker created before its service, timer and publisher, stopped
# by destroy_node), started once and signalled after 0.5 s, then started and signalled RUNS times in
# the same process at a random moment of its first 40 ms ("from_start": in rclpy.init, the
# constructor, between the executor's checks or in a callback) or of the 40 ms after its first
# callback ("once_up").
SIGNAL_AT_RANDOM_MOMENTS = textwrap.dedent("""
    import os, random, signal, sys, threading
    import rclpy
    from rclpy.node import Node as RosNode
    from std_srvs.srv import Trigger
    from std_msgs.msg import String
    from medor_core.node_main import run_node
    from medor_core.worker import Worker

    ARMED = []  # "once_up": the signal's timer, started by the spinning node's first callback

    class Node(RosNode):
        def __init__(self, argv):
            super().__init__("signalled")
            self.worker = Worker("signalled worker")
            self.create_service(Trigger, "signalled_trigger", lambda request, response: response)
            self.create_timer(0.002, self.tick)
            self.create_publisher(String, "signalled_topic", 1).publish(String(data="up"))

        def tick(self):
            if ARMED:
                ARMED.pop().start()
            self.worker.submit(sum, (1, 2))

        def destroy_node(self):
            self.worker.stop()
            return super().destroy_node()

    random.seed(20261217)
    which, moment, runs = getattr(signal, sys.argv[1]), sys.argv[2], int(sys.argv[3])

    def run(delay):
        timer = threading.Timer(delay, os.kill, (os.getpid(), which))
        if moment == "once_up":
            ARMED.append(timer)
        else:
            try:
                timer.start()
            except KeyboardInterrupt:  # it landed in this harness, waiting for its timer thread to start
                timer.join()  # (a loaded machine): before the node's life began, so not one of its moments
                return run(delay)
        try:
            code = run_node(Node, "signalled", ["signalled"])
            timer.join()  # a KeyboardInterrupt landing after run_node returned fails the run too
        except BaseException as error:
            code = f"{type(error).__name__}: {error}"
        return code

    # one run signalled well after its start first: it imports what the node loads lazily (message
    # type support, executor internals); an import cut short by a signal cannot be redone in the same
    # process ("cannot load module more than once per process"), which a real node never tries
    assert run(0.5) == 0
    failures = [code for code in (run(random.uniform(0.0, 0.04)) for _ in range(runs)) if code != 0]
    print("failures", len(failures), failures[:3], flush=True)
    print("threads left", [t.name for t in threading.enumerate() if t.name == "signalled worker"])
""")


def test_a_worker_starts_its_thread_with_the_first_job_and_stop_joins_it():
    idle = Worker("never used")
    assert not idle.started
    assert idle.stop(timeout=1.0)  # nothing to join: a node cut short in its constructor ends at once

    worker = Worker("used")
    order: list[int] = []
    futures = [worker.submit(order.append, i) for i in range(5)]
    assert worker.started
    assert [future.result(timeout=10.0) for future in futures] == [None] * 5
    assert order == [0, 1, 2, 3, 4]
    assert worker.stop(timeout=10.0)
    assert not any(thread.name == "used" for thread in threading.enumerate())
    assert worker.submit(order.append, 5).cancelled()  # a stopped worker takes no more jobs


class CountingExecutor:
    """Stands in for the rclpy executor whose ``wake()`` the hand-over calls (nothing else is used)."""

    def __init__(self):
        self.wakes = 0

    def wake(self) -> None:
        self.wakes += 1


def test_an_awaited_job_wakes_the_executor_until_the_coroutine_saw_its_end():
    # rclpy drops a wake-up that comes while the awaiting task runs (it has just seen the job pending
    # and is about to yield): once, in CI, dynamics_node never answered a request. The stand-in
    # executor below never resumes the coroutine on the first wake-ups: the hand-over must repeat them.
    executor, worker = CountingExecutor(), Worker("awaited")
    release = threading.Event()
    steps = await_job(executor, worker, lambda: release.wait(10.0) and 42).__await__()
    next(steps)  # the coroutine sees the job pending and yields
    release.set()
    deadline = time.monotonic() + 10.0
    while executor.wakes < 4 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert executor.wakes >= 4  # the end's wake-up and repeats, 1, 2, 4 ... ms apart
    with pytest.raises(StopIteration) as resumed:
        next(steps)
    assert resumed.value.value == 42
    assert worker.submit(lambda: "next").result(timeout=10.0) == "next"  # the worker went on
    wakes = executor.wakes
    time.sleep(0.2)
    assert executor.wakes == wakes  # no wake-up once the coroutine saw the end

    failing = await_job(executor, worker, lambda: 1 / 0).__await__()
    deadline = time.monotonic() + 10.0
    with pytest.raises(ZeroDivisionError):  # what the job raised, raised in the coroutine
        while time.monotonic() < deadline:
            next(failing)
            time.sleep(0.001)
    assert worker.stop(timeout=10.0)
    with pytest.raises(StopIteration) as cancelled:  # a stopped worker: None at once, no wait
        next(await_job(executor, worker, lambda: 42).__await__())
    assert cancelled.value.value is None


def test_sigterm_and_sigint_at_any_moment_end_a_node_quietly_and_leave_no_thread():
    # Before run_node took an RCLError from the shut-down context for the shutdown it is, 7 of 100
    # SIGTERMs ended in a traceback; before the worker started with its first job, a constructor cut
    # short left the worker's thread running and the process never exited.
    #
    # rclpy passes SIGINT on to Python; before run_node deferred Python's KeyboardInterrupt to the
    # spin (node_main.DeferredInterrupt), it landed wherever the main thread was: in a node's first
    # milliseconds (rclpy.init, its constructor) that left 1 segfault and 1 hang at exit in 40
    # processes of 100 SIGINTs each, a segfault in CI's run at 50-150 ms after the start on a loaded
    # machine, and KeyboardInterrupts after run_node had returned. SIGTERM, which rclpy keeps to
    # itself: 0 in 30 x 100.
    for signal_name, moment, runs in (("SIGTERM", "from_start", 100), ("SIGINT", "from_start", 100),
                                      ("SIGINT", "once_up", 30)):
        done = subprocess.run([sys.executable, "-c", SIGNAL_AT_RANDOM_MOMENTS, signal_name, moment, str(runs)],
                              capture_output=True, text=True, timeout=120)  # 3 s each here; a thread left behind hangs it
        assert done.returncode == 0, done.stdout + done.stderr
        assert "failures 0 " in done.stdout, done.stdout + done.stderr
        assert "threads left []" in done.stdout, done.stdout
        assert "Traceback" not in done.stderr, done.stderr
