"""Cloth physics shared by the simulator and the physics dynamics model: MuJoCo flex cloth on a table.

``ClothWorld`` is one cloth on a table (z = 0) with a spherical picker, and the pick-and-place
primitive (reference code) every backend shares: grab the vertex nearest the pick point and the
cloth around it within the picker radius (only vertices joined to it by mesh edges inside that
radius: a gripper closing on the top layer does not take the layers under it, which would make a
fold impossible to open), move the picker along the straight line to the place point in
``move_steps`` control steps of ``control_dt`` (paper: 50 x 0.01 s), release, settle
``settle_steps`` (30). Each control step runs as many physics steps of the backend's own timestep
as fit; after every control step the state is checked for divergence (``SimulationDivergedError``).
``MujocoClothWorld`` is the MuJoCo flex backend (``flexcomp type="mesh" dim="2"`` with edge
equalities, self-collision ``selfcollide="auto"``, bending springs and, off by default, linear
bending (``quadratic_bending``), a mocap picker attached through one inactive-by-default
``connect`` equality per vertex).

It lives in medor_core because two packages run it: the simulator (``medor_sim_bridge.world``,
which adds the PyBullet backend and re-exports these names) and dynamics_node's ``mujoco`` model
(``medor_dynamics.physics_model``), which rolls candidates forward with the same physics on the
planning mesh; a robot-side package must not import the simulator (DESIGN).

A cloth is any object with ``rest_positions`` (V, 3), ``faces`` (F, 3), ``layer`` (V,) int (+1
front, -1 back, 0 on a seam) and ``num_vertices`` (``ClothPattern``): a simulator ``Garment``, or
the ``ClothBody`` the dynamics model makes from a planning mesh. ``import mujoco`` is lazy (only a
world that runs needs it).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from medor_core.overrides import field_overrides
from medor_core.topology import edge_lengths, hinges, unique_edges

GRAVITY = 9.81  # m / s^2


class ClothPattern(Protocol):
    """What a world needs of a cloth: see the module docstring."""

    rest_positions: np.ndarray
    faces: np.ndarray
    layer: np.ndarray

    @property
    def num_vertices(self) -> int: ...


class SimulationDivergedError(RuntimeError):
    """The cloth state became non-physical (non-finite, through the table, far away, torn)."""


class NothingToGrabError(ValueError):
    """No cloth vertex lies within reach of the pick point."""


@dataclass(frozen=True)
class PrimitiveParams:
    """The pick-and-place primitive (paper Table 5 and reference code)."""

    control_dt: float = 0.01  # s per primitive step (Flex dt)
    move_steps: int = 50
    settle_steps: int = 30
    picker_radius: float = 0.01  # m (paper)
    pick_threshold: float = 0.00625  # m (paper): reach beyond the picker radius
    record_interval: float = 0.05  # s of simulated time between recorded frames (GNN dt)


@dataclass(frozen=True)
class DivergenceLimits:
    below_table: float = 0.02  # m a vertex may sink below z = 0 (transient contact penetration at 10-20 g: ~1.1 cm)
    workspace_half_extent: float = 1.0  # m from the origin in x and y
    max_height: float = 1.0  # m
    max_edge_stretch: float = 2.5  # edge length / rest length


#: The largest eigenvalue of the linear bending force x timestep^2 / vertex mass a world accepts
#: (``MujocoParams.bending_rigidity``; an explicit force diverges beyond about 10).
MAX_EXPLICIT_BENDING = 4.0

#: MuJoCo bending springs of the default physics, N/m (``MujocoParams.bending_stiffness``).
DEFAULT_BENDING_STIFFNESS = 1.0
#: What saved states, episodes and collections that record no bending springs were made with: files
#: written before the springs existed, on the limp cloth.
BENDING_STIFFNESS_OF_OLDER_FILES = 0.0
#: The physics that saved states, episodes and collection manifests record (fields named as the
#: world's attributes), each with what a file written before the field existed was made with: no
#: springs, no linear bending. A file is refused by a world whose value differs.
PHYSICS_OF_OLDER_FILES = {"bending_stiffness": BENDING_STIFFNESS_OF_OLDER_FILES, "bending_rigidity": 0.0}


@dataclass(frozen=True)
class MujocoParams:
    timestep: float = 0.002
    iterations: int = 100  # Newton iterations
    edge_solref: tuple[float, float] = (0.004, 1.0)
    edge_damping: float = 0.001
    vertex_radius: float = 0.002  # m, flex collision radius
    contact_margin: float = 0.002
    contact_solref: tuple[float, float] = (0.004, 1.0)
    friction: float = 0.8
    areal_density: float = 0.2  # kg / m^2 of one layer
    grab_solref: tuple[float, float] = (0.004, 1.0)
    # Bending springs (see ``bending_springs``): stiffness k in N/m of each spring (force k x its
    # change of length), damping in N s/m along it. 0 = no bending term, the cloth has no bending
    # stiffness (bit-identical to the backend before the term existed). The forces are explicit:
    # stable while (springs per vertex ~6) x k dt^2 / vertex mass stays well below 1; vertex mass =
    # areal_density x area / V, ~5e-5-8e-5 kg at the default resolution. The default (1 N/m) was
    # chosen by medor-eval on 10 unseen states at rest per category: the Oracle's flattening NI
    # after 3 went from 0.08 to 0.53 (Shirt) and from 0.15 to 0.39 (Trousers) (docs/planning.md).
    bending_stiffness: float = DEFAULT_BENDING_STIFFNESS
    bending_damping: float = 0.0
    # Linear bending (``quadratic_bending``): flexural rigidity B in N m, the fabric property of the
    # cantilever test (bending length c = (B / (areal_density g))^(1/3); apparel fabrics about 1-4 cm,
    # B ~ 2e-6-1.3e-4 N m at 0.2 kg/m^2). The springs above resist a bend by the fourth power of its
    # angle and so barely resist a gentle one (bench/fabric_cantilever.py); this term resists it as
    # fabric does. Explicit like the springs; 0 = off (bit-identical to the backend without it).
    bending_rigidity: float = 0.0


def mujoco_overrides(items: list[str]) -> dict:
    """``NAME=VALUE`` strings as ``MujocoParams`` field overrides (tuples as comma-separated values),
    for ``dataclasses.replace``; ValueError names an unknown field."""
    return field_overrides(MujocoParams(), items)


@dataclass(frozen=True, eq=False)
class PickPlaceResult:
    """picked_vertex: index of the vertex nearest the pick point.
    frames: (T, V, 3) float32 positions every ``record_interval`` s, first = before the move.
    picker: (T, 3) float32 picker positions at those times (NaN once released).
    """

    picked_vertex: int
    grabbed: np.ndarray
    frames: np.ndarray
    picker: np.ndarray


def bending_springs(garment: ClothPattern) -> tuple[np.ndarray, np.ndarray]:
    """Bending springs of mass-spring cloth: (H, 2) vertex pairs and (H,) float64 rest lengths, m.

    For every mesh edge shared by exactly two triangles, a spring joins the two vertices opposite it;
    its rest length is their distance with the two triangles unfolded flat (from the rest edge
    lengths: the rest pose of a garment is inflated, its flat pattern is the rest state of the
    cloth). Edges on a seam (the two triangles on different layers) get none: the flat rest pose of a
    seam is folded, sewn layers lying on each other."""
    return hinge_springs(garment.rest_positions, same_layer_hinges(garment))


def same_layer_hinges(garment: ClothPattern) -> np.ndarray:
    """The (H, 4) hinges [a, b, c, d] (``topology.hinges``) of ``garment`` whose two triangles lie on
    one layer: seams, whose flat rest pose is folded, left out (the bending springs' and linear
    bending's hinges)."""
    layer = garment.layer.astype(np.int64)
    rows = hinges(garment.faces)
    a, b, c, d = rows.T
    return rows[np.sign(layer[a] + layer[b] + layer[c]) == np.sign(layer[a] + layer[b] + layer[d])]


def hinge_springs(rest_positions: np.ndarray, hinge_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Springs across the given (H, 4) hinges (a, b: the shared edge; c, d: the opposite vertices,
    ``topology.hinges``): (H, 2) pairs (c, d) and (H,) float64 distances of c and d with the two
    triangles unfolded flat, from the edge lengths of (V, 3) ``rest_positions``."""
    (_, _, c, d), (_, _, xc, xd) = unfold_hinges(rest_positions, hinge_rows)
    return np.column_stack([c, d]), np.hypot(*(xc - xd).T)  # hypot, as before the unfolding was shared


def unfold_hinges(rest_positions: np.ndarray, hinge_rows: np.ndarray):
    """The (H, 4) hinges [a, b, c, d] unfolded flat from the edge lengths of (V, 3)
    ``rest_positions``: their vertex indices (a, b, c, d) and (H, 2) plane coordinates of each, a at
    (0, 0), b at (|ab|, 0), c above the edge and d below it."""
    p = rest_positions.astype(np.float64)
    a, b, c, d = np.asarray(hinge_rows, np.int64).reshape(-1, 4).T

    def length(i, j):
        return np.linalg.norm(p[i] - p[j], axis=1)

    ab = length(a, b)

    def apex(ac, bc):  # the third vertex with a at (0, 0) and b at (ab, 0): (x, |y|)
        x = (ac ** 2 - bc ** 2 + ab ** 2) / (2 * ab)
        return x, np.sqrt(np.maximum(ac ** 2 - x ** 2, 0.0))

    xc, yc = apex(length(a, c), length(b, c))
    xd, yd = apex(length(a, d), length(b, d))
    zero = np.zeros_like(ab)
    return (a, b, c, d), (np.column_stack([zero, zero]), np.column_stack([ab, zero]), np.column_stack([xc, yc]),
                          np.column_stack([xd, -yd]))


def quadratic_bending(rest_positions: np.ndarray, hinge_rows: np.ndarray):
    """The (V, V) scipy CSR matrix Q of the quadratic bending energy E = B/2 sum_xyz x^T Q x (x: one
    coordinate of every vertex) over the given (H, 4) hinges [a, b, c, d] (``topology.hinges``), each
    unfolded flat from the edge lengths of (V, 3) ``rest_positions`` (the flat pattern is the rest
    state): Bergou, Wardetzky, Harmon, Zorin and Grinspun, "A quadratic bending model for
    inextensible surfaces" (SGP 2006), with cotangent weights of the flat hinge, each hinge weighed
    by 1 / (area of its two triangles). For isometric bends of a flat rest state E approximates the
    plate energy B/2 integral of kappa^2 dA (a cylinder: kappa = 1/R; tested), and the bending force
    -B Q x is linear in the positions and zero on the flat cloth. Written by hand: MuJoCo's own flex
    bending needs its ``discrete`` integrator, and no library of the field exposes this matrix."""
    n = len(rest_positions)
    (a, b, c, d), (x0, x1, x2, x3) = unfold_hinges(rest_positions, hinge_rows)

    def cot(u, v):
        cross = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        return (u * v).sum(axis=1) / np.maximum(np.abs(cross), 1e-15)

    e0, e1, e2, e3, e4 = x1 - x0, x2 - x0, x3 - x0, x2 - x1, x3 - x1
    c01, c02, c03, c04 = cot(e0, e1), cot(e0, e2), cot(-e0, e3), cot(-e0, e4)
    weights = np.column_stack([c03 + c04, c01 + c02, -c01 - c03, -c02 - c04])  # (H, 4) at a, b, c, d
    area = 0.5 * x1[:, 0] * (x2[:, 1] - x3[:, 1])  # of the two triangles
    # the paper weighs a hinge by 3 / area; 1 / area makes E the plate energy (a cylinder of this
    # triangulation: 2.94-2.99 x with 3 / area, 1 in the limit of a large sheet)
    scale = 1.0 / np.maximum(area, 1e-15)
    stencil = np.column_stack([a, b, c, d])
    rows = np.repeat(stencil, 4, axis=1).ravel()
    cols = np.tile(stencil, (1, 4)).ravel()
    values = (scale[:, None, None] * weights[:, :, None] * weights[:, None, :]).ravel()
    return coo_matrix((values, (rows, cols)), shape=(n, n)).tocsr()


def garment_area(garment: ClothPattern) -> float:
    p = garment.rest_positions.astype(np.float64)
    f = garment.faces
    return float(0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1).sum())


class ClothWorld(abc.ABC):
    """One garment on a table with a picker. Subclasses implement the physics calls."""

    backend: str = ""

    #: MuJoCo's bending-spring stiffness, N/m (``MujocoParams.bending_stiffness``); 0 for other backends.
    bending_stiffness = 0.0
    #: MuJoCo's linear bending, N m (``MujocoParams.bending_rigidity``); 0 for other backends.
    bending_rigidity = 0.0

    def __init__(self, limits: DivergenceLimits = DivergenceLimits()):
        self.limits = limits
        self.garment: ClothPattern | None = None
        self._edges = np.zeros((0, 2), np.int64)
        self._rest_lengths = np.zeros(0)

    # -- backend API ---------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def timestep(self) -> float:
        """Physics timestep of the backend, s."""

    @abc.abstractmethod
    def _load(self, garment: ClothPattern, positions: np.ndarray) -> None: ...

    @abc.abstractmethod
    def set_positions(self, positions: np.ndarray) -> None:
        """Teleport the vertices to (V, 3) positions with zero velocity."""

    @abc.abstractmethod
    def positions(self) -> np.ndarray:
        """(V, 3) float64 vertex positions, metres, in the garment's vertex order."""

    @abc.abstractmethod
    def set_gravity_scale(self, scale: float) -> None:
        """Gravity = scale x 9.81 m/s^2 downwards (the paper flattens goals at 10-20 g)."""

    @abc.abstractmethod
    def _physics_step(self) -> None: ...

    @abc.abstractmethod
    def _attach(self, vertices: np.ndarray, picker_position: np.ndarray) -> None: ...

    @abc.abstractmethod
    def _move_picker(self, target: np.ndarray) -> None: ...

    @abc.abstractmethod
    def _detach(self) -> None: ...

    def close(self) -> None:
        """Free the backend's resources."""

    # -- shared behaviour ----------------------------------------------------------------------
    def load(self, garment: ClothPattern, positions: np.ndarray | None = None) -> None:
        """Put ``garment`` in the world; its rest pose gives the rest lengths. ``positions``
        (V, 3) defaults to the rest pose."""
        start = garment.rest_positions if positions is None else np.asarray(positions, np.float64)
        if start.shape != garment.rest_positions.shape:
            raise ValueError(f"positions: expected shape {garment.rest_positions.shape}, got {start.shape}")
        self.check_physics(garment)
        self.garment = garment
        self._edges = unique_edges(garment.faces)
        self._rest_lengths = edge_lengths(garment.rest_positions, self._edges)
        self._load(garment, start)

    def check_physics(self, garment: ClothPattern) -> None:
        """ValueError naming the parameter when this world's physics cannot run ``garment``; cheap
        (no world is built). ``load`` calls it before it changes anything, so a refused garment
        leaves the world as it was."""

    def edge_stretch(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(E,) edge length / rest length of the current (or given) positions."""
        current = self.positions() if positions is None else positions
        return edge_lengths(current, self._edges) / self._rest_lengths

    def check_divergence(self, positions: np.ndarray | None = None) -> None:
        positions = self.positions() if positions is None else positions
        limits = self.limits
        if not np.isfinite(positions).all():
            raise SimulationDivergedError(f"{self.backend}: non-finite vertex positions")
        if positions[:, 2].min() < -limits.below_table:
            raise SimulationDivergedError(f"{self.backend}: vertex {positions[:, 2].min():.3f} m below the table")
        if np.abs(positions[:, :2]).max() > limits.workspace_half_extent or positions[:, 2].max() > limits.max_height:
            raise SimulationDivergedError(f"{self.backend}: vertex far outside the workspace")
        stretch = self.edge_stretch(positions).max()
        if stretch > limits.max_edge_stretch:
            raise SimulationDivergedError(f"{self.backend}: edge stretched to {stretch:.2f} x its rest length")

    def advance(self, duration: float, picker_target: np.ndarray | None = None) -> None:
        """Run physics for ``duration`` s (whole backend steps), picker driven to ``picker_target``."""
        if picker_target is not None:
            self._move_picker(np.asarray(picker_target, np.float64))
        for _ in range(max(1, int(round(duration / self.timestep)))):
            self._physics_step()
        self.check_divergence()

    def settle(self, duration: float, control_dt: float = PrimitiveParams.control_dt) -> None:
        for _ in range(max(1, int(round(duration / control_dt)))):
            self.advance(control_dt)

    def vertices_to_grab(self, pick: np.ndarray, params: PrimitiveParams) -> tuple[int, np.ndarray]:
        """Nearest vertex to ``pick`` (within reach) and the vertices within the picker radius of it
        that are joined to it through mesh edges inside that radius (its own layer, not those under it).

        When no vertex is within reach of the point itself, the gripper comes down vertically at the
        pick's (x, y) and closes on the highest vertex within reach of that vertical line (the top
        layer it meets): a pick a reconstruction put a little above or below the cloth still grasps
        it, as a top-down gripper does; picks at a vertex (the oracle's, the data's) are unchanged."""
        positions = self.positions()
        distance = np.linalg.norm(positions - pick, axis=1)
        nearest = int(np.argmin(distance))
        reach = params.picker_radius + params.pick_threshold
        if distance[nearest] > reach:
            below = np.flatnonzero(np.linalg.norm(positions[:, :2] - pick[:2], axis=1) <= reach)
            if not len(below):
                raise NothingToGrabError(f"no cloth within {reach:.4f} m of the pick point or under it "
                                         f"(nearest vertex {distance[nearest]:.4f} m away)")
            nearest = int(below[np.argmax(positions[below, 2])])
        around = np.flatnonzero(np.linalg.norm(positions - positions[nearest], axis=1) <= params.picker_radius)
        inside = np.zeros(len(positions), bool)
        inside[around] = True
        edges = self._edges[inside[self._edges].all(axis=1)]
        graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(positions),) * 2)
        _, component = connected_components(graph, directed=False)
        return nearest, around[component[around] == component[nearest]]

    def pick_and_place(self, pick: np.ndarray, place: np.ndarray, params: PrimitiveParams = PrimitiveParams(),
                       on_step=None) -> PickPlaceResult:
        """Execute the primitive; returns the trajectory sampled every ``record_interval`` s.

        ``on_step(step, total, picker)`` is called after every control step when given: ``step`` of
        ``total`` (move steps, then settle steps), ``picker`` the picker's target (3,) or None once it
        has released. An exception it raises during the move (a canceled goal) releases the cloth
        and propagates, without the settle."""
        pick, place = np.asarray(pick, np.float64), np.asarray(place, np.float64)
        nearest, grabbed = self.vertices_to_grab(pick, params)
        start = self.positions()[nearest]
        record_every = max(1, int(round(params.record_interval / params.control_dt)))
        total = params.move_steps + params.settle_steps
        frames, picker = [self.positions().astype(np.float32)], [start.astype(np.float32)]
        self._attach(grabbed, start)
        try:
            for k in range(1, params.move_steps + 1):
                target = start + (place - start) * k / params.move_steps
                self.advance(params.control_dt, target)
                if on_step is not None:
                    on_step(k, total, target)
                if k % record_every == 0:
                    frames.append(self.positions().astype(np.float32))
                    picker.append(target.astype(np.float32))
        finally:
            self._detach()
        for k in range(1, params.settle_steps + 1):
            self.advance(params.control_dt)
            if on_step is not None:
                on_step(params.move_steps + k, total, None)
            if (params.move_steps + k) % record_every == 0:
                frames.append(self.positions().astype(np.float32))
                picker.append(np.full(3, np.nan, np.float32))
        return PickPlaceResult(picked_vertex=nearest, grabbed=grabbed, frames=np.stack(frames),
                               picker=np.stack(picker))


# --- MuJoCo flex ---------------------------------------------------------------------------------

def obj_text(positions: np.ndarray, faces: np.ndarray) -> str:
    """Wavefront OBJ text of a triangle mesh (both backends load the garment from it)."""
    vertices = "".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in positions)
    return vertices + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


class MujocoClothWorld(ClothWorld):
    backend = "mujoco"

    def __init__(self, params: MujocoParams = MujocoParams(), limits: DivergenceLimits = DivergenceLimits()):
        super().__init__(limits)
        self.params = params
        self._model = self._data = None
        self._checked_quadratic, self._checked_garment = None, None

    @property
    def bending_stiffness(self) -> float:
        return self.params.bending_stiffness

    @property
    def bending_rigidity(self) -> float:
        return self.params.bending_rigidity

    @property
    def timestep(self) -> float:
        return self.params.timestep

    def _xml(self, garment: ClothPattern) -> str:
        p = self.params
        mass = p.areal_density * garment_area(garment)
        grabs = "".join(f'<connect name="grab{i}" body1="picker" body2="cloth_{i}" anchor="0 0 0" active="false" '
                        f'solref="{p.grab_solref[0]} {p.grab_solref[1]}"/>' for i in range(garment.num_vertices))
        return f"""
<mujoco model="cloth_world">
  <option timestep="{p.timestep}" gravity="0 0 -{GRAVITY}" integrator="implicitfast" solver="Newton" iterations="{p.iterations}"
          tolerance="1e-6"/>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.01" friction="{p.friction}"/>
    <body name="picker" mocap="true" pos="0 0 0.6"/>
    <flexcomp name="cloth" type="mesh" file="garment.obj" dim="2" radius="{p.vertex_radius}" mass="{mass}">
      <edge equality="true" solref="{p.edge_solref[0]} {p.edge_solref[1]}" damping="{p.edge_damping}"/>
      <contact selfcollide="auto" margin="{p.contact_margin}" friction="{p.friction}"
               solref="{p.contact_solref[0]} {p.contact_solref[1]}"/>
    </flexcomp>
  </worldbody>
  <equality>{grabs}</equality>
</mujoco>"""

    def _load(self, garment: ClothPattern, positions: np.ndarray) -> None:
        import mujoco

        obj = obj_text(garment.rest_positions.astype(np.float64), garment.faces)
        self._model = mujoco.MjModel.from_xml_string(self._xml(garment), {"garment.obj": obj.encode()})
        self._data = mujoco.MjData(self._model)
        model = self._model
        body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"cloth_{i}")
                             for i in range(garment.num_vertices)])
        joint_start = model.body_jntadr[body_ids]
        if (model.body_jntnum[body_ids] != 3).any():
            raise RuntimeError("mujoco: expected three slide joints per flex vertex")
        self._qpos_index = model.jnt_qposadr[joint_start[:, None] + np.arange(3)]  # (V, 3)
        self._qvel_index = model.jnt_dofadr[joint_start[:, None] + np.arange(3)]
        self._body_origin = model.body_pos[body_ids].copy()
        self._grab_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"grab{i}")
                                   for i in range(garment.num_vertices)])
        self._vertex_start = int(model.flex_vertadr[0])
        self._data.qfrc_applied[:] = 0.0
        self._bending = None
        self._quadratic = self._checked_quadratic  # built by check_physics for this garment (load calls both)
        if self.params.bending_stiffness > 0.0:
            pairs, rest = bending_springs(garment)
            n, h = garment.num_vertices, len(pairs)
            # (V, H) incidence: + at the spring's first vertex, - at its second
            incidence = coo_matrix((np.r_[np.ones(h), -np.ones(h)], (pairs.T.ravel(), np.tile(np.arange(h), 2))),
                                   shape=(n, h)).tocsr()
            self._bending = (pairs, rest, incidence)
        self.set_positions(positions)

    def check_physics(self, garment: ClothPattern) -> None:
        """Builds the linear bending's (V, V) stiffness B Q of ``garment`` (kept for ``_load``) and
        refuses it, naming ``bending_rigidity``, when the explicit force is beyond the step's stable
        range on this mesh: its largest eigenvalue x timestep^2 / vertex mass above
        MAX_EXPLICIT_BENDING (the Sheet at 0.018 m diverged at 12.6 and held at 6 in the cantilever
        test; the ratio grows as the mesh's edge length^-4)."""
        from scipy.sparse.linalg import eigsh

        if self._checked_quadratic is not None and garment is self._checked_garment:
            return  # the garment checked last (the mujoco model loads one per candidate): its stiffness is kept
        self._checked_quadratic, self._checked_garment = None, None
        if self.params.bending_rigidity <= 0.0:
            return
        stiffness = self.params.bending_rigidity * quadratic_bending(garment.rest_positions, same_layer_hinges(garment))
        vertex_mass = self.params.areal_density * garment_area(garment) / garment.num_vertices  # flexcomp: equal
        largest = float(eigsh(stiffness, k=1, which="LA", return_eigenvectors=False)[0])
        ratio = largest * self.timestep ** 2 / vertex_mass
        if ratio > MAX_EXPLICIT_BENDING:
            limit = self.params.bending_rigidity * MAX_EXPLICIT_BENDING / ratio
            raise ValueError(f"bending_rigidity: {self.params.bending_rigidity:g} N m is beyond the explicit step's "
                             f"stable range on this mesh ({ratio:.1f} > {MAX_EXPLICIT_BENDING:g}; at most {limit:.3g} N m "
                             f"at timestep {self.timestep:g} s): lower it, the timestep or the mesh resolution")
        self._checked_quadratic, self._checked_garment = stiffness, garment

    def set_positions(self, positions: np.ndarray) -> None:
        import mujoco

        data = self._data
        data.qpos[self._qpos_index] = np.asarray(positions, np.float64) - self._body_origin
        data.qvel[self._qvel_index] = 0.0
        mujoco.mj_forward(self._model, data)

    def set_gravity_scale(self, scale: float) -> None:
        self._model.opt.gravity[:] = (0.0, 0.0, -GRAVITY * scale)

    def set_edge_rest_lengths(self, positions: np.ndarray, stretch_reference: np.ndarray | None = None) -> None:
        """Rest every stretch equality (``flexedge_length0``) at its edge's length in (V, 3)
        ``positions`` instead of the rest pose (and measure stretch against those lengths), so that a
        cloth loaded there is at rest in stretch. Bending springs keep their rest lengths. With (V, 3)
        ``stretch_reference`` (e.g. the rest pose) the divergence check measures stretch against the
        longer of an edge's two lengths: an edge that ``positions`` squeeze to a millimetre (a
        reconstructed mesh has such) is no divergence when it opens to its rest length."""
        import mujoco

        model = self._model
        flex_edges = slice(model.flex_edgeadr[0], model.flex_edgeadr[0] + model.flex_edgenum[0])
        model.flexedge_length0[flex_edges] = edge_lengths(positions, model.flex_edge[flex_edges] - self._vertex_start)
        self._rest_lengths = edge_lengths(positions, self._edges)
        if stretch_reference is not None:
            self._rest_lengths = np.maximum(self._rest_lengths, edge_lengths(stretch_reference, self._edges))
        mujoco.mj_forward(model, self._data)

    def positions(self) -> np.ndarray:
        n = self.garment.num_vertices
        return self._data.flexvert_xpos[self._vertex_start:self._vertex_start + n].copy()

    def _physics_step(self) -> None:
        import mujoco

        if self._bending is not None or self._quadratic is not None:
            self._apply_bending()
        mujoco.mj_step(self._model, self._data)

    def _apply_bending(self) -> None:
        """Bending-spring forces (``bending_springs``) into ``qfrc_applied`` at the vertex dofs.

        Written by hand because MuJoCo's own flex bending (``elasticity elastic2d="bend"``) needs
        the ``discrete``/Euler integrator and this backend runs ``implicitfast``; the forces are
        therefore explicit in the step (see ``MujocoParams.bending_stiffness`` for the stable range)."""
        data, p = self._data, self.params
        positions = data.qpos[self._qpos_index] + self._body_origin
        force = np.zeros_like(positions)
        if self._bending is not None:
            pairs, rest, incidence = self._bending
            velocities = data.qvel[self._qvel_index]
            delta = positions[pairs[:, 1]] - positions[pairs[:, 0]]
            length = np.linalg.norm(delta, axis=1)
            direction = delta / np.maximum(length, 1e-12)[:, None]
            tension = p.bending_stiffness * (length - rest)
            if p.bending_damping > 0.0:
                tension += p.bending_damping * ((velocities[pairs[:, 1]] - velocities[pairs[:, 0]]) * direction).sum(axis=1)
            force += incidence @ (tension[:, None] * direction)
        if self._quadratic is not None:  # -B Q x, the quadratic model's force
            force -= self._quadratic @ positions
        data.qfrc_applied[self._qvel_index] = force

    def _attach(self, vertices: np.ndarray, picker_position: np.ndarray) -> None:
        import mujoco

        self._data.mocap_pos[0] = picker_position
        positions = self.positions()
        for vertex in vertices:
            eq = self._grab_ids[vertex]
            self._model.eq_data[eq, 0:3] = positions[vertex] - picker_position  # anchor in the picker frame
            self._model.eq_data[eq, 3:6] = 0.0  # the vertex body's origin
            self._data.eq_active[eq] = 1
        mujoco.mj_forward(self._model, self._data)

    def _move_picker(self, target: np.ndarray) -> None:
        self._data.mocap_pos[0] = target

    def _detach(self) -> None:
        self._data.eq_active[self._grab_ids] = 0


# --- PyBullet ------------------------------------------------------------------------------------
