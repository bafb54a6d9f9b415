"""Training frames of the reconstruction: augmented views of recorded cloth states, with their targets.

A recorded state (one frame of a ``medor_core.dataset.Trajectory``) holds the garment's sim-mesh
positions in the world; the trajectory holds the garment instance's canonical mesh
(``canonical_coords`` in the category's unit box, ``faces``) and its correspondence to the sim mesh
(vertex i is vertex i). One training frame (paper Table 2 augmentation):

1. the state rotated about the vertical axis through its centroid by an angle drawn in
   [-180, 180] degrees, then re-rendered with the project's camera (``medor_core.raycast.render``:
   exact, about 30 ms for 200 x 200), giving depth, cloth mask and the canonical-coordinate image;
2. the network input (``preprocess.make_network_input``) with the cloth segmented from the clean
   depth, then Gaussian depth noise (5 mm std, paper) on the cloth pixels' heights and observation
   xyz: the simulator's depth has no noise, and segmenting a 5 mm-noisy table from a 4 mm-thick
   cloth would make the mask the noise's, not the cloth's (a real camera at 0.65 m has ~1-2 mm);
3. targets: the winding-number field of the canonical mesh at queries in the unit box (half
   uniform, half near the surface; a pool computed once per garment and subsampled per frame) and
   the flow of canonical surface samples to their observation-space positions (barycentric in the
   same face of the rotated state), normalised by the crop like the network's ``observed`` input.

Randomness comes from ``(seed, epoch, index)`` alone (``set_epoch``), so a resumed training run
sees the same frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from medor_core.camera import PinholeCamera
from medor_core.dataset import Trajectory
from medor_core.raycast import render
from medor_core.types import DepthFrame
from medor_perception.ground_truth import (
    flow_targets,
    outward_faces,
    sample_queries,
    sample_surface,
    winding_number,
)
from medor_perception.preprocess import HEIGHT_SCALE_M, PerceptionInputError, make_network_input


@dataclass(frozen=True)
class FrameConfig:
    """How training frames are made (defaults: the paper's augmentation)."""

    input_size: int = 64
    depth_noise_std: float = 0.005  # m (paper)
    rotate: bool = True  # about the vertical axis, [-180, 180] degrees (paper)
    wnf_queries: int = 4096  # per frame: half uniform, half near the surface
    wnf_pool: int = 32768  # per garment, computed once
    surface_sigma: float = 0.02  # near-surface query offset std, canonical units
    flow_queries: int = 2048
    image_size: int = 200  # the camera the states are rendered with (medor_core.workspace)


@dataclass
class _GarmentTargets:
    """WNF query pool of one garment's canonical mesh: uniform and near-surface halves."""

    uniform: np.ndarray  # (U, 3)
    uniform_wnf: np.ndarray  # (U,)
    near: np.ndarray  # (N, 3)
    near_wnf: np.ndarray  # (N,)


def garment_box(trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(low, size) (3,) metres of the category's canonical box, from canonical = (rest - low) / size,
    solved per axis on the garment's own vertices (least squares; exact up to float32)."""
    rest = trajectory.rest_positions.astype(np.float64)
    canonical = trajectory.canonical_coords.astype(np.float64)
    low, size = np.zeros(3), np.ones(3)
    for axis in range(3):
        inside = (canonical[:, axis] > 1e-4) & (canonical[:, axis] < 1 - 1e-4)  # not clipped
        a = np.column_stack([np.ones(inside.sum()), canonical[inside, axis]])
        (low[axis], size[axis]), *_ = np.linalg.lstsq(a, rest[inside, axis], rcond=None)
    return low, size


def rotate_about_centroid(positions: np.ndarray, angle: float) -> np.ndarray:
    """(V, 3) positions rotated by ``angle`` radians about the vertical axis through their xy centroid."""
    p = np.asarray(positions, np.float64)
    centre = p[:, :2].mean(axis=0)
    c, s = math.cos(angle), math.sin(angle)
    xy = (p[:, :2] - centre) @ np.array([[c, s], [-s, c]]) + centre
    return np.column_stack([xy, p[:, 2]])


class PerceptionFrames(torch.utils.data.Dataset):
    """Frames of every recorded state of ``trajectories``; item i is a dict of tensors:

    image (2, S, S), mask (S, S) bool, observed (3, S, S), canonical (3, S, S) target (0 off cloth),
    wnf_queries (Q, 3) and wnf (Q,), flow_queries (Qf, 3) and flow (Qf, 3) (normalised like
    ``observed``), center (3,) and half_extent () of the crop.
    """

    def __init__(self, trajectories: list[Trajectory], config: FrameConfig = FrameConfig(), seed: int = 0):
        if not trajectories:
            raise ValueError("no trajectories to make frames of")
        self.trajectories = trajectories
        self.config = config
        self.seed = seed
        self.epoch = 0
        self.index = [(t, f) for t, trajectory in enumerate(trajectories) for f in range(len(trajectory.depth))]
        self.camera = PinholeCamera.top_down(config.image_size, config.image_size)
        self._targets: dict[int, _GarmentTargets] = {}

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def garment_targets(self, t: int) -> _GarmentTargets:
        if t not in self._targets:
            trajectory = self.trajectories[t]
            rng = np.random.default_rng([self.seed, 7, t])
            half = self.config.wnf_pool // 2
            faces = outward_faces(trajectory.canonical_coords, trajectory.faces)
            queries = sample_queries(trajectory.canonical_coords, faces, rng, uniform_count=half,
                                     surface_count=half, sigma=self.config.surface_sigma)
            values = winding_number(trajectory.canonical_coords, faces, queries)
            self._targets[t] = _GarmentTargets(queries[:half], values[:half], queries[half:], values[half:])
        return self._targets[t]

    def __getitem__(self, item: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, item])
        for offset in range(len(self.index)):  # a state the camera cannot see gives way to the next one
            t, f = self.index[(item + offset) % len(self.index)]
            trajectory = self.trajectories[t]
            angle = rng.uniform(-math.pi, math.pi) if self.config.rotate else 0.0
            positions = rotate_about_centroid(trajectory.sim_positions[f], angle)
            rendered = render(self.camera, positions, trajectory.faces, trajectory.canonical_coords)
            try:
                network_input = make_network_input(_frame(rendered.depth, self.camera), self.camera,
                                                   self.config.input_size, canonical_image=rendered.canonical)
            except PerceptionInputError:
                continue
            return self.sample(t, positions, network_input, rng)
        raise PerceptionInputError("no state of these trajectories gives a frame with cloth in view")

    def sample(self, t: int, positions: np.ndarray, network_input, rng: np.random.Generator) -> dict:
        """The tensors of trajectory ``t``'s state at (rotated) ``positions`` seen as ``network_input``."""
        config = self.config
        trajectory = self.trajectories[t]
        image = network_input.image.copy()
        observed = network_input.observed.copy()
        mask = network_input.mask
        noise = rng.normal(0.0, config.depth_noise_std, mask.shape) * mask  # depth up = height down
        image[0] -= noise / HEIGHT_SCALE_M
        observed[..., 2] -= noise / network_input.half_extent
        targets = self.garment_targets(t)
        half = config.wnf_queries // 2
        u = rng.choice(len(targets.uniform), half, replace=False)
        n = rng.choice(len(targets.near), config.wnf_queries - half, replace=False)
        samples = sample_surface(trajectory.canonical_coords, trajectory.faces, rng, config.flow_queries)
        flow = (flow_targets(positions, trajectory.faces, samples) - network_input.center) / network_input.half_extent
        canonical = np.nan_to_num(network_input.canonical, nan=0.0)
        return {
            "image": torch.from_numpy(image.astype(np.float32)),
            "mask": torch.from_numpy(mask),
            "observed": torch.from_numpy(np.ascontiguousarray(observed.transpose(2, 0, 1), np.float32)),
            "canonical": torch.from_numpy(np.ascontiguousarray(canonical.transpose(2, 0, 1), np.float32)),
            "wnf_queries": torch.from_numpy(np.concatenate([targets.uniform[u], targets.near[n]]).astype(np.float32)),
            "wnf": torch.from_numpy(np.concatenate([targets.uniform_wnf[u], targets.near_wnf[n]]).astype(np.float32)),
            "flow_queries": torch.from_numpy(samples.points.astype(np.float32)),
            "flow": torch.from_numpy(flow.astype(np.float32)),
            "center": torch.from_numpy(network_input.center.astype(np.float32)),
            "half_extent": torch.tensor(float(network_input.half_extent), dtype=torch.float32),
        }


def _frame(depth: np.ndarray, camera: PinholeCamera) -> DepthFrame:
    return DepthFrame(depth=depth, intrinsics=camera.intrinsics)
