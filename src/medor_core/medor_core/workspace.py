"""The numbers of the work cell that every node and runner shares: frame ids, camera pose, workspace.

One source for each (DESIGN.md section 4; paper Appendix): the table frame ``world`` (table plane
z = 0, z up), the depth camera's optical frame looking straight down from 0.65 m with a 45 degree
field of view over a 200 x 200 image, and the 0.53 m x 0.53 m workspace centred at the origin.
Nodes take these as parameter defaults; the camera pose reaches the planner and perception as a
message (``/camera/depth/camera_pose``, see ``medor_core.codecs.camera_pose_to_msg``), never as a
literal in their code.
"""

from __future__ import annotations

#: The table frame: table plane z = 0, z up (REP 103).
WORLD_FRAME = "world"
#: The depth camera's optical frame (z forward, x right, y down).
CAMERA_OPTICAL_FRAME = "camera_depth_optical_frame"

#: Camera height above the table, metres (paper: 0.65 m).
CAMERA_HEIGHT_M = 0.65
#: Horizontal field of view, degrees: covers the 0.53 m workspace at 0.65 m (ref code; DESIGN.md section 4).
CAMERA_FOV_DEG = 45.0
#: Depth image size, pixels (paper: 200 x 200).
IMAGE_SIZE_PX = 200

#: Half the side of the square workspace centred at the table origin, metres (paper: 0.53 m).
WORKSPACE_HALF_EXTENT_M = 0.265
#: Highest place point a pick-and-place may ask for, metres above the table.
MAX_PLACE_HEIGHT_M = 0.3
