"""Training targets of the reconstruction: WNF of the canonical mesh, query points, flow targets.

GarmentNets-style shape completion learns the generalized winding-number field (WNF) of a garment's
canonical mesh (canonical coordinates, the per-category unit box [0, 1]^3): ~1 inside the garment's
volume, ~0 outside, changing smoothly across the openings (waist, hems, neck, cuffs...). Its targets
are the WNF at query points (uniform in the box plus perturbed surface samples), and the flow
targets of the canonical-to-observation warp: where each canonical surface sample sits in the
observed (simulated) mesh, by barycentric interpolation of the same face (vertex i of the
canonical mesh is vertex i of the observed mesh).

Orientation: faces are counter-clockwise seen from outside (right-hand normal pointing out), so the
winding number is +1 inside a closed surface; reversed faces give -1.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np

# Query x face pairs per block of the exact winding number (its (q, F, 3, 3) float64 offsets: 38 MB).
_EXACT_CHUNK = 1 << 19


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Area-uniform samples on a triangle mesh.

    points: (N, 3) float32 sample positions, in the mesh's coordinates.
    face_index: (N,) int64 face of each sample.
    barycentric: (N, 3) float32 weights of the face's vertices (non-negative, rows sum to 1), so
    ``points[n] == barycentric[n] @ vertices[faces[face_index[n]]]``.
    """

    points: np.ndarray
    face_index: np.ndarray
    barycentric: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _points(name: str, value, columns: int = 3) -> np.ndarray:
    """``value`` as a C-contiguous (N, columns) float64 array of finite values, else ValueError."""
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != columns:
        raise ValueError(f"{name}: expected shape (N, {columns}), got {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise ValueError(f"{name}: expected real numbers, got dtype {array.dtype}")
    array = np.ascontiguousarray(array, dtype=np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: contains non-finite values")
    return array


def _faces(value, num_vertices: int, name: str = "faces") -> np.ndarray:
    """``value`` as C-contiguous (F, 3) int64 indices into ``num_vertices`` vertices, else ValueError."""
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (F, 3), got {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{name}: expected integer indices, got dtype {array.dtype}")
    array = np.ascontiguousarray(array, dtype=np.int64)
    if array.size and (array.min() < 0 or array.max() >= num_vertices):
        raise ValueError(f"{name}: indices must lie in [0, {num_vertices}), got [{array.min()}, {array.max()}]")
    return array


def _count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: expected a non-negative integer, got {value!r}")
    return int(value)


def _generator(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _exact_winding_number(points: np.ndarray, tris: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(Q,) float64 sum of the triangles' signed solid angles over 4 pi (Van Oosterom-Strackee)."""
    corners = points[tris]  # (F, 3, 3)
    out = np.empty(len(query))
    chunk = max(1, _EXACT_CHUNK // len(tris))
    for start in range(0, len(query), chunk):
        r = corners[None, :, :, :] - query[start:start + chunk, None, None, :]  # (q, F, 3, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        numerator = np.einsum("qfd,qfd->qf", a, np.cross(b, c))
        denominator = (la * lb * lc + np.einsum("qfd,qfd->qf", a, b) * lc
                       + np.einsum("qfd,qfd->qf", a, c) * lb + np.einsum("qfd,qfd->qf", b, c) * la)
        out[start:start + chunk] = np.arctan2(numerator, denominator).sum(axis=1) / (2 * np.pi)
    return out


def winding_number(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray,
                   exact: bool = False) -> np.ndarray:
    """(Q,) float32 generalized winding number of the triangle mesh at (Q, 3) ``queries``.

    vertices: (V, 3) float; faces: (F, 3) integer, counter-clockwise seen from outside (inside is
    positive: +1 in a closed outward-oriented surface, -1 with reversed faces, the solid-angle
    fraction for an open surface). Open, non-manifold and self-intersecting meshes are fine.
    The default is libigl's fast winding number (``igl.fast_winding_number`` on float64 / int64
    arrays; Barnes-Hut tree, beta = 2: within ~3e-3 of the exact value on a garment, 1.4e-3 on an
    icosphere). ``exact=True`` sums every triangle's solid angle in numpy (O(Q F), for tests and small
    meshes). libigl's exact batched ``igl.winding_number`` is not used: in libigl 2.6.3 it returns
    varying values (0.27, 0.5, 0.73, 0.98 for the same call) at a point on the plane of an open
    mesh's rim, e.g. the centre of a hemisphere.
    """
    points = _points("vertices", vertices)
    tris = _faces(faces, len(points))
    query = _points("queries", queries)
    if len(query) == 0 or len(tris) == 0:
        return np.zeros(len(query), dtype=np.float32)
    if exact:
        return _exact_winding_number(points, tris, query).astype(np.float32)
    return np.asarray(igl.fast_winding_number(points, tris, query), dtype=np.float32)


def outward_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) ``faces`` reversed when their signed volume is negative, so that the winding number is
    +1 inside (garments collected before make_garment oriented its faces outwards face inwards)."""
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)]
    signed_volume = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6
    return np.asarray(faces)[:, ::-1].copy() if signed_volume < 0 else np.asarray(faces)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                   count: int) -> SurfaceSamples:
    """``count`` area-uniform samples on the (V, 3) / (F, 3) triangle mesh (faces drawn by area,
    uniform barycentric coordinates by the square-root trick)."""
    points = _points("vertices", vertices)
    tris = _faces(faces, len(points))
    count = _count("count", count)
    rng = _generator(rng)
    corners = points[tris]  # (F, 3, 3)
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    total = areas.sum()
    if count and not total > 0:
        raise ValueError("faces: the mesh has zero area, nothing to sample")
    if count == 0:
        return SurfaceSamples(points=np.zeros((0, 3), np.float32), face_index=np.zeros(0, np.int64),
                              barycentric=np.zeros((0, 3), np.float32))
    face_index = rng.choice(len(tris), size=count, p=areas / total).astype(np.int64)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    barycentric = np.column_stack([1.0 - s, s * (1.0 - r2), s * r2])
    samples = np.einsum("nk,nkd->nd", barycentric, corners[face_index])
    return SurfaceSamples(points=samples.astype(np.float32), face_index=face_index,
                          barycentric=barycentric.astype(np.float32))


def sample_queries(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                   uniform_count: int, surface_count: int, sigma: float) -> np.ndarray:
    """(uniform_count + surface_count, 3) float32 WNF query points in [0, 1]^3.

    The first ``uniform_count`` are uniform in the unit box, the rest area-uniform samples of the
    canonical mesh (vertices (V, 3) in canonical coordinates, faces (F, 3)) perturbed by N(0, sigma^2)
    per axis (sigma in canonical units), clipped to the box, as GarmentNets samples both.
    """
    uniform_count = _count("uniform_count", uniform_count)
    surface_count = _count("surface_count", surface_count)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma: expected a finite value >= 0, got {sigma!r}")
    rng = _generator(rng)
    uniform = rng.random((uniform_count, 3))
    near = sample_surface(vertices, faces, rng, surface_count).points.astype(np.float64)
    near = near + rng.normal(0.0, float(sigma), size=near.shape)
    return np.clip(np.vstack([uniform, near]), 0.0, 1.0).astype(np.float32)


def flow_targets(observed_vertices: np.ndarray, faces: np.ndarray, samples: SurfaceSamples) -> np.ndarray:
    """(N, 3) float32 observation-space positions of canonical surface ``samples``.

    observed_vertices: (V, 3) float, the observed (e.g. simulated) positions of the canonical mesh's
    vertices in the same order; faces: (F, 3) the canonical mesh's faces the samples were drawn on.
    Each sample's position is the barycentric interpolation of its face's observed vertices.
    """
    observed = _points("observed_vertices", observed_vertices)
    tris = _faces(faces, len(observed))
    if not isinstance(samples, SurfaceSamples):
        raise ValueError(f"samples: expected SurfaceSamples, got {type(samples).__name__}")
    face_index = np.asarray(samples.face_index)
    if face_index.ndim != 1 or (face_index.size and not np.issubdtype(face_index.dtype, np.integer)):
        raise ValueError(f"samples.face_index: expected (N,) integers, got {face_index.shape} {face_index.dtype}")
    barycentric = _points("samples.barycentric", samples.barycentric)
    if len(barycentric) != len(face_index):
        raise ValueError(f"samples: {len(face_index)} face indices but {len(barycentric)} barycentric rows")
    if face_index.size and (face_index.min() < 0 or face_index.max() >= len(tris)):
        raise ValueError(f"samples.face_index: indices must lie in [0, {len(tris)}) faces")
    targets = np.einsum("nk,nkd->nd", barycentric, observed[tris[face_index]])
    return targets.astype(np.float32)
