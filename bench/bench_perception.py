"""Benchmark: MEDOR's perception on held-out frames of garment seeds never trained on.

For each recorded state of a ``medor-collect`` evaluation set (``make perception-model`` collects
one with seed 1: garment seeds from 1 000 000, the training set's are below 1 000 000), its depth
frame as the simulator rendered it goes through ``medor_perception.reconstruct.Reconstructor``.
Printed and written to JSON:

- canonical-coordinate error on the cloth pixels (mean L2 in the unit box, against the frame's
  labelling nearer the prediction when the model was trained with ``canonical_symmetry``), beside
  predicting the evaluation set's mean coordinate on every pixel (scored the same way);
- chamfer distances in mm between the reconstructed observation-space mesh and the simulator's mesh
  (both surfaces densely sampled): ground truth -> reconstruction on all ground-truth vertices and
  split into the ones the camera sees and the occluded ones, and reconstruction -> ground truth;
  before and after test-time fine-tuning; beside two baselines on the same frames: the visible point
  cloud alone (VCD-style, voxel-downsampled at 0.01 m, no occluded part) and the category template
  (the laid-down canonical pose of an average instance, seed 0) rigidly fitted to the point cloud
  (open3d ICP from 8 yaw starts);
- the one-way chamfer from the observed points to the visible vertices, before and after fine-tuning
  (what fine-tuning minimises);
- seconds per stage (network, extraction, fine-tuning) and the process's peak memory.

Usage: ``.venv/bin/python bench/bench_perception.py --model src/medor_perception/models/perception_cpu_shirt.pt
--data data/perception-eval/shirt [--frames 40] [--threads 2] [--json runs/bench_perception_shirt.json]``
"""

from __future__ import annotations

import argparse
import json
import resource
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from medor_core.camera import PinholeCamera
from medor_core.canonical import lying_pose
from medor_core.dataset import read_dataset
from medor_core.raycast import visible_vertices
from medor_core.types import DepthFrame
from medor_perception.ground_truth import sample_surface
from medor_perception.preprocess import PerceptionInputError, make_network_input
from medor_perception.reconstruct import Reconstructor

SURFACE_SAMPLES = 20000


def surface(vertices: np.ndarray, faces: np.ndarray, rng) -> np.ndarray:
    return sample_surface(vertices, faces, rng, SURFACE_SAMPLES).points


def chamfer_mm(truth_vertices: np.ndarray, truth_faces: np.ndarray, visible: np.ndarray, estimate: np.ndarray,
               rng) -> dict:
    """Ground truth -> estimate at every ground-truth vertex (all, visible, occluded), estimate ->
    ground-truth surface; ``estimate`` (M, 3) points on the estimated surface."""
    to_estimate = cKDTree(estimate).query(truth_vertices)[0]
    to_truth = cKDTree(surface(truth_vertices, truth_faces, rng)).query(estimate)[0]
    return {"truth_to_estimate": 1000 * to_estimate.mean(), "visible": 1000 * to_estimate[visible].mean(),
            "occluded": 1000 * to_estimate[~visible].mean() if (~visible).any() else float("nan"),
            "estimate_to_truth": 1000 * to_truth.mean()}


