"""From a WNF to a mesh: coarse-to-fine grid evaluation, marching cubes, face filtering.

Grid convention (canonical coordinates, the unit box [0, 1]^3): cell i of R along an axis covers
[i / R, (i + 1) / R) and its value is the field at the centre (i + 0.5) / R; ``values[i, j, k]``
is the field at (x_i, y_j, z_k). The garment is the WNF's 0.5 iso-surface (marching cubes, Lewiner);
faces of it that lie across an opening, where the WNF changes smoothly instead of jumping, are
dropped by thresholding the Gaussian gradient magnitude of the grid (GarmentNets).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage
from skimage.measure import marching_cubes

#: Iso level of the garment surface in the WNF.
ISO_LEVEL = 0.5
#: Gaussian sigma of the gradient magnitude, voxels (GarmentNets).
GRADIENT_SIGMA_VOXELS = 0.5
#: Faces whose centroid has a Gaussian gradient magnitude (sigma 0.5 voxel, in WNF units per
#: *voxel*, as scipy's gaussian_gradient_magnitude gives it) below this are dropped as lying across
#: an opening. Same quantity and units as GarmentNets' ``gradient_threshold`` (0.25 there, sampled at
#: the nearest voxel of each vertex, a face kept if all three pass) and MEDOR's (0.1; 0.05 for
#: skirts). Measured on ground-truth WNFs at 128^3 (fast winding number of the canonical meshes of
#: the generated Trousers, Shirt, Dress, Skirt, Jumpsuit, seeds 0 and 1, default resolution): faces
#: on a wall (centroid within 1 voxel of the garment) have 0.11..0.59, 1st percentile 0.23..0.33,
#: median ~0.46; faces across an opening (centroid 3+ voxels from it) 0.007..0.091, 99th percentile
#: 0.045..0.075. 0.1 (MEDOR's value, the geometric mean of the two extremes) splits all ten with
#: nothing misclassified, and leaves a lip only within ~1.5 voxels of an opening's rim, where the
#: WNF's gradient grows as 1 / (2 pi distance). The unit is per voxel: a wall's jump is the same at
#: any resolution, an opening's gradient per voxel scales as 1 / R: at 64^3 (Shirt, Trousers, Skirt
#: seed 0) opening faces reach 0.15..0.17 and walls start at 0.19, so 0.1 keeps parts of the
#: openings there. A learned WNF is smoother than the ground truth: lower the threshold (MEDOR: 0.05
#: for skirts) when walls come out with holes.
DEFAULT_GRADIENT_THRESHOLD = 0.1
#: The same filter relative to the field's own sharpness: faces below this fraction of the median
#: face gradient are dropped. On the ground truth (median ~0.46) 0.22 is the absolute 0.1; a learned
#: WNF is smoother everywhere (walls too), and an absolute threshold tuned on the ground truth can drop
#: every wall of it (seen with a briefly trained model), while the ratio of walls to openings stays.
DEFAULT_RELATIVE_THRESHOLD = 0.22
#: Grid sizes of the coarse-to-fine evaluation (GarmentNets extracts at 128^3).
DEFAULT_RESOLUTION = 128
DEFAULT_COARSE = 32
#: A coarse cell is refined when the coarse values of its 3x3x3 neighbourhood, widened by this
#: band, contain the iso level (an iso-crossing near it, or values near the level).
DEFAULT_BAND = 0.1
#: Points per call of the field (a network's batch).
DEFAULT_BATCH = 65536


@dataclass(frozen=True, eq=False)
class GridField:
    """A field sampled on the cell centres of an R^3 grid over [0, 1]^3.

    values: (R, R, R) float32; evaluated: how many points the field was evaluated at (the rest of
    the grid is trilinear interpolation of the coarse grid).
    """

    values: np.ndarray
    evaluated: int

    @property
    def resolution(self) -> int:
        return int(self.values.shape[0])


@dataclass(frozen=True, eq=False)
class ExtractedMesh:
    """A triangle mesh in canonical coordinates.

    vertices: (M, 3) float32 in [0, 1]^3; faces: (K, 3) int64, counter-clockwise seen from outside
    (normals point towards lower WNF). Every vertex is referenced by a face.
    """

    vertices: np.ndarray
    faces: np.ndarray


def cell_centres(resolution: int) -> np.ndarray:
    """(R,) float64 cell centres (i + 0.5) / R of a grid of ``resolution`` cells over [0, 1]."""
    return (np.arange(resolution) + 0.5) / resolution


def _interpolation_matrix(fine: int, coarse: int) -> np.ndarray:
    """(fine, coarse) float64 linear-interpolation weights from coarse to fine cell centres
    (clamped to the outermost coarse centres)."""
    position = np.clip(cell_centres(fine) * coarse - 0.5, 0.0, coarse - 1.0)  # coarse index space
    low = np.minimum(np.floor(position).astype(int), coarse - 2) if coarse > 1 else np.zeros(fine, int)
    weight = position - low
    matrix = np.zeros((fine, coarse))
    rows = np.arange(fine)
    matrix[rows, low] += 1.0 - weight
    if coarse > 1:
        matrix[rows, low + 1] += weight
    return matrix


def _evaluate(field: Callable[[np.ndarray], np.ndarray], points: np.ndarray, batch: int) -> np.ndarray:
    """(Q,) float32 ``field`` at (Q, 3) float32 ``points``, ``batch`` points per call."""
    out = np.empty(len(points), dtype=np.float32)
    for start in range(0, len(points), batch):
        chunk = points[start:start + batch]
        values = np.asarray(field(chunk), dtype=np.float32)
        if values.size != len(chunk):
            raise ValueError(f"field: returned {values.shape} values for {len(chunk)} points, expected ({len(chunk)},)")
        values = values.reshape(-1)
        if not np.isfinite(values).all():
            raise ValueError("field: returned non-finite values")
        out[start:start + len(chunk)] = values
    return out


def _grid_points(resolution: int) -> np.ndarray:
    c = cell_centres(resolution).astype(np.float32)
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1).reshape(-1, 3)


def evaluate_grid(field: Callable[[np.ndarray], np.ndarray], resolution: int = DEFAULT_RESOLUTION,
                  coarse: int = DEFAULT_COARSE, band: float = DEFAULT_BAND, iso: float = ISO_LEVEL,
                  batch: int = DEFAULT_BATCH) -> GridField:
    """``field`` on the centres of a ``resolution``^3 grid over [0, 1]^3, coarse to fine.

    field: takes (Q, 3) float32 points in [0, 1]^3, returns (Q,) values (called with at most
    ``batch`` points at a time). It is evaluated on the ``coarse``^3 cell centres first; a coarse
    cell is refined (its fine cells evaluated exactly) when the coarse values of its 3x3x3
    neighbourhood span ``iso`` once widened by ``band``: an iso-crossing next to it, or values within
    ``band`` of the level. The other fine cells are trilinear interpolation of the coarse grid, hence
    at least ``band`` away from ``iso`` on the same side as their neighbourhood. ``resolution`` must
    be a multiple of ``coarse``; ``coarse == resolution`` evaluates every cell.
    Features thinner than a coarse cell with no coarse value within ``band`` of ``iso`` are missed.
    """
    for name, value in (("resolution", resolution), ("coarse", coarse), ("batch", batch)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    if coarse < 2 or resolution % coarse:
        raise ValueError(f"coarse: expected >= 2 and dividing resolution {resolution}, got {coarse}")
    if not (np.isfinite(band) and band >= 0):
        raise ValueError(f"band: expected a finite value >= 0, got {band!r}")
    if not np.isfinite(iso):
        raise ValueError(f"iso: expected a finite value, got {iso!r}")
    if coarse == resolution:
        values = _evaluate(field, _grid_points(resolution), batch).reshape((resolution,) * 3)
        return GridField(values=values, evaluated=resolution ** 3)

    coarse_values = _evaluate(field, _grid_points(coarse), batch).reshape((coarse,) * 3).astype(np.float64)
    # trilinear interpolation, separably along each axis
    weights = _interpolation_matrix(resolution, coarse)
    values = np.einsum("ia,abc->ibc", weights, coarse_values)
    values = np.einsum("jb,ibc->ijc", weights, values)
    values = np.einsum("kc,ijc->ijk", weights, values).astype(np.float32)

    low = ndimage.minimum_filter(coarse_values, size=3, mode="nearest")
    high = ndimage.maximum_filter(coarse_values, size=3, mode="nearest")
    active = np.argwhere((low <= iso + band) & (high >= iso - band))  # (n, 3) coarse cells
    step = resolution // coarse
    offsets = np.stack(np.meshgrid(*(np.arange(step),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    fine = (active[:, None, :] * step + offsets[None, :, :]).reshape(-1, 3)  # (n step^3, 3)
    if len(fine):
        refined = _evaluate(field, ((fine + 0.5) / resolution).astype(np.float32), batch)
        values[fine[:, 0], fine[:, 1], fine[:, 2]] = refined
    return GridField(values=values, evaluated=coarse ** 3 + len(fine))


def face_gradient_magnitude(grid: np.ndarray, voxel_vertices: np.ndarray, faces: np.ndarray,
                            sigma: float = GRADIENT_SIGMA_VOXELS) -> np.ndarray:
    """(K,) float64 Gaussian gradient magnitude of ``grid`` (per voxel, ``sigma`` in voxels) at the
    centroids of (K, 3) ``faces`` of (M, 3) ``voxel_vertices`` (voxel index coordinates), trilinear."""
    magnitude = ndimage.gaussian_gradient_magnitude(np.asarray(grid, dtype=np.float64), sigma=sigma, mode="nearest")
    centroids = np.asarray(voxel_vertices, dtype=np.float64)[faces].mean(axis=1)
    return ndimage.map_coordinates(magnitude, centroids.T, order=1, mode="nearest")


def extract_mesh(grid: np.ndarray, iso: float = ISO_LEVEL, sigma: float = GRADIENT_SIGMA_VOXELS,
                 gradient_threshold: float = DEFAULT_GRADIENT_THRESHOLD,
                 relative_threshold: float | None = None) -> ExtractedMesh:
    """The ``iso`` surface of an (R, R, R) WNF ``grid`` (cell-centre convention), openings removed.

    Marching cubes (Lewiner) at ``iso``, oriented outward (towards lower values); vertices mapped
    from voxel index v to canonical (v + 0.5) / R; faces whose centroid's Gaussian gradient magnitude
    (``sigma`` voxels, WNF units per voxel, see ``DEFAULT_GRADIENT_THRESHOLD``) is below
    ``gradient_threshold`` are dropped (0 keeps every face), then unreferenced vertices. With
    ``relative_threshold`` the threshold is that fraction of the median face gradient instead.
    Raises ValueError when the grid never crosses ``iso`` or no face survives the filter.
    """
    volume = np.asarray(grid)
    if volume.ndim != 3 or min(volume.shape) < 2:
        raise ValueError(f"grid: expected shape (R, R, R) with R >= 2, got {volume.shape}")
    if not np.issubdtype(volume.dtype, np.number) or np.issubdtype(volume.dtype, np.complexfloating):
        raise ValueError(f"grid: expected real numbers, got dtype {volume.dtype}")
    volume = np.ascontiguousarray(volume, dtype=np.float32)
    if not np.isfinite(volume).all():
        raise ValueError("grid: contains non-finite values")
    for name, value in (("iso", iso), ("sigma", sigma), ("gradient_threshold", gradient_threshold)):
        if not np.isfinite(value):
            raise ValueError(f"{name}: expected a finite value, got {value!r}")
    if sigma <= 0 or gradient_threshold < 0:
        raise ValueError(f"sigma must be > 0 and gradient_threshold >= 0, got {sigma}, {gradient_threshold}")
    if not volume.min() < iso < volume.max():
        raise ValueError(f"no surface: the predicted WNF never crosses {iso} "
                         f"(range [{volume.min():.3g}, {volume.max():.3g}])")
    voxel_vertices, faces, _, _ = marching_cubes(volume, level=iso, method="lewiner", gradient_direction="ascent")
    faces = faces.astype(np.int64)
    if relative_threshold is not None and len(faces):
        gradient = face_gradient_magnitude(volume, voxel_vertices, faces, sigma)
        gradient_threshold = float(relative_threshold * np.median(gradient))
        faces = faces[gradient >= gradient_threshold]
    elif gradient_threshold > 0:
        keep = face_gradient_magnitude(volume, voxel_vertices, faces, sigma) >= gradient_threshold
        faces = faces[keep]
    if len(faces) == 0:
        raise ValueError(f"no surface: every face of the {iso} iso-surface has a gradient magnitude below "
                         f"{gradient_threshold} (all across openings)")
    used = np.unique(faces)
    remap = np.zeros(len(voxel_vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    vertices = (voxel_vertices[used].astype(np.float64) + 0.5) / np.array(volume.shape, dtype=np.float64)
    return ExtractedMesh(vertices=vertices.astype(np.float32), faces=remap[faces])
