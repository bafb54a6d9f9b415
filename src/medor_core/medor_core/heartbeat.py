"""Heartbeats: how a client notices within a second that the process of a server it waits on died.

A server node publishes one latched ``std_msgs/String`` (what it serves) on its ``.../alive`` topic
with ``medor_core.qos.HEARTBEAT_QOS`` (automatic liveliness, 1 s lease; DDS asserts it for the
process, so a busy node stays alive). A :class:`PeerWatch` subscribes with the same profile and
follows the subscription's liveliness events: ``alive`` drops to False one lease after the
server's process ends (``kill -9`` included) and comes back when a new one starts. Without it a
dead participant stays in the ROS graph for the 20 s of the DDS discovery lease.
"""

from __future__ import annotations

from typing import Callable

from rclpy.event_handler import SubscriptionEventCallbacks
from std_msgs.msg import String

from medor_core.qos import HEARTBEAT_QOS


def start_heartbeat(node, topic: str, what: str):
    """Publish the heartbeat of ``node`` on ``topic``; returns the publisher (keep it alive)."""
    publisher = node.create_publisher(String, topic, HEARTBEAT_QOS)
    publisher.publish(String(data=what))
    return publisher


class PeerWatch:
    """Whether the server behind a heartbeat topic is alive; ``on_change(alive)`` on every change."""

    def __init__(self, node, topic: str, on_change: Callable[[bool], None] | None = None, callback_group=None):
        self.topic = topic
        self.alive = False
        self.seen = False  # a heartbeat was ever matched (a server without one is never "alive")
        self._on_change = on_change
        events = SubscriptionEventCallbacks(liveliness=self._on_liveliness)
        self.subscription = node.create_subscription(String, topic, lambda _msg: None, HEARTBEAT_QOS,
                                                     event_callbacks=events, callback_group=callback_group)

    def _on_liveliness(self, event) -> None:
        alive = event.alive_count > 0
        self.seen |= alive
        if alive != self.alive:
            self.alive = alive
            if self._on_change is not None:
                self._on_change(alive)
