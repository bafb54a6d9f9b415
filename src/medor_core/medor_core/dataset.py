"""The dataset format of ``medor-collect``: trajectories in sharded ``.npz`` files listed by a manifest.

numpy only, so that training (dynamics, perception) runs on a machine without the simulator. A
dataset directory holds ``manifest.json`` (format version, the collection settings, the shards
present, whether the collection is complete) and shards ``<category>-<k>.npz``, each a list of
:class:`Trajectory`. Every file is written to a hidden temporary name and renamed into place, so a
reader never sees a partial file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One trajectory; T = length, S = frames per action (every 0.05 s), V / M sim / planning vertices.

    rest_positions (V, 3), faces (F, 3), canonical_coords (V, 3): the garment instance;
    planning_rest (M, 3), planning_faces (G, 3), registration (M,): its planning mesh;
    depth (T, H, W) float32 m, mask (T, H, W) bool, canonical_image (T, H, W, 3) float16 (NaN off cloth);
    sim_positions (T, V, 3), planning_positions (T, M, 3) float32 at each frame;
    picks, places (T, 3); picked_vertex (T,) sim index; picked_planning_vertex (T,);
    action_planning_positions (T, S, M, 3) and action_picker (T, S, 3, NaN after release).
    """

    category: str
    index: int
    attempt: int
    rest_positions: np.ndarray
    faces: np.ndarray
    canonical_coords: np.ndarray
    planning_rest: np.ndarray
    planning_faces: np.ndarray
    registration: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    canonical_image: np.ndarray
    sim_positions: np.ndarray
    planning_positions: np.ndarray
    picks: np.ndarray
    places: np.ndarray
    picked_vertex: np.ndarray
    picked_planning_vertex: np.ndarray
    action_planning_positions: np.ndarray
    action_picker: np.ndarray


_ARRAY_FIELDS = [f.name for f in fields(Trajectory) if f.name not in ("category", "index", "attempt")]


# --- shards ------------------------------------------------------------------------------------

def shard_name(category: str, shard: int) -> str:
    return f"{category.lower()}-{shard:05d}.npz"


def write_shard(path: Path, trajectories: list[Trajectory]) -> None:
    """Atomically write ``trajectories`` to ``path`` (hidden temporary file, then rename)."""
    arrays = {"meta": np.array(json.dumps([{"category": t.category, "index": t.index, "attempt": t.attempt}
                                           for t in trajectories]))}
    for j, trajectory in enumerate(trajectories):
        for name in _ARRAY_FIELDS:
            arrays[f"{j}.{name}"] = getattr(trajectory, name)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def read_shard(path: str | Path) -> list[Trajectory]:
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        return [Trajectory(category=m["category"], index=m["index"], attempt=m["attempt"],
                           **{name: data[f"{j}.{name}"] for name in _ARRAY_FIELDS}) for j, m in enumerate(meta)]


def read_dataset(directory: str | Path) -> list[Trajectory]:
    """Every trajectory of the shards the manifest lists, in manifest order."""
    manifest = read_manifest(directory)
    return [t for shard in manifest["shards"] for t in read_shard(Path(directory) / shard["file"])]


def read_manifest(directory: str | Path) -> dict:
    """The manifest of a dataset directory; raises ValueError naming the file when it is missing or unreadable."""
    path = Path(directory) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable dataset manifest ({error})") from None
    if manifest.get("format") != FORMAT_VERSION:
        raise ValueError(f"{path}: field 'format' is {manifest.get('format')!r}, expected {FORMAT_VERSION}")
    return manifest


def write_manifest(directory: str | Path, manifest: dict) -> None:
    """Atomically (re)write ``manifest.json``."""
    tmp = Path(directory) / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps({"format": FORMAT_VERSION, **manifest}, indent=1))
    os.replace(tmp, Path(directory) / MANIFEST)