def template_fit(template: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The (V, 3) template rigidly fitted (yaw starts about its centre + point-to-point ICP) to (P, 3) points."""
    import open3d as o3d

    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    best, best_error = None, np.inf
    centred = template - template.mean(axis=0)
    for yaw in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        c, s = np.cos(yaw), np.sin(yaw)
        start = np.eye(4)
        start[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        start[:3, 3] = points.mean(axis=0)
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centred))
        result = o3d.pipelines.registration.registration_icp(
            source, target, 0.05, start, o3d.pipelines.registration.TransformationEstimationPointToPoint())
        moved = centred @ result.transformation[:3, :3].T + result.transformation[:3, 3]
        error = cKDTree(moved).query(points)[0].mean()
        if error < best_error:
            best, best_error = moved, error
    return best


def nearer_labelling(predicted: np.ndarray, truth: np.ndarray, symmetric: bool) -> np.ndarray:
    """(P, 3) the frame's true coordinates in the labelling nearer the prediction (model.flip_canonical:
    face up and face down look alike), as the model was trained and validated."""
    if not symmetric:
        return truth
    turned = truth * [-1, -1, 1] + [1, 1, 0]
    same = np.linalg.norm(predicted - truth, axis=1).mean() <= np.linalg.norm(predicted - turned, axis=1).mean()
    return truth if same else turned


def observed_to_visible_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, camera) -> float:
    visible = visible_vertices(camera, vertices, faces)
    return 1000 * float(cKDTree(vertices[visible]).query(points)[0].mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--data", required=True, help="a medor-collect evaluation set (unseen garment seeds)")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from medor_sim_bridge.garments import make_garment  # the category template (bench only)

    reconstructor = Reconstructor(args.model)
    trajectories = [t for t in read_dataset(args.data) if t.category == reconstructor.category]
    if not trajectories:
        raise SystemExit(f"{args.data}: no {reconstructor.category} trajectories")
    states = [(t, f) for t in trajectories for f in range(len(t.depth))][: args.frames]
    camera = PinholeCamera.top_down(trajectories[0].depth.shape[2], trajectories[0].depth.shape[1])
    average = make_garment(reconstructor.category, 0)
    template, template_faces = lying_pose(average.rest_positions, height=0.004), average.faces
    rng = np.random.default_rng(0)
    rows, coordinate_errors, targets = [], [], []
    for t, f in tqdm(states, desc="frames"):
        frame = DepthFrame(t.depth[f], camera.intrinsics, stamp_ns=1)
        try:
            result = reconstructor(frame, camera)
        except PerceptionInputError as error:
            rows.append({"trajectory": t.index, "frame": f, "error": str(error)})
            continue
        target = make_network_input(frame, camera, reconstructor.input_size,
                                    canonical_image=t.canonical_image[f].astype(np.float32))
        mask = target.mask & np.isfinite(target.canonical).all(axis=-1)
        predicted = result.coordinates[mask]
        truth = nearer_labelling(predicted, target.canonical[mask], reconstructor.symmetric)
        targets.append(truth)
        coordinate_errors.append(np.linalg.norm(predicted - truth, axis=1))
        truth = t.sim_positions[f].astype(np.float64)
        visible = visible_vertices(camera, truth, t.faces)
        points = result.network_input.points.astype(np.float64)
        cloud = points[np.unique(np.floor(points / 0.01).astype(np.int64), axis=0, return_index=True)[1]]
        fitted = template_fit(template, points)
        row = {"trajectory": t.index, "frame": f, "seconds": result.seconds,
               "raw": chamfer_mm(truth, t.faces, visible, surface(result.full_raw.positions, result.full_raw.faces, rng),
                                 rng),
               "finetuned": chamfer_mm(truth, t.faces, visible, surface(result.full.positions, result.full.faces, rng),
                                       rng),
               "point_cloud": chamfer_mm(truth, t.faces, visible, cloud, rng),
               "template": chamfer_mm(truth, t.faces, visible, surface(fitted, template_faces, rng), rng),
               "observed_to_visible_raw": observed_to_visible_mm(points, result.full_raw.positions,
                                                                 result.full_raw.faces, camera),
               "observed_to_visible_finetuned": observed_to_visible_mm(points, result.full.positions,
                                                                       result.full.faces, camera),
               "occluded_fraction": float((~visible).mean())}
        rows.append(row)
    good = [r for r in rows if "error" not in r]
    mean_coordinate = np.concatenate(targets).mean(axis=0)
    mean_errors = np.concatenate([np.linalg.norm(nearer_labelling(np.broadcast_to(mean_coordinate, c.shape), c,
                                                                  reconstructor.symmetric) - mean_coordinate, axis=1)
                                  for c in targets])
    summary = {"model": args.model, "data": args.data, "frames": len(states), "reconstructed": len(good),
               "coordinate_error": float(np.concatenate(coordinate_errors).mean()),
               "mean_coordinate_error": float(mean_errors.mean()),
               "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "threads": args.threads}
    for method in ("raw", "finetuned", "point_cloud", "template"):
        summary[method] = {key: float(np.nanmean([r[method][key] for r in good])) for key in good[0][method]}
    for key in ("observed_to_visible_raw", "observed_to_visible_finetuned", "occluded_fraction"):
        summary[key] = float(np.mean([r[key] for r in good]))
    summary["seconds"] = {stage: float(np.mean([r["seconds"][stage] for r in good])) for stage in good[0]["seconds"]}
    print(f"{reconstructor.category}: {len(good)} of {len(states)} frames reconstructed; occluded ground-truth "
          f"vertices {100 * summary['occluded_fraction']:.0f}%")
    print(f"canonical-coordinate error {summary['coordinate_error']:.3f} (predicting the mean: "
          f"{summary['mean_coordinate_error']:.3f})")
    print("chamfer, mm            | truth->est | visible | occluded | est->truth")
    for method, label in (("raw", "MEDOR, no fine-tuning"), ("finetuned", "MEDOR"), ("point_cloud", "point cloud"),
                          ("template", "template fitted")):
        m = summary[method]
        print(f"{label:22s} | {m['truth_to_estimate']:10.1f} | {m['visible']:7.1f} | {m['occluded']:8.1f} | "
              f"{m['estimate_to_truth']:10.1f}")
    print(f"observed -> visible vertices: {summary['observed_to_visible_raw']:.1f} mm before fine-tuning, "
          f"{summary['observed_to_visible_finetuned']:.1f} mm after")
    print("seconds per frame: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["seconds"].items())
          + f" ({args.threads} threads); peak memory {summary['peak_memory_mb']:.0f} MB")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": summary, "frames": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
