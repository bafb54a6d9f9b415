"""medor-record and medor-replay (medor_bringup): bags recorded from a live graph, read back in
another process with rosbags, played back into a subscriber; and the pure helpers of
medor_bringup.bag, without a ROS graph.

The recorder and the player run as processes (``python -m medor_bringup.record|replay``) in this
test run's private DDS domain (conftest.py); this test process is the graph around them.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
import yaml
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from conftest import spin_until, stop_process

CHATTER_TOPIC = "/medor_test/chatter"
#: A plain reliable, volatile profile (the graph's own profiles are all transient local).
VOLATILE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
LATE_TOPIC = "/medor_test/late"
INFINITE = (9223372036, 854775807)  # rmw's infinite duration as rosbag2 writes it, (sec, nsec)

# Run in a separate process: the bag is read by rosbags alone, as on another machine.
READ_BAG = """
import json, sys
from rosbags.rosbag2 import Reader
from medor_bringup.bag import medor_typestore

typestore = medor_typestore()
topics, messages = {}, {}
with Reader(sys.argv[1]) as reader:
    for connection in reader.connections:
        topics[connection.topic] = {
            "type": connection.msgtype, "hash": connection.digest, "count": connection.msgcount,
            "durability": [qos.durability.name for qos in connection.ext.offered_qos_profiles]}
    for connection, stamp, raw in reader.messages():
        msg = typestore.deserialize_cdr(raw, connection.msgtype)
        if connection.msgtype == "medor_msgs/msg/ClothMesh":
            value = {"stamp": msg.header.stamp.nanosec, "num_vertices": int(msg.num_vertices),
                     "faces": msg.faces.tolist(), "positions": msg.positions.tolist(), "source": msg.source}
        else:
            value = msg.data
        messages.setdefault(connection.topic, []).append(value)
print(json.dumps({"topics": topics, "messages": messages}))
"""


def tiny_mesh(stamp_ns: int):
    from medor_core.types import ClothMesh

    return ClothMesh(positions=[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], faces=[[0, 1, 2]],
                     source="sim_ground_truth", stamp_ns=stamp_ns)


def rosidl_type_hash(type_name: str) -> str:
    """The RIHS01 hash rosidl generated for ``type_name`` (its installed type description JSON)."""
    from medor_core.paths import package_share

    package, kind, name = type_name.split("/")
    description = json.loads((package_share(package) / kind / f"{name}.json").read_text())
    return next(entry["hash_string"] for entry in description["type_hashes"] if entry["type_name"] == type_name)


def start_tool(module: str, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"medor_bringup.{module}", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(process: subprocess.Popen, signum: int) -> str:
    """Send ``signum``, wait for the exit; returns the output."""
    process.send_signal(signum)
    try:
        return process.communicate(timeout=15)[0]
    except subprocess.TimeoutExpired:
        return stop_process(process) + "\n(did not exit within 15 s)"


def ensure_stopped(process: subprocess.Popen) -> None:
    if process.poll() is None:
        stop_process(process)


def read_bag(path) -> dict:
    result = subprocess.run([sys.executable, "-c", READ_BAG, str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout)


@pytest.fixture
def graph(ros_context):
    """A node of this test process and its executor."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node("test_record_replay", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()


def subscribed(executor, publishers, timeout: float = 30.0) -> bool:
    return spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in publishers), timeout)


def acked(*publishers) -> bool:
    """Whether every subscriber acknowledged what ``publishers`` sent. Fast DDS acknowledges at once
    to a transient-local writer, at its next heartbeat (3 s) to a volatile one."""
    from rclpy.duration import Duration

    return all(p.wait_for_all_acked(Duration(seconds=10)) for p in publishers)


