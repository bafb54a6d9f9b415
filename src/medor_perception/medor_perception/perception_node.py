"""perception_node: MEDOR's perception, from depth frames to the planning mesh /medor/mesh.

Subscribes /camera/depth/image_raw (``32FC1`` metres or ``16UC1`` millimetres, any size), its
/camera/depth/camera_info (paired by stamp) and the camera pose /camera/depth/camera_pose (paired
with the CameraInfo by frame id). Callbacks only keep the newest frame; the worker thread
reconstructs it (``reconstruct.Reconstructor``: network, full-mesh extraction, test-time
fine-tuning, planning mesh) and publishes /medor/mesh (ClothMesh, ``source: perception``: the
planning mesh with canonical coordinates, rest positions and visibility, stamped with the depth
frame's stamp), the mesh before fine-tuning on /medor/mesh_raw (``source: perception_raw``) and
the full fine-tuned mesh as a ``visualization_msgs/Marker`` triangle list on /medor/mesh_marker,
and the seconds of each stage on /medor/perception/timing (``diagnostic_msgs/DiagnosticStatus``).
Frames that arrive while one is reconstructed replace the waiting one (counted as dropped). A
frame that is malformed, has no cloth or yields no mesh is logged and gets no mesh; the node goes
on. The model is the ``checkpoints.<category>`` parameter (or ``checkpoint``); a bad checkpoint
stops the node at start-up naming the file and field.

Run: ``perception_node --ros-args --params-file <share>/medor_perception/config/perception.yaml -p category:=Shirt``
"""

from __future__ import annotations

import sys
import threading
import time
from collections import OrderedDict
from pathlib import Path

import torch
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, TransformStamped
from medor_msgs.msg import ClothMesh as ClothMeshMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import Marker

from medor_core import codecs
from medor_core.camera import CameraPairing, PinholeCamera
from medor_core.node_main import run_node
from medor_core.parameters import ParameterSpec, declare_parameters, refuse_unappliable_changes
from medor_core.paths import package_share
from medor_core.qos import DEPTH_IMAGE_QOS, EVENT_QOS, LATCHED_STATE_QOS, SENSOR_IMAGE_QOS
from medor_core.topics import (
    CAMERA_INFO_TOPIC,
    CAMERA_POSE_TOPIC,
    DEPTH_IMAGE_TOPIC,
    MESH_MARKER_TOPIC,
    MESH_RAW_TOPIC,
    MESH_TOPIC,
    PERCEPTION_TIMING_TOPIC,
)
from medor_core.types import CATEGORIES, ClothMesh, InvalidDataError
from medor_core.worker import Worker
from medor_perception.finetune import FinetuneConfig
from medor_perception.point_cloud_mesh import point_cloud_mesh
from medor_perception.preprocess import DEFAULT_MIN_HEIGHT_M
from medor_perception.reconstruct import ReconstructionConfig, Reconstructor

_FINETUNE = FinetuneConfig()
PARAMETERS = [
    ParameterSpec("method", "medor", "medor: reconstruct the full mesh (the model); vcd: the visible point cloud as "
                  "the mesh (VCD-style baseline, no model)", choices=("medor", "vcd")),
    ParameterSpec("category", "Shirt", "garment category of the model to use", choices=CATEGORIES),
    ParameterSpec("checkpoint", "", "model.pt of medor-train-perception ('' = checkpoints.<category>)"),
    *[ParameterSpec(f"checkpoints.{c}", "", f"the {c} model; a relative path is taken in share/medor_perception")
      for c in CATEGORIES],
    ParameterSpec("device", "cpu", "torch device", choices=("cpu", "cuda")),
    ParameterSpec("torch_threads", 1, "torch CPU threads", low=1, high=256),
    ParameterSpec("grid_resolution", 128, "WNF grid of the unit box (paper: 128)", low=16, high=256),
    ParameterSpec("finetune_iterations", _FINETUNE.iterations, "test-time fine-tuning iterations (0 = none)",
                  low=0, high=10_000),
    ParameterSpec("finetune_learning_rate", _FINETUNE.learning_rate, "Adam learning rate of fine-tuning",
                  low=1e-6, high=1.0),
    ParameterSpec("finetune_chamfer_weight", _FINETUNE.chamfer_weight, "weight of the chamfer term", low=0.0,
                  high=1e4),
    ParameterSpec("finetune_consistency_weight", _FINETUNE.consistency_weight, "weight of mapping consistency",
                  low=0.0, high=1e4),
    ParameterSpec("finetune_table_weight", _FINETUNE.table_weight, "weight of the table term", low=0.0, high=1e4),
    ParameterSpec("min_height", DEFAULT_MIN_HEIGHT_M, "pixels this far above the table are cloth, m (a real camera: 4-5 mm)",
                  low=0.0005, high=0.1),
    ParameterSpec("ransac_table", False, "refine the table plane with a RANSAC fit (open3d)"),
    ParameterSpec("image_qos", "latched", "depth subscription: latched (the simulator) or sensor_data (a camera)",
                  choices=("latched", "sensor_data")),
]


