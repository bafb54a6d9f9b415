"""perception_node in its own process with the shipped Shirt model: a rendered depth frame becomes a
/medor/mesh with that frame's stamp (and /medor/mesh_raw, the RViz marker); malformed frames get a
logged reason and no mesh, and the node goes on; a bad checkpoint stops it at start-up."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from conftest import REPO_ROOT, spin_until, stop_process

SHIPPED = REPO_ROOT / "src" / "medor_perception" / "models" / "perception_cpu_shirt.pt"


def node_command(*overrides: str) -> list[str]:
    from medor_core.paths import package_config

    command = [sys.executable, "-m", "medor_perception.perception_node", "--ros-args", "--params-file",
               str(package_config("medor_perception", "perception.yaml")), "-p", "category:=Shirt",
               "-p", "grid_resolution:=64", "-p", "finetune_iterations:=20"]
    for override in overrides:
        command += ["-p", override]
    return command


def shirt_frame(stamp_ns: int):
    """A Shirt (unseen seed) crumpled by a drop in the simulator, seen by the default camera."""
    from medor_core.camera import PinholeCamera
    from medor_core.raycast import render
    from medor_core.types import DepthFrame
    from medor_sim_bridge.episodes import EpisodeParams, random_initial_state
    from medor_sim_bridge.garments import make_garment
    from medor_sim_bridge.world import PrimitiveParams, WorldConfig, make_world

    camera = PinholeCamera.top_down()
    garment = make_garment("Shirt", 2_000_003, 0.03)
    world = make_world(WorldConfig())
    world.load(garment)
    positions = random_initial_state(world, garment, camera, np.random.default_rng(3),
                                     EpisodeParams(flat_probability=0.0, num_random_actions=0),
                                     PrimitiveParams(move_steps=20, settle_steps=10))
    world.close()
    depth = render(camera, positions, garment.faces).depth
    return camera, DepthFrame(depth, camera.intrinsics, stamp_ns=stamp_ns)


def test_perception_node_meshes_a_depth_frame_and_survives_malformed_ones(ros_context):
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from medor_msgs.msg import ClothMesh as ClothMeshMsg
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image
    from visualization_msgs.msg import Marker

    from medor_core import codecs, qos, topics
    from medor_core.types import CameraPose, DepthFrame

    camera, frame = shirt_frame(stamp_ns=1_000_000_000)
    node = rclpy.create_node("test_perception_node", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    meshes, raws, markers = [], [], []
    node.create_subscription(ClothMeshMsg, topics.MESH_TOPIC, meshes.append, qos.LATCHED_STATE_QOS)
    node.create_subscription(ClothMeshMsg, topics.MESH_RAW_TOPIC, raws.append, qos.LATCHED_STATE_QOS)
    node.create_subscription(Marker, topics.MESH_MARKER_TOPIC, markers.append, qos.LATCHED_STATE_QOS)
    image_pub = node.create_publisher(Image, topics.DEPTH_IMAGE_TOPIC, qos.DEPTH_IMAGE_QOS)
    info_pub = node.create_publisher(CameraInfo, topics.CAMERA_INFO_TOPIC, qos.LATCHED_STATE_QOS)
    pose_pub = node.create_publisher(TransformStamped, topics.CAMERA_POSE_TOPIC, qos.LATCHED_STATE_QOS)
    process = subprocess.Popen(node_command(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    printed: list[str] = []  # the node's log as it comes, read by a thread, so a test can wait for a line
    reader = threading.Thread(target=lambda: printed.extend(iter(process.stdout.readline, "")), daemon=True)
    reader.start()

    def stopped() -> str:
        """Stop the node and return its log (the reader thread owns the pipe)."""
        stop_process(process, read=False)
        reader.join(timeout=10.0)
        return "".join(printed)

    try:
        assert spin_until(executor, lambda: image_pub.get_subscription_count() > 0 or process.poll() is not None,
                          60.0), stopped()
        pose_pub.publish(codecs.camera_pose_to_msg(CameraPose(camera.world_from_camera)))

        def send(depth_frame: DepthFrame, encoding: str = "32FC1", mutate=None, info=None) -> None:
            image = codecs.depth_to_image_msg(depth_frame, encoding)
            if mutate is not None:
                mutate(image)
            info_pub.publish(info or codecs.camera_info_to_msg(depth_frame.intrinsics, stamp_ns=depth_frame.stamp_ns))
            spin_until(executor, lambda: False, 0.2)
            image_pub.publish(image)
            spin_until(executor, lambda: False, 1.5)  # one frame at a time: none replaces another

        def send_until_dropped(reason: str, depth_frame: DepthFrame, mutate=None) -> None:
            """Send a malformed frame until the node logs why it dropped it: the depth topic keeps one
            frame, so a frame the node had not taken yet is replaced by the next one unseen."""
            for _ in range(5):
                send(depth_frame, mutate=mutate)
                if spin_until(executor, lambda: reason in "".join(printed) or process.poll() is not None, 5.0):
                    return

        table = DepthFrame(np.full_like(frame.depth, 0.65), camera.intrinsics, stamp_ns=2)
        nothing = DepthFrame(np.full_like(frame.depth, np.nan), camera.intrinsics, stamp_ns=3)
        send_until_dropped("no cloth", table)
        send(nothing)  # all NaN
        send_until_dropped("encoding: 'rgb8'", frame, mutate=lambda image: setattr(image, "encoding", "rgb8"))
        send_until_dropped("differs from CameraInfo", frame, mutate=lambda image: setattr(image, "width", 100))
        send_until_dropped("data: expected", frame, mutate=lambda image: setattr(image, "data", bytes(10)))
        assert process.poll() is None and not meshes, stopped()

        millimetres = DepthFrame(frame.depth, frame.intrinsics, stamp_ns=frame.stamp_ns)
        send(millimetres, encoding="16UC1")
        assert spin_until(executor, lambda: (meshes and raws and markers) or process.poll() is not None, 120.0), \
            stopped()
    finally:
        output = stopped()
        executor.shutdown()
        node.destroy_node()
    mesh = codecs.cloth_mesh_from_msg(meshes[-1])
    raw = codecs.cloth_mesh_from_msg(raws[-1])
    assert mesh.stamp_ns == frame.stamp_ns and mesh.source == "perception" and raw.source == "perception_raw"
    assert mesh.category == "Shirt" and mesh.num_vertices > 30 and mesh.visibility.any() and not mesh.visibility.all()
    assert mesh.canonical_coords is not None and mesh.rest_positions is not None and mesh.num_faces > 30
    # the mesh is where the cloth is: its vertices lie within the observed cloth's extent (a few cm)
    points, _ = camera.back_project(np.where(frame.depth < 0.648, frame.depth, np.nan))
    assert np.abs(mesh.positions[:, :2].mean(axis=0) - points[:, :2].mean(axis=0)).max() < 0.05
    assert markers and markers[-1].type == Marker.TRIANGLE_LIST and len(markers[-1].points) % 3 == 0
    for reason in ("no cloth", "encoding: 'rgb8'", "differs from CameraInfo", "data: expected"):
        assert reason in output, reason


def test_a_bad_checkpoint_stops_the_node_at_start_up_naming_the_file(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a checkpoint")
    result = subprocess.run(node_command(f"checkpoint:={bad}"), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "perception_node: error:" in result.stderr and str(bad) in result.stderr
    missing = subprocess.run(node_command("category:=Dress"), capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "checkpoints.Dress" in missing.stderr


@pytest.mark.parametrize("category", ["Shirt", "Trousers"])
def test_the_shipped_models_load_with_their_category(category):
    from medor_perception.reconstruct import Reconstructor

    path = SHIPPED.with_name(f"perception_cpu_{category.lower()}.pt")
    assert path.stat().st_size < 20 * 2**20
    assert Reconstructor(str(path)).category == category