# -- recording ----------------------------------------------------------------------------------
def test_record_latched_mesh_and_chatter_until_sigterm(graph, tmp_path):
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from std_msgs.msg import String

    from medor_core.codecs import cloth_mesh_to_msg
    from medor_core.qos import LATCHED_STATE_QOS
    from medor_core.topics import CLOTH_STATE_TOPIC

    node, executor = graph
    bag = tmp_path / "bag"
    mesh_pub = node.create_publisher(ClothMeshMsg, CLOTH_STATE_TOPIC, LATCHED_STATE_QOS)
    chatter_pub = node.create_publisher(String, CHATTER_TOPIC, VOLATILE_QOS)
    mesh_pub.publish(cloth_mesh_to_msg(tiny_mesh(0)))  # before the recorder starts: latched
    recorder = start_tool("record", "--out", bag, "--topics", CLOTH_STATE_TOPIC, CHATTER_TOPIC.lstrip("/"))
    try:
        assert subscribed(executor, [mesh_pub, chatter_pub]), stop_process(recorder)
        assert acked(mesh_pub)  # the latched mesh 0 reached the recorder before depth 1 drops it
        for stamp in (1, 2, 3):
            mesh_pub.publish(cloth_mesh_to_msg(tiny_mesh(stamp)))
            assert acked(mesh_pub)
        for i in range(4):
            chatter_pub.publish(String(data=f"hello {i}"))
        assert acked(chatter_pub)  # volatile: at the next heartbeat
        time.sleep(0.3)  # acknowledged is in the recorder's reader; let its callbacks run
        output = finish(recorder, signal.SIGTERM)
    finally:
        ensure_stopped(recorder)
    assert recorder.returncode == 0, output
    assert f"8 messages on 2 topics ({CHATTER_TOPIC} 4, {CLOTH_STATE_TOPIC} 4) in {bag}" in output, output

    content = read_bag(bag)
    topics, messages = content["topics"], content["messages"]
    assert topics[CLOTH_STATE_TOPIC]["type"] == "medor_msgs/msg/ClothMesh"
    assert topics[CLOTH_STATE_TOPIC]["count"] == 4 and topics[CHATTER_TOPIC]["count"] == 4
    # ros2 bag play takes the bag: the hashes are rosidl's.
    assert topics[CLOTH_STATE_TOPIC]["hash"] == rosidl_type_hash("medor_msgs/msg/ClothMesh")
    assert topics[CHATTER_TOPIC]["hash"] == rosidl_type_hash("std_msgs/msg/String")
    assert topics[CLOTH_STATE_TOPIC]["durability"] == ["TRANSIENT_LOCAL"]
    assert topics[CHATTER_TOPIC]["durability"] == ["VOLATILE"]
    meshes = messages[CLOTH_STATE_TOPIC]
    assert [mesh["stamp"] for mesh in meshes] == [0, 1, 2, 3]
    assert meshes[0]["num_vertices"] == 3 and meshes[0]["faces"] == [0, 1, 2]
    assert meshes[0]["positions"] == pytest.approx([0, 0, 0, 0.1, 0, 0, 0, 0.1, 0])
    assert meshes[0]["source"] == "sim_ground_truth"
    assert messages[CHATTER_TOPIC] == [f"hello {i}" for i in range(4)]


def test_record_takes_up_a_late_topic_and_closes_the_bag_on_sigint(graph, tmp_path):
    from std_msgs.msg import String

    from medor_core.qos import LATCHED_STATE_QOS

    node, executor = graph
    bag = tmp_path / "bag"
    chatter_pub = node.create_publisher(String, CHATTER_TOPIC, LATCHED_STATE_QOS)
    recorder = start_tool("record", "--out", bag, "--topics", CHATTER_TOPIC, LATE_TOPIC)
    try:
        assert subscribed(executor, [chatter_pub]), stop_process(recorder)
        chatter_pub.publish(String(data="early"))
        assert acked(chatter_pub)
        late_pub = node.create_publisher(String, LATE_TOPIC, LATCHED_STATE_QOS)  # appears while recording
        assert subscribed(executor, [late_pub]), stop_process(recorder)
        chatter_pub.publish(String(data="second"))
        assert acked(chatter_pub)  # at once: transient local, and depth 1 keeps only the newest
        late_pub.publish(String(data="late"))
        assert acked(late_pub)
        time.sleep(0.3)
        output = finish(recorder, signal.SIGINT)
    finally:
        ensure_stopped(recorder)
    assert recorder.returncode == 0, output
    assert "Traceback" not in output, output
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == "mcap" and metadata["message_count"] == 3
    counts = {entry["topic_metadata"]["name"]: entry["message_count"]
              for entry in metadata["topics_with_message_count"]}
    assert counts == {CHATTER_TOPIC: 2, LATE_TOPIC: 1}