def configured_checkpoint(category: str) -> Path | None:
    """The installed config's model of ``category`` (``checkpoints.<category>`` of perception.yaml) when
    the file exists, else None: whether a runner can start perception for that category."""
    import yaml

    from medor_core.paths import package_config

    document = yaml.safe_load(package_config("medor_perception", "perception.yaml").read_text())
    name = (((document.get("perception_node") or {}).get("ros__parameters") or {}).get("checkpoints") or {}).get(
        category) or ""
    path = Path(name) if Path(name).is_absolute() else package_share("medor_perception") / name
    return path if name and path.is_file() else None


def resolve_checkpoint(values: dict) -> str:
    """The checkpoint file for the configured category; relative paths are taken in the package share."""
    path = values["checkpoint"] or values[f"checkpoints.{values['category']}"]
    if not path:
        raise ValueError(f"parameter 'checkpoints.{values['category']}' is empty and so is 'checkpoint': no "
                         f"perception model for {values['category']} (train one: make perception-model "
                         f"CATEGORY={values['category']})")
    path = Path(path)
    return str(path if path.is_absolute() else package_share("medor_perception") / path)


class PerceptionNode(Node):
    def __init__(self, argv: list[str] | None = None):
        super().__init__("perception_node")
        values = declare_parameters(self, PARAMETERS, argv)
        refuse_unappliable_changes(self, PARAMETERS)
        torch.set_num_threads(values["torch_threads"])
        finetune = FinetuneConfig(iterations=values["finetune_iterations"],
                                  learning_rate=values["finetune_learning_rate"],
                                  chamfer_weight=values["finetune_chamfer_weight"],
                                  consistency_weight=values["finetune_consistency_weight"],
                                  table_weight=values["finetune_table_weight"])
        config = ReconstructionConfig(grid_resolution=values["grid_resolution"], finetune=finetune,
                                      min_height_m=values["min_height"], ransac=values["ransac_table"])
        self.method, self.category = values["method"], values["category"]
        self.min_height = values["min_height"]
        self.reconstructor = None
        if self.method == "medor":
            checkpoint = resolve_checkpoint(values)
            self.reconstructor = Reconstructor(checkpoint, config, values["device"])
            if self.reconstructor.category != values["category"]:
                raise ValueError(f"{checkpoint}: field 'normalisers.category' is {self.reconstructor.category!r}, "
                                 f"the node's category is {values['category']!r}")
        self.worker = Worker("perception_node worker")
        self.cameras = CameraPairing()
        self.infos: OrderedDict[int, CameraInfo] = OrderedDict()  # recent CameraInfos by stamp
        self.lock = threading.Lock()
        self.latest_image = None  # the newest image while the camera is not known yet
        self.waiting = None  # the newest frame not yet reconstructed
        self.dropped = 0
        group = MutuallyExclusiveCallbackGroup()
        image_qos = DEPTH_IMAGE_QOS if values["image_qos"] == "latched" else SENSOR_IMAGE_QOS
        self.create_subscription(Image, DEPTH_IMAGE_TOPIC, self.on_image, image_qos, callback_group=group)
        self.create_subscription(CameraInfo, CAMERA_INFO_TOPIC, self.on_camera_info, LATCHED_STATE_QOS,
                                 callback_group=group)
        self.create_subscription(TransformStamped, CAMERA_POSE_TOPIC, self.on_camera_pose, LATCHED_STATE_QOS,
                                 callback_group=group)
        self.mesh_pub = self.create_publisher(ClothMeshMsg, MESH_TOPIC, LATCHED_STATE_QOS)
        self.raw_pub = self.create_publisher(ClothMeshMsg, MESH_RAW_TOPIC, LATCHED_STATE_QOS)
        self.marker_pub = self.create_publisher(Marker, MESH_MARKER_TOPIC, LATCHED_STATE_QOS)
        self.timing_pub = self.create_publisher(DiagnosticStatus, PERCEPTION_TIMING_TOPIC, EVENT_QOS)
        self.get_logger().info(f"reconstructing {values['category']} with {checkpoint}" if self.reconstructor else
                               f"meshing the visible point cloud of the {values['category']} (VCD-style)")

    # -- callbacks: decode cheaply, keep the newest ----------------------------------------------
    def on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self.cameras.update_intrinsics(codecs.intrinsics_from_camera_info(msg), msg.header.frame_id)
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a CameraInfo: {error}")
            return
        self.infos[codecs.stamp_from_msg(msg.header.stamp)] = msg
        while len(self.infos) > 16:
            self.infos.popitem(last=False)
        self.schedule()

    def on_camera_pose(self, msg: TransformStamped) -> None:
        try:
            self.cameras.update_pose(codecs.camera_pose_from_msg(msg))
        except InvalidDataError as error:
            self.get_logger().warning(f"dropped a camera pose: {error}")
            return
        self.schedule()

    def on_image(self, msg: Image) -> None:
        with self.lock:
            self.latest_image = msg
        self.schedule()

    def schedule(self) -> None:
        """Hand the newest image to the worker once the camera is known (the latched image may come
        before its CameraInfo or pose); an image still waiting is replaced and counted as dropped."""
        camera = self.cameras.camera()
        with self.lock:
            msg, self.latest_image = self.latest_image, None
            if msg is None:
                return
            if camera is None:
                self.latest_image = msg  # kept until the camera is known
                self.get_logger().info(f"waiting for the camera: {self.cameras.problem()}",
                                       throttle_duration_sec=5.0)
                return
            info = self.infos.get(codecs.stamp_from_msg(msg.header.stamp)) or next(reversed(self.infos.values()))
            if self.waiting is not None:
                self.dropped += 1
            self.waiting = (msg, info, camera)
        self.worker.submit(self.reconstruct_waiting)

    # -- the worker ------------------------------------------------------------------------------
    def reconstruct_waiting(self) -> None:
        with self.lock:
            waiting, self.waiting = self.waiting, None
        if waiting is None:
            return  # a newer frame's job took it
        msg, info, camera = waiting
        stamp = codecs.stamp_from_msg(msg.header.stamp)
        try:
            frame = codecs.depth_from_image_msg(msg, info)
            camera = PinholeCamera(frame.intrinsics, camera.world_from_camera)
            if self.reconstructor is None:
                begin = time.perf_counter()
                mesh = point_cloud_mesh(frame, camera, category=self.category, min_height=self.min_height)
                self.publish_point_cloud_mesh(mesh, stamp, time.perf_counter() - begin)
                return
            result = self.reconstructor(frame, camera)
        except InvalidDataError as error:  # malformed, no cloth, no mesh
            self.get_logger().warning(f"no mesh for the frame of stamp {stamp}: {error}")
            return
        except Exception as error:  # noqa: BLE001 - a bad frame must not end the node
            self.get_logger().error(f"reconstructing the frame of stamp {stamp} failed: {type(error).__name__}: "
                                    f"{error}")
            return
        self.raw_pub.publish(codecs.cloth_mesh_to_msg(result.mesh_raw))
        self.mesh_pub.publish(codecs.cloth_mesh_to_msg(result.mesh))
        self.marker_pub.publish(self.marker(result.full))
        self.timing_pub.publish(DiagnosticStatus(
            name="perception_node", message=f"the frame of stamp {stamp}",
            values=[KeyValue(key="stamp_ns", value=str(stamp)), KeyValue(key="vertices", value=str(result.mesh.num_vertices)),
                    *[KeyValue(key=f"{stage}_s", value=f"{seconds:.4f}") for stage, seconds in result.seconds.items()]]))
        times = ", ".join(f"{k} {v:.2f} s" for k, v in result.seconds.items())
        self.get_logger().info(f"mesh of {result.mesh.num_vertices} vertices for the frame of stamp {stamp} "
                               f"({times}; {self.dropped} frames dropped so far)")

    def publish_point_cloud_mesh(self, mesh: ClothMesh, stamp: int, seconds: float) -> None:
        self.mesh_pub.publish(codecs.cloth_mesh_to_msg(mesh))
        self.marker_pub.publish(self.marker(mesh))
        self.timing_pub.publish(DiagnosticStatus(name="perception_node", message=f"the frame of stamp {stamp}",
                                                 values=[KeyValue(key="stamp_ns", value=str(stamp)),
                                                         KeyValue(key="extraction_s", value=f"{seconds:.4f}")]))
        self.get_logger().info(f"point-cloud mesh of {mesh.num_vertices} vertices for the frame of stamp {stamp}")

    def marker(self, mesh: ClothMesh) -> Marker:
        marker = Marker(ns="medor_reconstruction", id=0, type=Marker.TRIANGLE_LIST, action=Marker.ADD)
        marker.header.frame_id = mesh.frame_id
        marker.header.stamp = codecs.stamp_to_msg(mesh.stamp_ns)
        corners = mesh.positions[mesh.faces.reshape(-1)]
        marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in corners]
        marker.scale.x = marker.scale.y = marker.scale.z = 1.0
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.9, 0.6, 0.2, 0.8
        return marker

    def destroy_node(self):
        self.worker.stop()
        return super().destroy_node()


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(PerceptionNode, "perception_node", args))


if __name__ == "__main__":
    main()
