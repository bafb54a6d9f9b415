"""``medor-record``: record topics of the graph into a rosbag2 bag (MCAP storage), as ``ros2 bag record`` does.

Subscribes with raw (serialized) subscriptions and writes each message's CDR bytes, stamped with
its receive time, through ``rosbags``. The graph is polled every 0.5 s: a topic is taken up once
it has a publisher (its type from the graph, the subscription's QoS adapted to its publishers, see
``medor_bringup.bag.subscription_qos``), also when it appears after the recording started. Stops
on SIGINT, SIGTERM or after ``--duration``, closes the bag (metadata.yaml written) and prints one
summary line. Refuses (exit 2) to write into an existing ``--out``. A topic given as
``TOPIC:TYPE`` (e.g. ``/medor/decision:medor_msgs/msg/PlannerDecision``) is subscribed at once,
before it has a publisher, with the QoS the graph publishes it with (``bag.replay_qos``), so that a
runner can start the recorder first and miss nothing its nodes publish later.

Usage: ``medor-record --out DIR (--topics T1[:TYPE] T2 ... | --all) [--duration SECONDS]``
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

from medor_bringup.bag import (
    StopSignals,
    absolute_topic,
    bag_qos,
    choose_topics,
    counts_line,
    describe_qos,
    medor_typestore,
    message_class,
    replay_qos,
    subscription_qos,
)

PROG = "medor-record"
#: How often the graph is looked at for topics to take up, seconds.
GRAPH_POLL_S = 0.5
#: After a stop, callbacks run this long more to write what had arrived already, seconds.
DRAIN_S = 0.2


class Recorder:
    """Subscribes ``node`` to the topics to record as they show up; writes what arrives to ``writer``."""

    def __init__(self, node, writer, typestore, requested: list[str] | None, typed: dict[str, str] | None = None):
        self.node = node
        self.writer = writer
        self.typestore = typestore
        self.requested = requested
        self.counts: dict[str, int] = {}
        self.reported: set[str] = set()  # topics said to be unrecordable, said once
        self.subscriptions = []
        for topic, type_name in (typed or {}).items():  # at once, with the graph's QoS for them
            if type_name not in typestore.fielddefs:
                raise LookupError(f"{topic}: type {type_name} is not in the typestore (ROS 2 Jazzy + medor_msgs)")
            self.start_recording(topic, type_name, message_class(type_name), [replay_qos(topic)])
        self.poll_timer = node.create_timer(GRAPH_POLL_S, self.poll_graph)

    def poll_graph(self) -> None:
        choice = choose_topics(self.node.get_topic_names_and_types(), self.requested,
                               self.typestore.fielddefs, taken=self.counts)
        for topic, why in choice.skipped.items():
            self.report_once(topic, why)
        for topic, type_name in choice.record.items():
            offered = [info.qos_profile for info in self.node.get_publishers_info_by_topic(topic)]
            if not offered:  # only subscribers so far: the QoS to ask for is not known yet
                continue
            try:
                msg_class = message_class(type_name)
            except LookupError as error:
                self.report_once(topic, str(error))
                continue
            self.start_recording(topic, type_name, msg_class, offered)

    def start_recording(self, topic: str, type_name: str, msg_class: type, offered: list) -> None:
        connection = self.writer.add_connection(topic, type_name, typestore=self.typestore,
                                                offered_qos_profiles=[bag_qos(profile) for profile in offered])
        qos = subscription_qos(offered)
        self.counts[topic] = 0
        self.subscriptions.append(self.node.create_subscription(
            msg_class, topic, functools.partial(self.write, topic, connection), qos, raw=True))
        print(f"{PROG}: recording {topic} ({type_name}; {describe_qos(qos)})", flush=True)

    def write(self, topic: str, connection, data: bytes) -> None:
        self.writer.write(connection, time.time_ns(), data)
        self.counts[topic] += 1

    def report_once(self, topic: str, why: str) -> None:
        if topic not in self.reported:
            self.reported.add(topic)
            print(f"{PROG}: not recording {topic}: {why}", file=sys.stderr, flush=True)

    def summary(self, path: Path) -> str:
        total = sum(self.counts.values())
        line = f"{PROG}: {total} messages on {len(self.counts)} topics ({counts_line(self.counts)}) in {path}"
        unseen = [topic for topic in self.requested or () if topic not in self.counts]
        return line + (f"; never published: {', '.join(unseen)}" if unseen else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="bag directory to create (must not exist)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--topics", nargs="+", metavar="TOPIC[:TYPE]",
                       help="the topics to record; with :TYPE (pkg/msg/Name) subscribed at once with the graph's QoS")
    which.add_argument("--all", action="store_true",
                       help="every topic but hidden ones (actions, service events), also those appearing later")
    parser.add_argument("--duration", type=float, default=0.0,
                        help="stop after this many seconds (0: at SIGINT or SIGTERM)")
    args = parser.parse_args(argv)
    if args.duration < 0:
        parser.error(f"--duration must be >= 0, got {args.duration}")
    if args.out.exists():
        print(f"{PROG}: error: {args.out} exists already; not overwriting it (choose a new --out)",
              file=sys.stderr, flush=True)
        return 2
    typed = {absolute_topic(topic): type_name for topic, _, type_name in
             (item.partition(":") for item in args.topics or ()) if type_name}
    requested = None if args.all else list(dict.fromkeys(absolute_topic(item.partition(":")[0])
                                                         for item in args.topics))
    stop = StopSignals()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from rosbags.rosbag2 import StoragePlugin, Writer

    typestore = medor_typestore()
    writer = Writer(args.out, version=9, storage_plugin=StoragePlugin.MCAP)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = executor = recorder = None
    try:
        writer.open()
        node = rclpy.create_node("medor_record")
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            recorder = Recorder(node, writer, typestore, requested, typed)
        except LookupError as error:
            print(f"{PROG}: error: {error}", file=sys.stderr, flush=True)
            return 2
        recorder.poll_graph()
        deadline = time.monotonic() + args.duration if args.duration else math.inf
        while not stop.requested and time.monotonic() < deadline and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        drain_until = time.monotonic() + DRAIN_S
        while time.monotonic() < drain_until and rclpy.ok():
            executor.spin_once(timeout_sec=0.02)
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()  # no callback writes after this
        if writer.storage is not None:  # opened
            writer.close()
        rclpy.try_shutdown()
    print(recorder.summary(args.out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