def test_record_all_for_a_duration(graph, tmp_path):
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    from medor_bringup.bag import is_hidden_topic
    from medor_core.qos import LATCHED_STATE_QOS

    node, executor = graph
    bag = tmp_path / "bag"
    chatter_pub = node.create_publisher(String, CHATTER_TOPIC, LATCHED_STATE_QOS)
    chatter_pub.publish(String(data="latched"))
    recorder = start_tool("record", "--out", bag, "--all", "--duration", "4")  # discovery can take 2 s
    try:
        assert subscribed(executor, [chatter_pub]), stop_process(recorder)
        output = recorder.communicate(timeout=30)[0]
    finally:
        ensure_stopped(recorder)
    assert recorder.returncode == 0, output
    with Reader(bag) as reader:
        assert reader.topics[CHATTER_TOPIC].msgcount == 1
        assert not [topic for topic in reader.topics if is_hidden_topic(topic)]


def test_record_refuses_an_existing_directory(tmp_path, capsys):
    from medor_bringup import record

    assert record.main(["--out", str(tmp_path), "--topics", CHATTER_TOPIC]) == 2
    assert "exists already" in capsys.readouterr().err


# -- replay -------------------------------------------------------------------------------------
DECISIONS = 5
DECISION_GAP_NS = 200_000_000


@pytest.fixture
def decision_bag(tmp_path):
    """A bag of 5 PlannerDecisions 0.2 s apart (index 0..4) and one latched ClothMesh at the start."""
    from medor_msgs.msg import PlannerDecision
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer

    from medor_bringup.bag import medor_typestore
    from medor_core.codecs import cloth_mesh_to_msg
    from medor_core.topics import DECISION_TOPIC, MESH_TOPIC

    path = tmp_path / "decisions"
    start = 1_700_000_000_000_000_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        mesh = writer.add_connection(MESH_TOPIC, "medor_msgs/msg/ClothMesh", typestore=medor_typestore())
        decision = writer.add_connection(DECISION_TOPIC, "medor_msgs/msg/PlannerDecision", typestore=medor_typestore())
        writer.write(mesh, start, serialize_message(cloth_mesh_to_msg(tiny_mesh(7))))
        for index in range(DECISIONS):
            message = PlannerDecision(index=index, method="test", num_candidates=10 + index)
            writer.write(decision, start + index * DECISION_GAP_NS, serialize_message(message))
    return path


@pytest.fixture
def playback_listener(graph):
    """Subscribes to /medor/decision and /medor/mesh; returns the node's executor and what arrived."""
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from medor_msgs.msg import PlannerDecision

    from medor_core.codecs import cloth_mesh_from_msg
    from medor_core.qos import EVENT_QOS, LATCHED_STATE_QOS
    from medor_core.topics import DECISION_TOPIC, MESH_TOPIC

    node, executor = graph
    received = {"decisions": [], "meshes": []}
    node.create_subscription(PlannerDecision, DECISION_TOPIC,
                             lambda msg: received["decisions"].append((time.monotonic(), msg)), EVENT_QOS)
    node.create_subscription(ClothMeshMsg, MESH_TOPIC,
                             lambda msg: received["meshes"].append(cloth_mesh_from_msg(msg)), LATCHED_STATE_QOS)
    return executor, received


