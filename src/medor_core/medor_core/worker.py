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
from typing import Callable

import rclpy.task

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


def await_job(executor, worker: Worker, function: Callable, *args) -> rclpy.task.Future:
    """Run ``function(*args)`` on ``worker``; returns an rclpy Future to ``await`` in a coroutine
    callback of ``executor`` (it raises what the job raised, or returns None if it was cancelled)."""
    result = rclpy.task.Future(executor=executor)
    result.add_done_callback(lambda _: None)  # a done callback makes set_result wake the executor

    def hand_over(job: concurrent.futures.Future) -> None:
        if job.cancelled():
            result.cancel()
        elif job.exception() is not None:
            result.set_exception(job.exception())
        else:
            result.set_result(job.result())

    worker.submit(function, *args).add_done_callback(hand_over)
    return result
