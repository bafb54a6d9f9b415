"""``medor-replay``: publish the messages of a rosbag2 bag again, with their recorded timing, as ``ros2 bag play`` does.

Reads the bag with ``rosbags`` and publishes each message's recorded CDR bytes as they are, one
publisher per topic with the QoS the graph's nodes use for it (``medor_bringup.bag.REPLAY_QOS_BY_TOPIC``;
reliable, volatile, depth 10 for any other topic). The gaps between messages are the recorded ones
divided by ``--rate`` (0: as fast as possible); ``--loop`` starts over at the end until SIGINT or
SIGTERM. ``--start-delay`` gives subscribers time to match the new publishers before the first
message. The latched topics keep the newest message only (depth 1), as in the graph: at a high
``--rate`` a subscriber may miss some of theirs. Prints the messages published per topic at the end.

Usage: ``medor-replay BAG [--topics T1 T2 ...] [--rate R] [--loop] [--start-delay S]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from medor_bringup.bag import (
    StopSignals,
    absolute_topic,
    counts_line,
    message_class,
    playback_offset_s,
    replay_qos,
)

PROG = "medor-replay"
#: At the end, how long to wait for reliable subscribers to acknowledge what was published, seconds.
ACK_TIMEOUT_S = 3.0


def fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
    return 2


def play_once(reader, connections, publishers: dict, counts: dict[str, int], rate: float,
              stop: StopSignals) -> bool:
    """Publish the bag's messages on ``connections`` once, in recorded order and timing; returns
    whether it got to the end (False: stopped)."""
    first_stamp = start = None
    for connection, stamp, data in reader.messages(connections=connections):
        if first_stamp is None:
            first_stamp, start = stamp, time.monotonic()
        wait = start + playback_offset_s(stamp, first_stamp, rate) - time.monotonic()
        if wait > 0:
            stop.sleep(wait)
        if stop.requested:
            return False
        publishers[connection.topic].publish(bytes(data))
        counts[connection.topic] += 1
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path, help="the bag directory (metadata.yaml and its storage file)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics (default: all)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="speed factor of the recorded timing (0: as fast as possible)")
    parser.add_argument("--loop", action="store_true", help="start over at the end, until SIGINT or SIGTERM")
    parser.add_argument("--start-delay", type=float, default=0.5,
                        help="seconds between creating the publishers and the first message")
    args = parser.parse_args(argv)
    if args.rate < 0:
        parser.error(f"--rate must be >= 0, got {args.rate}")
    if args.start_delay < 0:
        parser.error(f"--start-delay must be >= 0, got {args.start_delay}")

    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    try:
        reader = Reader(args.bag)
        reader.open()
    except (ReaderError, OSError) as error:
        return fail(f"{args.bag}: not a readable rosbag2 bag ({error})")
    try:
        in_bag = {connection.topic for connection in reader.connections}
        wanted = set(in_bag) if args.topics is None else {absolute_topic(topic) for topic in args.topics}
        if missing := sorted(wanted - in_bag):
            return fail(f"{', '.join(missing)} not in {args.bag} (it has: {', '.join(sorted(in_bag)) or 'no topics'})")
        connections = [connection for connection in reader.connections if connection.topic in wanted]
        types: dict[str, str] = {}
        for connection in connections:
            if types.setdefault(connection.topic, connection.msgtype) != connection.msgtype:
                return fail(f"{connection.topic} has two types in the bag ({types[connection.topic]}, "
                            f"{connection.msgtype}); a topic is played with one")
        try:
            classes = {topic: message_class(type_name) for topic, type_name in types.items()}
        except LookupError as error:
            return fail(str(error))
        return replay(reader, connections, classes, args)
    finally:
        reader.close()


def replay(reader, connections, classes: dict[str, type], args) -> int:
    """Publish ``connections`` of the open ``reader`` as ``args`` say, one publisher per topic of
    ``classes`` (topic -> message class), until the end or a stop; returns the exit code."""
    stop = StopSignals()
    import rclpy
    from rclpy.duration import Duration
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    counts = {topic: 0 for topic in sorted(classes)}
    try:
        node = rclpy.create_node("medor_replay")
        publishers = {topic: node.create_publisher(msg_class, topic, replay_qos(topic))
                      for topic, msg_class in classes.items()}
        has_messages = sum(connection.msgcount for connection in connections) > 0
        if has_messages and not stop.sleep(args.start_delay):
            while play_once(reader, connections, publishers, counts, args.rate, stop) and args.loop:
                pass
        deadline = time.monotonic() + ACK_TIMEOUT_S
        for publisher in publishers.values():  # a publisher destroyed at once may drop what is unacknowledged
            publisher.wait_for_all_acked(Duration(seconds=max(0.01, deadline - time.monotonic())))
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    print(f"{PROG}: published {sum(counts.values())} messages ({counts_line(counts)})"
          + (" (stopped)" if stop.requested else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