@pytest.mark.parametrize("rate", [1.0, 0.0])
def test_replay_publishes_in_order_at_the_rate(decision_bag, playback_listener, rate):
    executor, received = playback_listener
    player = start_tool("replay", decision_bag, "--rate", rate, "--start-delay", "1.0")
    try:
        assert spin_until(executor, lambda: len(received["decisions"]) >= DECISIONS and received["meshes"],
                          timeout=30.0), stop_process(player)
        output = player.communicate(timeout=15)[0]
    finally:
        ensure_stopped(player)
    assert player.returncode == 0, output
    assert "published 6 messages (/medor/decision 5, /medor/mesh 1)" in output, output
    decisions = [msg for _, msg in received["decisions"]]
    assert [msg.index for msg in decisions] == list(range(DECISIONS))
    assert [msg.num_candidates for msg in decisions] == [10 + i for i in range(DECISIONS)]
    assert decisions[0].method == "test"
    [mesh] = received["meshes"]
    assert mesh.num_vertices == 3 and mesh.stamp_ns == 7 and mesh.faces.tolist() == [[0, 1, 2]]
    span = received["decisions"][-1][0] - received["decisions"][0][0]  # recorded: 0.8 s
    if rate == 1.0:
        assert span >= 0.6, span
    else:
        assert span < 0.3, span


def test_replay_loops_a_topic_until_sigint(decision_bag, playback_listener):
    executor, received = playback_listener
    player = start_tool("replay", decision_bag, "--topics", "/medor/decision", "--rate", "4", "--loop",
                        "--start-delay", "1.0")
    try:
        assert spin_until(executor, lambda: len(received["decisions"]) >= 2 * DECISIONS + 2,
                          timeout=30.0), stop_process(player)
        output = finish(player, signal.SIGINT)
    finally:
        ensure_stopped(player)
    assert player.returncode == 0, output
    assert "Traceback" not in output and "(stopped)" in output, output
    indices = [msg.index for _, msg in received["decisions"]]
    # the bag's 5 decisions again and again, none lost once matched (under load, matching can take
    # longer than the start delay, so the first heard need not be index 0)
    assert len(indices) >= 2 * DECISIONS + 2
    assert all(b == (a + 1) % DECISIONS for a, b in zip(indices, indices[1:])), indices
    assert not received["meshes"]  # not in --topics


def test_replay_refuses_what_it_cannot_play(decision_bag, tmp_path, capsys):
    from medor_bringup import replay

    assert replay.main([str(tmp_path / "nothing here")]) == 2
    assert "not a readable rosbag2 bag" in capsys.readouterr().err
    assert replay.main([str(decision_bag), "--topics", "/medor/nope"]) == 2
    assert "/medor/nope not in" in capsys.readouterr().err


# -- pure helpers -------------------------------------------------------------------------------
@pytest.mark.parametrize("type_name", [
    "medor_msgs/msg/ClothMesh", "medor_msgs/msg/PlannerDecision", "std_msgs/msg/String", "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/TransformStamped", "visualization_msgs/msg/MarkerArray"])
def test_typestore_hash_is_rosidls(type_name):
    from medor_bringup.bag import medor_typestore

    assert medor_typestore().hash_rihs01(type_name) == rosidl_type_hash(type_name)


def test_message_class():
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from std_msgs.msg import String

    from medor_bringup.bag import message_class

    assert message_class("medor_msgs/msg/ClothMesh") is ClothMeshMsg
    assert message_class("std_msgs/msg/String") is String
    for bad in ("std_msgs/String", "std_msgs/msg/Nope", "no_such_msgs/msg/Thing", "medor_msgs/srv/ResetEpisode",
                "a/msg/b/c"):
        with pytest.raises(LookupError):
            message_class(bad)


def test_choose_topics():
    from medor_bringup.bag import absolute_topic, choose_topics, is_hidden_topic

    known = {"std_msgs/msg/String", "medor_msgs/msg/ClothMesh"}
    graph = [("/a", ["std_msgs/msg/String"]), ("/mesh", ["medor_msgs/msg/ClothMesh"]),
             ("/two", ["std_msgs/msg/String", "medor_msgs/msg/ClothMesh"]), ("/odd", ["odd_msgs/msg/Odd"]),
             ("/x/_action/status", ["std_msgs/msg/String"])]
    everything = choose_topics(graph, None, known)
    assert everything.record == {"/a": "std_msgs/msg/String", "/mesh": "medor_msgs/msg/ClothMesh"}
    assert set(everything.skipped) == {"/two", "/odd"} and "2 types" in everything.skipped["/two"]
    assert choose_topics(graph, None, known, taken={"/a"}).record == {"/mesh": "medor_msgs/msg/ClothMesh"}
    chosen = choose_topics(graph, ["/x/_action/status", "/later"], known)
    assert chosen.record == {"/x/_action/status": "std_msgs/msg/String"} and not chosen.skipped
    assert is_hidden_topic("/_hidden") and not is_hidden_topic("/medor/mesh")
    assert absolute_topic("medor/mesh") == absolute_topic("/medor/mesh") == "/medor/mesh"


