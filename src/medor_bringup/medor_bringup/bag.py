"""What ``medor-record`` and ``medor-replay`` share: the rosbags typestore, the QoS of each side,
the choice of topics, the playback timing and the stop on SIGINT/SIGTERM.

Bags are rosbag2 (version 9, MCAP storage) written and read with the pure-Python ``rosbags``: each
connection carries the message definition and the RIHS01 type hash that rosbags computes from its
ROS 2 Jazzy typestore, with the installed medor_msgs messages (``share/medor_msgs/msg/*.msg``)
registered, so ``ros2 bag play`` on a ROS install takes the bags as its own. Everything here but
:func:`medor_typestore` and :class:`StopSignals` is a plain function of its arguments (no ROS graph).
"""

from __future__ import annotations

import functools
import importlib
import signal
import time
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from medor_core.paths import package_share
from medor_core.qos import DEPTH_IMAGE_QOS, EVENT_QOS, HEARTBEAT_QOS, LATCHED_STATE_QOS
from medor_core.topics import (
    CAMERA_INFO_TOPIC,
    CAMERA_POSE_TOPIC,
    CLOTH_STATE_TOPIC,
    DECISION_TOPIC,
    DEPTH_IMAGE_TOPIC,
    DYNAMICS_HEARTBEAT_TOPIC,
    MARKERS_TOPIC,
    MESH_RAW_TOPIC,
    MESH_TOPIC,
    PICK_PLACE_HEARTBEAT_TOPIC,
)

MEDOR_MSGS = "medor_msgs"

#: The profile medor-replay publishes each graph topic with: the one its nodes publish it with.
REPLAY_QOS_BY_TOPIC: dict[str, QoSProfile] = {
    DEPTH_IMAGE_TOPIC: DEPTH_IMAGE_QOS,
    CAMERA_INFO_TOPIC: LATCHED_STATE_QOS,
    CAMERA_POSE_TOPIC: LATCHED_STATE_QOS,
    CLOTH_STATE_TOPIC: LATCHED_STATE_QOS,
    MESH_TOPIC: LATCHED_STATE_QOS,
    MESH_RAW_TOPIC: LATCHED_STATE_QOS,
    MARKERS_TOPIC: LATCHED_STATE_QOS,
    DECISION_TOPIC: EVENT_QOS,
    PICK_PLACE_HEARTBEAT_TOPIC: HEARTBEAT_QOS,
    DYNAMICS_HEARTBEAT_TOPIC: HEARTBEAT_QOS,
}
#: medor-replay's profile of any other topic.
DEFAULT_REPLAY_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
#: History depth of the recorder's subscriptions, whatever the publishers keep.
RECORD_DEPTH = 10


@functools.lru_cache(maxsize=1)
def medor_typestore():
    """The rosbags typestore of ROS 2 Jazzy with every installed medor_msgs message registered."""
    msg_dir = package_share(MEDOR_MSGS) / "msg"
    types = {}
    for path in sorted(msg_dir.glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{MEDOR_MSGS}/msg/{path.stem}"))
    if not types:
        raise LookupError(f"{msg_dir}: no .msg files (run make setup)")
    typestore = get_typestore(Stores.ROS2_JAZZY)
    typestore.register(types)
    return typestore


def message_class(type_name: str) -> type:
    """The Python class of the message type ``pkg/msg/Name``; LookupError when there is none."""
    package, kind, name = (type_name.split("/") + ["", ""])[:3]
    if type_name.count("/") != 2 or not package or kind != "msg" or not name:
        raise LookupError(f"{type_name!r} is not a message type 'pkg/msg/Name'")
    try:
        module = importlib.import_module(f"{package}.msg")
    except ImportError as error:
        raise LookupError(f"{type_name}: cannot import {package}.msg ({error})") from None
    try:
        return getattr(module, name)
    except AttributeError:
        raise LookupError(f"{type_name}: {package}.msg has no {name}") from None


# -- choosing what to record --------------------------------------------------------------------
def absolute_topic(topic: str) -> str:
    """``topic`` as the graph names it (the recorder runs in the root namespace)."""
    return topic if topic.startswith("/") else "/" + topic


def is_hidden_topic(topic: str) -> bool:
    """Hidden topics (a name token starting with ``_``: actions, service events), which --all leaves out."""
    return any(token.startswith("_") for token in topic.split("/"))


@dataclass
class TopicChoice:
    """Topics to subscribe to now (topic -> type) and topics that cannot be recorded (topic -> why)."""

    record: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)


