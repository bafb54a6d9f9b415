"""GNN training on real collected data: the loss decreases, runs resume, outputs are written."""

from __future__ import annotations

import json

import pytest
import torch

from medor_dynamics.gnn import load_checkpoint
from medor_dynamics.train import TrainConfig, load_records, train
from medor_sim_bridge.collect import CollectConfig, collect

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("dynamics-data")
    collect(out, CollectConfig(categories=("Trousers",), trajectories=3, length=2, shard_size=3, resolution=0.03,
                               image_size=24, move_steps=20, settle_steps=10, num_random_actions=1), progress=False)
    return out


def test_samples_come_from_the_planning_mesh_motion(dataset):
    records = load_records(dataset)
    assert len(records) == 3 and all(len(r.actions) == 2 for r in records)
    action = records[0].actions[0]
    assert action.positions.shape == (1 + 30 // 5, len(records[0].rest), 3)


def test_a_tiny_training_run_lowers_the_loss_and_resumes(dataset, tmp_path):
    config = TrainConfig(model="tiny", epochs=4, learning_rate=1e-3, batch_size=8)
    first = train(dataset, tmp_path, config, progress=False)
    assert len(first) == 4 and first[-1]["train_loss"] < first[0]["train_loss"]
    assert (tmp_path / "loss.png").stat().st_size > 5000
    assert json.loads((tmp_path / "metrics.json").read_text())["epochs"][-1]["epoch"] == 4
    more = train(dataset, tmp_path, TrainConfig(**{**config.__dict__, "epochs": 5}), progress=False)
    assert [m["epoch"] for m in more] == [1, 2, 3, 4, 5] and more[:4] == first
    model = load_checkpoint(tmp_path / "model.pt")
    assert model.config.hidden == 16 and not torch.all(model.output_normalizer.std == 1)
