"""Names of the graph's topics, services and actions (DESIGN.md section 1a), in one place so that
nodes, runners, the recorder and the tests agree; their QoS is in ``medor_core.qos``."""

DEPTH_IMAGE_TOPIC = "/camera/depth/image_raw"
CAMERA_INFO_TOPIC = "/camera/depth/camera_info"
#: geometry_msgs/TransformStamped world <- the CameraInfo's optical frame (no TF in this graph).
CAMERA_POSE_TOPIC = "/camera/depth/camera_pose"
CLOTH_STATE_TOPIC = "/sim/cloth_state"
MESH_TOPIC = "/medor/mesh"
MESH_RAW_TOPIC = "/medor/mesh_raw"
#: visualization_msgs/Marker triangle list of the reconstructed (fine-tuned) full mesh, for RViz.
MESH_MARKER_TOPIC = "/medor/mesh_marker"
DECISION_TOPIC = "/medor/decision"
MARKERS_TOPIC = "/medor/markers"
PICK_PLACE_ACTION = "/medor/pick_place"
PREDICT_ROLLOUTS_SERVICE = "/medor/predict_rollouts"
RESET_SERVICE = "/sim/reset"
#: Heartbeats (medor_core.qos.HEARTBEAT_QOS) of the two servers the planner depends on.
PICK_PLACE_HEARTBEAT_TOPIC = "/medor/pick_place/alive"
DYNAMICS_HEARTBEAT_TOPIC = "/medor/predict_rollouts/alive"
