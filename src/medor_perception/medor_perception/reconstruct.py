"""The perception pipeline's pure core, behind perception_node: one depth frame -> the planning mesh.

``Reconstructor(checkpoint)(frame, camera)`` runs MEDOR's perception (paper B.1, Algorithm 1):

1. the network input from the frame (``preprocess``: the cloth segmented by its height above the
   table, cropped, resampled);
2. the network: per-pixel canonical coordinates and features, the canonical feature volume;
3. the winding-number field on a 128^3 grid of the unit box, coarse to fine, marching cubes and the
   GarmentNets face filter (``extract``): the FULL mesh in canonical space, occluded parts included;
4. the flow queried at its vertices: the mesh in the observation space (world), with canonical
   coordinates and rest (canonical, metres) positions;
5. test-time fine-tuning (``finetune``) against the observed point cloud, on the mesh clustered at
   ``finetune_voxel_m``;
6. the planning mesh: vertex clustering of the rest pose at 0.025 m (paper B.2; the simulator's
   planning mesh is made the same way), with per-vertex visibility from the camera.

It returns both planning meshes, before (``source: perception_raw``) and after fine-tuning
(``source: perception``), and the seconds of each stage.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from medor_core.camera import PinholeCamera
from medor_core.raycast import visible_vertices
from medor_core.types import ClothMesh, DepthFrame
from medor_perception.extract import DEFAULT_RELATIVE_THRESHOLD, evaluate_grid, extract_mesh
from medor_perception.finetune import FinetuneConfig, finetune
from medor_perception.model import expected_coordinates, load_checkpoint
from medor_perception.preprocess import DEFAULT_MIN_HEIGHT_M, NetworkInput, PerceptionInputError, make_network_input

#: Vertex clustering voxel of the planning mesh, metres (paper B.2).
PLANNING_VOXEL_M = 0.025


@dataclass(frozen=True)
class ReconstructionConfig:
    grid_resolution: int = 128  # paper
    coarse_resolution: int = 32
    iso: float = 0.5
    relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD  # the face filter, relative to the field's sharpness
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    finetune_voxel_m: float = 0.01  # the mesh fine-tuned (reference code: 0.005 m)
    max_observed_points: int = 4000  # the point cloud fine-tuning fits, subsampled
    min_height_m: float = DEFAULT_MIN_HEIGHT_M
    # a planning vertex is visible when nothing of the mesh hides it AND the camera saw cloth within
    # this distance of it along its ray (the picks are chosen among visible vertices: a vertex of the
    # reconstruction over bare table, where the camera saw no cloth, is no place to grasp)
    visible_tolerance_m: float = 0.015
    ransac: bool = False
    seed: int = 0


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """mesh: the fine-tuned planning mesh; mesh_raw: the same before fine-tuning; full and full_raw:
    the extracted mesh (observation space) before clustering, with and without fine-tuning; seconds:
    per stage; coordinates: (S, S, 3) the predicted canonical coordinate of each crop pixel."""

    mesh: ClothMesh
    mesh_raw: ClothMesh
    full: ClothMesh
    full_raw: ClothMesh
    seconds: dict
    finetune_losses: dict
    network_input: NetworkInput
    coordinates: np.ndarray


def cluster_vertices(rest: np.ndarray, faces: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a voxel grid anchored at the minimum corner (as open3d's
    ``simplify_vertex_clustering`` does, which returns no vertex -> cluster map: written here because
    the observation positions and canonical coordinates must follow the clusters).

    Returns cluster (V,) int64 of each vertex and the clustered faces (G, 3), degenerate and
    duplicate triangles removed."""
    cells = np.floor((rest - rest.min(axis=0)) / voxel).astype(np.int64)
    _, cluster = np.unique(cells, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    clustered = cluster[faces]
    keep = ((clustered[:, 0] != clustered[:, 1]) & (clustered[:, 1] != clustered[:, 2])
            & (clustered[:, 0] != clustered[:, 2]))
    clustered = clustered[keep]
    _, first = np.unique(np.sort(clustered, axis=1), axis=0, return_index=True)
    return cluster, clustered[np.sort(first)]


def cluster_mean(values: np.ndarray, cluster: np.ndarray) -> np.ndarray:
    """(C, D) mean of (V, D) ``values`` per cluster."""
    count = np.bincount(cluster).astype(np.float64)
    return np.stack([np.bincount(cluster, values[:, d]) / count for d in range(values.shape[1])], axis=1)


def observed(points: np.ndarray, camera: PinholeCamera, frame: DepthFrame, network_input: NetworkInput,
             tolerance: float) -> np.ndarray:
    """(V,) bool: the camera saw cloth at each point's pixel, at a depth within ``tolerance`` of the point's."""
    k = camera.intrinsics
    cloth = np.zeros((k.height, k.width), dtype=bool)
    cloth[network_input.point_pixels[:, 0], network_input.point_pixels[:, 1]] = True
    pixels, depth = camera.project(points)
    with np.errstate(invalid="ignore"):
        col, row = np.rint(pixels[:, 0]), np.rint(pixels[:, 1])
        inside = (depth > 0) & (col >= 0) & (col < k.width) & (row >= 0) & (row < k.height)
    seen = np.zeros(len(points), dtype=bool)
    r, c = row[inside].astype(int), col[inside].astype(int)
    seen[inside] = cloth[r, c] & (np.abs(frame.depth[r, c] - depth[inside]) <= tolerance)
    return seen


class Reconstructor:
    """The model of one category (a ``medor-train-perception`` model.pt) and the pipeline around it."""

    def __init__(self, checkpoint: str, config: ReconstructionConfig = ReconstructionConfig(), device: str = "cpu"):
        self.model, extra = load_checkpoint(checkpoint, device)
        self.model.eval()
        try:
            normalisers = json.loads(extra["normalisers"])
            self.category = normalisers["category"]
            self.box_low = np.asarray(normalisers["box_low"], np.float64)
            self.box_size = np.asarray(normalisers["box_size"], np.float64)
            self.symmetric = bool(normalisers.get("canonical_symmetry", False))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{checkpoint}: field 'normalisers' is missing or invalid ({error}): not a model.pt of "
                             "medor-train-perception") from None
        self.config = config
        self.device = torch.device(device)
        self.input_size = self.model.config.input_size

    @torch.no_grad()
    def network(self, frame: DepthFrame, camera: PinholeCamera):
        """Network input, per-pixel canonical coordinates (S, S, 3) and the canonical feature volume."""
        network_input = make_network_input(frame, camera, self.input_size, min_height=self.config.min_height_m,
                                           ransac=self.config.ransac)
        image = torch.from_numpy(network_input.image)[None].to(self.device)
        observed = torch.from_numpy(np.ascontiguousarray(network_input.observed.transpose(2, 0, 1)))[None]
        mask = torch.from_numpy(network_input.mask)[None]
        coordinates = expected_coordinates(self.model.canonicalize(image).logits)
        volume = self.model.encode(image, observed.to(self.device), mask.to(self.device), canonical=coordinates)
        return network_input, coordinates[0].permute(1, 2, 0).cpu().numpy(), volume

    def __call__(self, frame: DepthFrame, camera: PinholeCamera, stamp_ns: int | None = None) -> Reconstruction:
        """Raises PerceptionInputError for a frame without a reconstructable cloth."""
        config = self.config
        seconds = {}
        begin = time.perf_counter()
        network_input, coordinates, volume = self.network(frame, camera)
        seconds["network"] = time.perf_counter() - begin

        begin = time.perf_counter()

        def field(points: np.ndarray) -> np.ndarray:
            queries = torch.from_numpy(points.astype(np.float32))[None].to(self.device)
            with torch.no_grad():
                return self.model.winding_number(volume, queries)[0].cpu().numpy()

        grid = evaluate_grid(field, resolution=config.grid_resolution, coarse=config.coarse_resolution)
        try:
            extracted = extract_mesh(grid.values, iso=config.iso, relative_threshold=config.relative_threshold)
        except ValueError as error:
            raise PerceptionInputError(f"no mesh: {error}") from None
        with torch.no_grad():
            queries = torch.from_numpy(extracted.vertices.astype(np.float32))[None].to(self.device)
            flow = self.model.flow(volume, queries)[0].cpu().numpy().astype(np.float64)
        canonical = extracted.vertices.astype(np.float64)
        positions = network_input.center + network_input.half_extent * flow
        rest = self.box_low + canonical * self.box_size
        seconds["extraction"] = time.perf_counter() - begin

        stamp = frame.stamp_ns if stamp_ns is None else stamp_ns
        raw = self.planning_mesh(positions, rest, canonical, extracted.faces, camera, "perception_raw", stamp, frame,
                                 network_input)

        begin = time.perf_counter()
        cluster, faces = cluster_vertices(rest, extracted.faces, config.finetune_voxel_m)
        fine_positions = cluster_mean(positions, cluster)
        fine_canonical = cluster_mean(canonical, cluster)
        observed_points, observed_canonical = self.observed_cloud(network_input, coordinates)
        result = finetune(fine_positions.astype(np.float32), faces, fine_canonical.astype(np.float32),
                          observed_points, observed_canonical,
                          lambda vertices: visible_vertices(camera, vertices, faces), config.finetune)
        moved = positions + (np.asarray(result.vertices, np.float64) - fine_positions)[cluster]
        seconds["finetune"] = time.perf_counter() - begin
        tuned = self.planning_mesh(moved, rest, canonical, extracted.faces, camera, "perception", stamp, frame,
                                   network_input)
        full_raw = ClothMesh(positions=positions, faces=extracted.faces, canonical_coords=np.clip(canonical, 0, 1),
                             rest_positions=rest, category=self.category, source="perception_raw", stamp_ns=stamp)
        full = replace(full_raw, positions=moved, source="perception")
        return Reconstruction(mesh=tuned, mesh_raw=raw, full=full, full_raw=full_raw, seconds=seconds,
                              finetune_losses={k: np.asarray(v).tolist() for k, v in result.losses.items()},
                              network_input=network_input, coordinates=coordinates)

    def observed_cloud(self, network_input, coordinates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The observed points of the crop's cloth pixels (world, (P, 3)) and their predicted canonical
        coordinates (P, 3), subsampled to ``max_observed_points``."""
        mask = network_input.mask
        points = network_input.center + network_input.half_extent * network_input.observed[mask].astype(np.float64)
        canonical = coordinates[mask].astype(np.float64)
        if len(points) > self.config.max_observed_points:
            keep = np.random.default_rng(self.config.seed).choice(len(points), self.config.max_observed_points,
                                                                 replace=False)
            points, canonical = points[keep], canonical[keep]
        return points.astype(np.float32), canonical.astype(np.float32)

    def planning_mesh(self, positions: np.ndarray, rest: np.ndarray, canonical: np.ndarray, faces: np.ndarray,
                      camera: PinholeCamera, source: str, stamp_ns: int, frame: DepthFrame,
                      network_input: NetworkInput) -> ClothMesh:
        cluster, planning_faces = cluster_vertices(rest, faces, PLANNING_VOXEL_M)
        planning_positions = cluster_mean(positions, cluster)
        visibility = visible_vertices(camera, planning_positions, planning_faces) & observed(
            planning_positions, camera, frame, network_input, self.config.visible_tolerance_m)
        return ClothMesh(positions=planning_positions, faces=planning_faces,
                         canonical_coords=np.clip(cluster_mean(canonical, cluster), 0.0, 1.0),
                         rest_positions=cluster_mean(rest, cluster), visibility=visibility, category=self.category,
                         source=source, stamp_ns=stamp_ns)
