"""The worker thread that does a node's heavy work, so that no ROS callback ever does.

A callback submits a job and returns; the worker runs jobs one at a time in submission order. An
``async`` callback (a service, an action's execute callback) awaits the job with
:func:`await_job`, which hands the executor thread back while the job runs: rclpy resumes the
coroutine when the job is done. ``stop()`` (called from ``destroy_node``, before the node closes
what the jobs use) sets ``stopping`` for jobs that check it between steps, cancels jobs not started
and joins the thread.

The thread starts with the first job, not with the worker: a node whose constructor is cut short
(SIGINT while it starts: rclpy shuts the context down and the constructor raises) never reaches
``destroy_node``, and a non-daemon thread started there would keep the process alive for ever.
"""

from __future__ import annotations

import concurrent.futures
import queue
import threading
import time
from typing import Callable

_STOP = object()


class Worker:
    """One named, non-daemon thread running submitted jobs in order."""

    def __init__(self, name: str):
        self.name = name
        self.stopping = threading.Event()
        self._jobs: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None  # started by the first submit
        self._lock = threading.Lock()

    def submit(self, function: Callable, *args) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            if self.stopping.is_set():
                future.cancel()
                return future
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name)
                self._thread.start()
            self._jobs.put((future, function, args))
        return future

    @property
    def started(self) -> bool:
        """Whether the thread was started (by a first job)."""
        return self._thread is not None

    def pending(self) -> int:
        """Jobs submitted and not started yet."""
        return self._jobs.qsize()

    def _run(self) -> None:
        while True:
            item = self._jobs.get()
            if item is _STOP:
                return
            future, function, args = item
            if self.stopping.is_set() or not future.set_running_or_notify_cancel():
                future.cancel()
                continue
            try:
                future.set_result(function(*args))
            except BaseException as error:  # noqa: BLE001 - handed to whoever awaits the job
                future.set_exception(error)

    def stop(self, timeout: float | None = 30.0) -> bool:
        """Stop taking jobs, cancel the queued ones, let the running one see ``stopping``, join.
        Returns whether the thread ended within ``timeout``."""
        with self._lock:
            self.stopping.set()
            thread = self._thread
        if thread is None:
            return True
        self._jobs.put(_STOP)
        thread.join(timeout)
        return not thread.is_alive()


class JobAwaitable:
    """What :func:`await_job` returns: ``await`` it in a coroutine callback for the job's value (None
    if the job was cancelled; what the job raised is raised).

    rclpy resumes a waiting coroutine only when its executor wakes and finds the coroutine's task
    idle. A job that ends while that task is running (it has just seen the job pending and is about
    to yield) is missed by a single wake-up, and with nothing else to wake the executor the callback
    never resumes: a service that never answers, and with a mutually exclusive callback group none
    that comes after it (like ros2/rclpy#1462). ``bench/bench_await_job.py`` (instant jobs, GIL
    switch interval 1 us): one wake-up lost the 148th and the 437th request of two runs; this
    hand-over answered 5 000 of 5 000. So the worker keeps waking the executor, ever less often,
    until the coroutine has seen the end."""

    def __init__(self, executor):
        self._executor = executor
        self._done = threading.Event()
        self._seen = threading.Event()
        self._value = None
        self._error: BaseException | None = None
        self.wakes = 0  # executor wake-ups sent (1 unless the first one was missed)

    def __await__(self):
        while not self._done.is_set():
            yield
        self._seen.set()
        if self._error is not None:
            raise self._error
        return self._value

    def finish(self, value=None, error: BaseException | None = None) -> None:
        self._value, self._error = value, error
        self._done.set()
        self.wake()

    def wake(self) -> None:
        self.wakes += 1
        try:
            self._executor.wake()
        except Exception:  # noqa: BLE001 - an executor shut down meanwhile has no one left to wake
            pass

    def wake_until_seen(self, stopping: threading.Event, first_wait_s: float = 0.001,
                        longest_wait_s: float = 0.1, give_up_s: float = 30.0) -> bool:
        """Wake the executor again after 1, 2, 4 ... 100 ms until the coroutine saw the result, the
        worker stops or ``give_up_s`` passed (the callback was dropped); returns whether it was seen."""
        deadline = time.monotonic() + give_up_s
        wait = first_wait_s
        while not self._seen.wait(wait):
            if stopping.is_set() or time.monotonic() > deadline:
                return False
            self.wake()
            wait = min(2.0 * wait, longest_wait_s)
        return True


def await_job(executor, worker: Worker, function: Callable, *args) -> JobAwaitable:
    """Run ``function(*args)`` on ``worker``; returns an awaitable for a coroutine callback of
    ``executor`` (it raises what the job raised, or returns None if the job was cancelled)."""
    awaitable = JobAwaitable(executor)

    def job() -> None:  # always on the worker's thread, which may wait for the coroutine there
        try:
            value = function(*args)
        except BaseException as error:  # noqa: BLE001 - handed to whoever awaits the job
            awaitable.finish(error=error)
        else:
            awaitable.finish(value)
        awaitable.wake_until_seen(worker.stopping)

    def on_cancelled(future: concurrent.futures.Future) -> None:  # maybe on the caller's thread
        if future.cancelled():
            awaitable.finish(None)

    worker.submit(job).add_done_callback(on_cancelled)
    return awaitable
