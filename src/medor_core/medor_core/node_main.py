"""``main()`` of every medor node: init, build the node, spin a multi-threaded executor, shut down.

The pattern of ros2/demos: ``KeyboardInterrupt`` and ``ExternalShutdownException`` (SIGINT,
SIGTERM: rclpy's signal handlers shut the context down) end the spin quietly; then the executor is
shut down and ``destroy_node`` stops and joins the node's workers before its resources close. The
signal handler shuts the context down from its own thread, at any moment: between the executor's
``ok()`` check and its wait set, or while the node's constructor creates a service, timer or
publisher. rclpy then raises ``RCLError`` ("the given context is not valid"; measured: 7 of 100
SIGTERMs at a random moment of a node's first 50 ms); an ``RCLError`` once the context is no longer
``ok()`` is that same shutdown, and ends the node as quietly. A
node that cannot start (a bad parameter, model or checkpoint: a ``ValueError`` from its
constructor) prints ``<node>: error: <what, naming the file and field>`` and exits with code 2.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy


def run_node(make_node: Callable[[list[str]], object], name: str, args: list[str] | None = None,
             num_threads: int = 4) -> int:
    """Run the node that ``make_node(argv)`` builds until shutdown; returns the exit code."""
    argv = list(sys.argv if args is None else args)
    rclpy.init(args=argv)
    node = None
    executor = MultiThreadedExecutor(num_threads=num_threads)
    try:
        try:
            node = make_node(argv)
        except ValueError as error:  # ParameterError, a bad model or checkpoint: say why and stop
            print(f"{name}: error: {error}", file=sys.stderr, flush=True)
            return 2
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        if rclpy.ok():
            raise  # a real error, not the shutdown racing the executor or the constructor
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