def choose_topics(graph: Iterable[tuple[str, Sequence[str]]], requested: Collection[str] | None,
                  known_types: Collection[str], taken: Collection[str] = ()) -> TopicChoice:
    """Which topics of ``graph`` (``get_topic_names_and_types()``) to start recording.

    ``requested``: absolute topic names, or None for every topic but hidden ones. Topics in
    ``taken`` (recorded already) and requested topics not in the graph yet are left for a later
    poll. A topic with more than one type, or a type not in ``known_types`` (the typestore's, which
    gives the definition and hash), is skipped with the reason.
    """
    choice = TopicChoice()
    for topic, types in graph:
        if topic in taken or (topic not in requested if requested is not None else is_hidden_topic(topic)):
            continue
        if len(types) != 1:
            choice.skipped[topic] = f"it has {len(types)} types ({', '.join(types)}), a bag takes one"
        elif types[0] not in known_types:
            choice.skipped[topic] = f"its type {types[0]} is not in the typestore (ROS 2 Jazzy + medor_msgs)"
        else:
            choice.record[topic] = types[0]
    return choice


# -- QoS ----------------------------------------------------------------------------------------
def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """The recorder's QoS for a topic whose publishers offer ``offered``, as rosbag2 adapts it:
    reliable if every publisher is reliable, else best effort; transient local if every publisher
    is (so the latched sample published before the recorder started is recorded), else volatile."""
    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max([RECORD_DEPTH] + [p.depth for p in offered]),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _bag_time(duration) -> QosTime:
    sec, nsec = divmod(duration.nanoseconds, 1_000_000_000)
    return QosTime(sec, nsec)


def bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy profile as rosbags writes it into a connection's ``offered_qos_profiles``."""
    return Qos(
        history=QosHistory[profile.history.name],
        depth=profile.depth,
        reliability=QosReliability[profile.reliability.name],
        durability=QosDurability[profile.durability.name],
        deadline=_bag_time(profile.deadline),
        lifespan=_bag_time(profile.lifespan),
        liveliness=QosLiveliness[profile.liveliness.name],
        liveliness_lease_duration=_bag_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


def describe_qos(profile: QoSProfile) -> str:
    """``reliable, transient_local, depth 10``."""
    return f"{profile.reliability.name.lower()}, {profile.durability.name.lower()}, depth {profile.depth}"


def replay_qos(topic: str) -> QoSProfile:
    """The profile medor-replay publishes ``topic`` with (see REPLAY_QOS_BY_TOPIC)."""
    return REPLAY_QOS_BY_TOPIC.get(topic, DEFAULT_REPLAY_QOS)


# -- playback timing ----------------------------------------------------------------------------
def playback_offset_s(stamp_ns: int, first_stamp_ns: int, rate: float) -> float:
    """When the message recorded at ``stamp_ns`` is due, seconds after the first one (recorded at
    ``first_stamp_ns``) was published: the recorded gap divided by ``rate``; 0 for rate 0 (as fast
    as possible)."""
    if rate < 0:
        raise ValueError(f"rate must be >= 0, got {rate}")
    if rate == 0:
        return 0.0
    return max(0, stamp_ns - first_stamp_ns) / 1e9 / rate


def counts_line(counts: dict[str, int]) -> str:
    """``/a 3, /b 0``: messages per topic, by name."""
    return ", ".join(f"{topic} {count}" for topic, count in sorted(counts.items())) or "no topics"


# -- stopping -----------------------------------------------------------------------------------
class StopSignals:
    """Notes SIGINT and SIGTERM instead of interrupting the main thread.

    Installed in place of rclpy's handlers (``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)``),
    so that a signal never lands in the middle of a bag write or a publish: the tool's loop sees
    ``requested`` and ends, and its ``finally`` closes the bag. The handler only sets a flag: it
    takes no lock the interrupted main thread might hold.
    """

    def __init__(self) -> None:
        self.requested = False
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._request)

    def _request(self, signum, frame) -> None:
        self.requested = True

    def sleep(self, seconds: float, slice_s: float = 0.05) -> bool:
        """Sleep ``seconds``, less if a stop is requested meanwhile; returns whether one was."""
        deadline = time.monotonic() + seconds
        while not self.requested and (left := deadline - time.monotonic()) > 0:
            time.sleep(min(slice_s, left))
        return self.requested
