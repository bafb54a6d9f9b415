"""The QoS of every topic, service and action of the graph, each chosen once and named here.

- ``LATCHED_STATE_QOS`` (reliable, transient local, keep last 1): state that a late joiner needs
  and that is published when it changes, not at a rate: ``/camera/depth/camera_info``,
  ``/camera/depth/camera_pose``, ``/sim/cloth_state``, ``/medor/mesh``, ``/medor/mesh_raw``,
  perception's ``/medor/mesh_marker`` and the planner's ``/medor/markers`` (RViz shows the last
  mesh and plan whenever it connects).
- ``DEPTH_IMAGE_QOS`` (reliable, transient local, keep last 1): ``/camera/depth/image_raw``. The
  simulator publishes one frame per event (a reset, the end of a pick-and-place), not a stream,
  so a frame must not be lost (reliable), only the newest matters (depth 1) and a node that starts
  after it was published still needs it (transient local). A subscriber asking for volatile or
  best effort still matches this publisher. For a real camera driver that publishes sensor data
  (best effort, volatile), subscribe with ``SENSOR_IMAGE_QOS`` instead: a reliable or
  transient-local request does not match a best-effort or volatile offer.
- ``EVENT_QOS`` (reliable, transient local, keep last 50): ``/medor/decision``, one message per
  planner event. Transient local because discovery takes up to a second: a recorder or runner that
  subscribed before the planner started is only matched to it a moment later, and would otherwise
  miss a decision made in that moment (measured: a K = 100 decision comes 0.4 s after start-up).
- ``GOAL_SERVICE_QOS`` (reliable, keep all): the PickPlace action's goal and cancel services, so
  that a burst of goals gets an answer each (accepted or rejected) instead of overflowing a
  depth-10 queue without a word.
- ``HEARTBEAT_QOS`` (reliable, transient local, keep last 1, automatic liveliness with a
  ``HEARTBEAT_LEASE_S`` lease): the ``.../alive`` topic of a server node (dynamics_node,
  sim_node). A client subscribed with the same profile learns within the lease that a peer's
  process died (a DDS participant otherwise lingers in the graph for its 20 s discovery lease,
  so ``service_is_ready()`` stays true that long after a ``kill -9``).
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

LATCHED_STATE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)
DEPTH_IMAGE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
SENSOR_IMAGE_QOS = qos_profile_sensor_data
EVENT_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
GOAL_SERVICE_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)

#: Liveliness lease of a heartbeat, seconds: a dead peer is noticed this long after it died.
HEARTBEAT_LEASE_S = 1.0
HEARTBEAT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL, liveliness=LivelinessPolicy.AUTOMATIC,
                           liveliness_lease_duration=Duration(seconds=HEARTBEAT_LEASE_S))