def test_subscription_qos_follows_the_publishers():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from medor_bringup.bag import RECORD_DEPTH, subscription_qos
    from medor_core.qos import LATCHED_STATE_QOS, SENSOR_IMAGE_QOS

    latched = subscription_qos([LATCHED_STATE_QOS, LATCHED_STATE_QOS])
    assert latched.reliability == ReliabilityPolicy.RELIABLE and latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.depth >= RECORD_DEPTH
    mixed = subscription_qos([LATCHED_STATE_QOS, VOLATILE_QOS])
    assert mixed.reliability == ReliabilityPolicy.RELIABLE and mixed.durability == DurabilityPolicy.VOLATILE
    sensor = subscription_qos([VOLATILE_QOS, SENSOR_IMAGE_QOS])
    assert sensor.reliability == ReliabilityPolicy.BEST_EFFORT and sensor.durability == DurabilityPolicy.VOLATILE


def test_bag_qos_is_rosbag2s():
    from rclpy.duration import Infinite
    from rclpy.qos import QoSProfile
    from rosbags.interfaces import QosDurability, QosLiveliness, QosReliability

    from medor_bringup.bag import bag_qos
    from medor_core.qos import HEARTBEAT_QOS

    qos = bag_qos(HEARTBEAT_QOS)
    assert qos.reliability == QosReliability.RELIABLE and qos.durability == QosDurability.TRANSIENT_LOCAL
    assert qos.liveliness == QosLiveliness.AUTOMATIC and qos.depth == 1
    assert tuple(qos.liveliness_lease_duration) == (1, 0) and tuple(qos.deadline) == (0, 0)  # unspecified
    # A publisher's offer (get_publishers_info_by_topic) names rmw's infinite durations.
    assert tuple(bag_qos(QoSProfile(depth=1, deadline=Infinite, lifespan=Infinite)).deadline) == INFINITE


def test_replay_qos_by_topic():
    from medor_bringup.bag import DEFAULT_REPLAY_QOS, replay_qos
    from medor_core import topics
    from medor_core.qos import DEPTH_IMAGE_QOS, EVENT_QOS, LATCHED_STATE_QOS

    for topic in (topics.CAMERA_INFO_TOPIC, topics.CAMERA_POSE_TOPIC, topics.CLOTH_STATE_TOPIC, topics.MESH_TOPIC,
                  topics.MESH_RAW_TOPIC, topics.MARKERS_TOPIC):
        assert replay_qos(topic) is LATCHED_STATE_QOS
    assert replay_qos(topics.DEPTH_IMAGE_TOPIC) is DEPTH_IMAGE_QOS
    assert replay_qos(topics.DECISION_TOPIC) is EVENT_QOS
    assert replay_qos("/anything/else") is DEFAULT_REPLAY_QOS and DEFAULT_REPLAY_QOS.depth == 10


def test_playback_offset():
    from medor_bringup.bag import playback_offset_s

    assert playback_offset_s(1_200_000_000, 1_000_000_000, 1.0) == pytest.approx(0.2)
    assert playback_offset_s(1_200_000_000, 1_000_000_000, 2.0) == pytest.approx(0.1)
    assert playback_offset_s(1_200_000_000, 1_000_000_000, 0.0) == 0.0
    assert playback_offset_s(900_000_000, 1_000_000_000, 1.0) == 0.0
    with pytest.raises(ValueError):
        playback_offset_s(0, 0, -1.0)
