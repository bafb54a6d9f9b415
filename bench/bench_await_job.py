"""Stress the worker hand-over of the nodes' async service and action callbacks (``await_job``).

An in-process service server (a MultiThreadedExecutor of 4 threads, an ``async`` callback in a
mutually exclusive group, as dynamics_node and sim_node have) awaits an instant job on a
``medor_core.worker.Worker`` per request; one client sends requests one after the other and waits
for each answer. Prints how many were answered, the first one left unanswered (a missed wake-up
leaves the callback, and with it the group, waiting for ever: every later request is lost too) and
the time per request. ``--handover rclpy-future`` measures the hand-over the nodes used before:
an ``rclpy.task.Future`` set from the worker's thread, which wakes the executor once.

A small ``--switch-interval`` (Python's GIL switch interval, s) makes thread switches in the race
window likelier. Measured on the 2-core machine: at 1 us the old hand-over lost the 148th and the
437th request of two runs, the new one answered 3 000 and 2 000 of as many; at Python's default
5 ms both answered every request (old: 40 000, new: 3 000). The client polls its executor every
50 ms, as the tests do: MultiThreadedExecutor.spin_until_future_complete itself missed answers
here (ros2/rclpy#585).

Usage: ROS_DOMAIN_ID=77 .venv/bin/python bench/bench_await_job.py --requests 2000 --switch-interval 1e-6
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import sys
import threading
import time

import numpy as np
import rclpy
import rclpy.task
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from std_srvs.srv import Trigger
from tqdm import tqdm

from medor_core.worker import Worker, await_job


def rclpy_future_handover(executor, worker: Worker, function, *args) -> rclpy.task.Future:
    """The hand-over before ``JobAwaitable``: one wake-up when the job ends (for comparison only)."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--switch-interval", type=float, default=1e-6, help="sys.setswitchinterval, s")
    parser.add_argument("--answer-timeout", type=float, default=5.0, help="s before a request counts as lost")
    parser.add_argument("--handover", choices=("await-job", "rclpy-future"), default="await-job")
    parser.add_argument("--job-max-s", type=float, default=0.0,
                        help="each job sleeps U(0, this) s: its end sweeps the callback's race window")
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    handover = await_job if args.handover == "await-job" else rclpy_future_handover
    sys.setswitchinterval(args.switch_interval)

    rclpy.init()
    server = rclpy.create_node("bench_await_job_server")
    worker = Worker("bench_await_job worker")
    server_executor = MultiThreadedExecutor(num_threads=4)
    awaitables = []
    returned = [0]  # responses the callback returned (sent by rclpy when its task ends)
    rng = np.random.default_rng(0)

    async def on_request(request, response):
        delay = float(rng.uniform(0.0, args.job_max_s))
        awaitable = handover(server_executor, worker, lambda: delay == 0.0 or time.sleep(delay) is None)
        awaitables.append(awaitable)
        response.success = bool(await awaitable)
        returned[0] += 1
        return response

    server.create_service(Trigger, "/bench_await_job", on_request, callback_group=MutuallyExclusiveCallbackGroup())
    server_executor.add_node(server)
    threading.Thread(target=server_executor.spin, daemon=True).start()
    client_node = rclpy.create_node("bench_await_job_client")
    client = client_node.create_client(Trigger, "/bench_await_job")
    client_executor = MultiThreadedExecutor(num_threads=2)
    client_executor.add_node(client_node)
    assert client.wait_for_service(timeout_sec=30.0), "the server did not come up"

    answered, first_lost = 0, None
    begin = time.perf_counter()
    for i in tqdm(range(args.requests), desc=args.handover):
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + args.answer_timeout
        while not future.done() and time.monotonic() < deadline:  # polled: no client-side wake-up to miss
            client_executor.spin_once(timeout_sec=0.05)
        if not future.done():
            first_lost = i
            break
        answered += future.result().success
    elapsed = time.perf_counter() - begin
    sent = answered + (first_lost is not None)
    repeated = sum(getattr(a, "wakes", 1) > 1 for a in awaitables)
    print(f"handover {args.handover}: {answered} of {sent} requests answered, first lost: {first_lost}, "
          f"{1000.0 * elapsed / max(sent, 1):.1f} ms a request (switch interval {args.switch_interval:g} s, "
          f"jobs of U(0, {args.job_max_s:g}) s); "
          f"jobs woken more than once (not resumed 1 ms after the end): {repeated}; "
          f"callbacks that returned: {returned[0]}, jobs submitted: {len(awaitables)}", flush=True)
    worker.stopping.set()
    os._exit(0)  # the server's callback group may hold a lost request: no clean shutdown to wait for


if __name__ == "__main__":
    main()
