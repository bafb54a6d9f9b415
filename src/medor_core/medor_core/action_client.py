"""An rclpy ``ActionClient`` without the send/response race of ros2/rclpy#1123.

Jazzy's ``ActionClient.send_goal_async`` sends the request and only then records its sequence
number; on a ``MultiThreadedExecutor``, with the request sent from a worker thread and a server
that answers at once (sim_node accepts a goal within a millisecond), the executor can take and
execute the response in between. ``execute`` then finds no pending request, logs "Ignoring
unexpected goal response. There may be more than one action server", and the goal's future never
completes (test/test_action_client.py forces the interleaving and shows it). rclpy fixed it upstream (ros2/rclpy#1308, backported as
#1517/#1519) with a lock around the bookkeeping; the Jazzy wheels this project installs predate
that, so this subclass does the same: sending a request and recording it happen under one lock,
and ``execute`` takes that lock before it looks a response up. A response can only exist once its
request was sent, so by the time ``execute`` holds the lock the request is recorded.
"""

from __future__ import annotations

import threading

from rclpy.action import ActionClient


class RaceFreeActionClient(ActionClient):
    """``rclpy.action.ActionClient`` whose requests are recorded before their responses are read."""

    def __init__(self, *args, **kwargs):
        self._requests_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def send_goal_async(self, goal, feedback_callback=None, goal_uuid=None):
        with self._requests_lock:
            return super().send_goal_async(goal, feedback_callback=feedback_callback, goal_uuid=goal_uuid)

    def _cancel_goal_async(self, goal_handle):
        with self._requests_lock:
            return super()._cancel_goal_async(goal_handle)

    def _get_result_async(self, goal_handle):
        with self._requests_lock:
            return super()._get_result_async(goal_handle)

    async def execute(self, taken_data):
        with self._requests_lock:  # wait for a request being sent to be recorded
            pass
        return await super().execute(taken_data)
