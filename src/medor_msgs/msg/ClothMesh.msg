# A triangle mesh of one garment: ground truth from the simulator (/sim/cloth_state), or the
# reconstruction of the perception node (/medor/mesh, /medor/mesh_raw).
# N = num_vertices, F = number of faces. All arrays are flat and row-major; shapes in brackets.
# Geometry is float32, metres, in header.frame_id (normally "world": table plane z = 0, z up).

std_msgs/Header header

# Garment category: one of CATEGORY_* below, or "" when unknown.
string category
string CATEGORY_TROUSERS = "Trousers"
string CATEGORY_SHIRT = "Shirt"
string CATEGORY_DRESS = "Dress"
string CATEGORY_SKIRT = "Skirt"
string CATEGORY_JUMPSUIT = "Jumpsuit"
# A square single-layer test cloth of the simulator, not a garment.
string CATEGORY_SHEET = "Sheet"

# Number of vertices N. Every per-vertex array below has N rows (or is empty where optional).
uint32 num_vertices

# [N*3] vertex positions x, y, z.
float32[] positions

# [N*3] per-vertex canonical coordinates in the garment category's canonical box (unitless,
# each component in [0, 1]); empty when unknown.
float32[] canonical_coords

# [N*3] rest-pose (canonical, as-worn) vertex positions in metres, from which the dynamics
# model takes rest lengths of mesh edges; empty when unknown (then the current positions are
# taken as rest).
float32[] rest_positions

# [F*3] triangle vertex indices into positions, counter-clockwise seen from the front.
uint32[] faces

# [N] 1 where the vertex is seen by the camera, 0 where occluded; empty when unknown.
uint8[] visibility

# Where the mesh came from: SOURCE_* below.
string source
string SOURCE_SIM_GROUND_TRUTH = "sim_ground_truth"
string SOURCE_PERCEPTION = "perception"
string SOURCE_PERCEPTION_RAW = "perception_raw"
