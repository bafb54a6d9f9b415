"""RaceFreeActionClient: a goal answered before rclpy records its request still completes.

The race of ros2/rclpy#1123 is made certain here: the client's handle sleeps between sending a goal
request and returning its sequence number, so the executor (spinning in its own thread, as in every
node) takes the server's answer before ``send_goal_async`` records the request. rclpy's own
ActionClient then drops the answer and the goal's future never completes (checked, so the test can
fail); RaceFreeActionClient's future completes and the result arrives."""

from __future__ import annotations

import threading
import time

import pytest


class SlowSendHandle:
    """Proxies an rclpy action client handle; sleeps after each goal request is sent."""

    def __init__(self, handle, delay_s: float):
        self._handle, self._delay_s = handle, delay_s

    def send_goal_request(self, request):
        sequence_number = self._handle.send_goal_request(request)
        time.sleep(self._delay_s)  # the answer arrives and is executed meanwhile
        return sequence_number

    def __getattr__(self, name):
        return getattr(self._handle, name)


@pytest.fixture
def graph(ros_context):
    """An in-process PickPlace server that succeeds at once, and a client node, on a spinning executor."""
    import rclpy
    from medor_msgs.action import PickPlace
    from rclpy.action import ActionServer
    from rclpy.executors import MultiThreadedExecutor

    from medor_core import topics

    server_node = rclpy.create_node("race_server", context=ros_context)
    client_node = rclpy.create_node("race_client", context=ros_context)

    def execute(goal_handle):
        goal_handle.succeed()
        return PickPlace.Result(reason="done")

    server = ActionServer(server_node, PickPlace, topics.PICK_PLACE_ACTION, execute)
    executor = MultiThreadedExecutor(num_threads=4, context=ros_context)
    executor.add_node(server_node)
    executor.add_node(client_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    yield client_node
    executor.shutdown()
    spinner.join(timeout=10)
    server.destroy()
    server_node.destroy_node()
    client_node.destroy_node()


def send_with_slow_handle(client_class, node):
    from medor_msgs.action import PickPlace

    from medor_core import topics

    client = client_class(node, PickPlace, topics.PICK_PLACE_ACTION)
    assert client.wait_for_server(timeout_sec=20), "no action server"
    client._client_handle = SlowSendHandle(client._client_handle, 0.5)
    future = client.send_goal_async(PickPlace.Goal(method="test"))
    deadline = time.monotonic() + 5.0
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    return client, future


def test_rclpys_own_client_loses_a_goal_answered_before_it_was_recorded(graph):
    from rclpy.action import ActionClient

    client, future = send_with_slow_handle(ActionClient, graph)
    assert not future.done()  # the race this module works around; if rclpy fixes it, this fails: drop the workaround
    client.destroy()


def test_the_race_free_client_gets_the_goal_handle_and_the_result(graph):
    from medor_core.action_client import RaceFreeActionClient

    client, future = send_with_slow_handle(RaceFreeActionClient, graph)
    assert future.done() and future.result().accepted
    result = future.result().get_result_async()
    deadline = time.monotonic() + 10.0
    while not result.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert result.done() and result.result().result.reason == "done"
    client.destroy()
