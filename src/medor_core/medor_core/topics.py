"""Names of the graph's topics, services and actions (DESIGN.md section 1a), in one place so that
nodes, runners, the recorder and the tests agree; their QoS is in ``medor_core.qos``."""

DEPTH_IMAGE_TOPIC = "/camera/depth/image_raw"
CAMERA_INFO_TOPIC = "/camera/depth/camera_info"
#: geometry_msgs/TransformStamped world <- the CameraInfo's optical frame (no TF in this graph).
CAMERA_POSE_TOPIC = "/camera/depth/camera_pose"
CLOTH_STATE_TOPIC = "/sim/cloth_state"
#: The simulator's full-resolution mesh in its own vertex order (ground truth for the evaluation).
CLOTH_FULL_TOPIC = "/sim/cloth_state_full"
MESH_TOPIC = "/medor/mesh"
MESH_RAW_TOPIC = "/medor/mesh_raw"
#: diagnostic_msgs/DiagnosticStatus per reconstructed frame: its stamp and the seconds of each stage.
PERCEPTION_TIMING_TOPIC = "/medor/perception/timing"
#: visualization_msgs/Marker triangle list of the reconstructed (fine-tuned) full mesh, for RViz.
MESH_MARKER_TOPIC = "/medor/mesh_marker"
DECISION_TOPIC = "/medor/decision"
MARKERS_TOPIC = "/medor/markers"
PICK_PLACE_ACTION = "/medor/pick_place"
PREDICT_ROLLOUTS_SERVICE = "/medor/predict_rollouts"
RESET_SERVICE = "/sim/reset"
#: PredictRollouts answered by the simulator itself (each candidate simulated): the evaluation's ceiling.
SIM_ROLLOUTS_SERVICE = "/sim/predict_rollouts"
#: Heartbeats (medor_core.qos.HEARTBEAT_QOS) of the two servers the planner depends on.
PICK_PLACE_HEARTBEAT_TOPIC = "/medor/pick_place/alive"
DYNAMICS_HEARTBEAT_TOPIC = "/medor/predict_rollouts/alive"
