"""GNN training on real collected data: the loss decreases, runs resume, outputs are written."""

from __future__ import annotations

import json

import pytest
import torch

from medor_dynamics.gnn import load_checkpoint
from medor_dynamics.gnn import CONFIGS, GnnDynamics
from medor_dynamics.graph import mesh_graph
from medor_dynamics.train import (MeshRecord, TrainConfig, batch_loss, fit_normalizers, load_records, random_walk_noise,
                                  rollout_loss, rotate_about_vertical, sample_batch, sample_windows, split_records,
                                  train)
from medor_sim_bridge.collect import CollectConfig, collect

torch.set_num_threads(1)


def tiny_collection(out, category: str, trajectories: int, length: int):
    """A small real medor-collect directory (3 cm garments, short primitives) for training tests."""
    collect(out, CollectConfig(categories=(category,), trajectories=trajectories, length=length,
                               shard_size=trajectories, resolution=0.03, image_size=24, move_steps=20,
                               settle_steps=10, num_random_actions=1), progress=False)
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return tiny_collection(tmp_path_factory.mktemp("dynamics-data"), "Trousers", trajectories=3, length=2)


@pytest.fixture(scope="module")
def shirt_dataset(tmp_path_factory):
    return tiny_collection(tmp_path_factory.mktemp("dynamics-data-shirt"), "Shirt", trajectories=2, length=1)


def test_samples_come_from_the_planning_mesh_motion(dataset):
    records = load_records(dataset)
    assert len(records) == 3 and all(len(r.actions) == 2 for r in records)
    action = records[0].actions[0]
    assert action.positions.shape == (1 + 30 // 5, len(records[0].rest), 3)


def test_the_random_walk_noise_has_the_asked_std_on_the_last_velocity():
    noise = random_walk_noise((64, 6, 200, 3), 1e-3, torch.Generator().manual_seed(0))
    assert noise.shape == (64, 6, 200, 3) and torch.all(noise[:, 0] == 0)
    velocities = noise[:, 1:] - noise[:, :-1]
    assert abs(velocities[:, -1].std().item() - 1e-3) < 5e-5
    assert abs(velocities[:, 0].std().item() - 1e-3 / 5**0.5) < 3e-5  # each step noise_std / sqrt(H)


def test_turning_a_batch_about_the_vertical_keeps_heights_distances_and_the_release(dataset):
    import numpy as np

    record = load_records(dataset)[0]
    batch = sample_batch(record, 2, 12, np.random.default_rng(0))
    history, target, picked, picker = rotate_about_vertical(batch, 1.0)
    torch.testing.assert_close(history[..., 2], batch[0][..., 2])
    torch.testing.assert_close(target.norm(dim=-1), batch[1].norm(dim=-1))  # turned about the origin
    assert torch.equal(torch.isfinite(picker[:, 0]), torch.isfinite(batch[3][:, 0])) and torch.equal(picked, batch[2])
    assert not torch.allclose(history[..., :2], batch[0][..., :2])


def test_each_category_of_each_directory_holds_out_its_first_trajectories():
    def records(category, count):
        return [MeshRecord(faces=None, rest=None, actions=[], category=f"{category}") for _ in range(count)]

    first, second, third = records("Shirt", 20), records("Skirt", 5), records("Shirt", 10)
    validation, training = split_records(first + second + third, 0.1)
    assert validation == first[:2] + second[:1] + third[:1]
    assert training == first[2:] + second[1:] + third[1:]


def test_a_tiny_training_run_lowers_the_loss_and_resumes(dataset, shirt_dataset, tmp_path):
    config = TrainConfig(model="tiny", epochs=4, learning_rate=1e-3, batch_size=8)
    first = train([dataset, shirt_dataset], tmp_path, config, progress=False)
    assert len(first) == 4 and first[-1]["train_loss"] < first[0]["train_loss"]
    assert (tmp_path / "loss.png").stat().st_size > 5000
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["epochs"][-1]["epoch"] == 4 and len(metrics["data"]) == 2
    assert set(metrics["epochs"][-1]["val_error_by_category_m"]) == {"Trousers", "Shirt"}
    xpbd = metrics["baselines"]["xpbd"]  # the shipped calibrated XPBD on the same held-out actions
    assert set(xpbd) == {"Trousers", "Shirt"} and all(v["error_m"] > 0 and v["actions"] >= 1 for v in xpbd.values())
    assert xpbd["Trousers"]["actions"] == 2 and xpbd["Shirt"]["actions"] == 1  # one trajectory each held out
    more = train([dataset, shirt_dataset], tmp_path, TrainConfig(**{**config.__dict__, "epochs": 5}), progress=False)
    assert [m["epoch"] for m in more] == [1, 2, 3, 4, 5] and more[:4] == first
    model = load_checkpoint(tmp_path / "model.pt")
    assert model.config.hidden == 16 and not torch.all(model.output_normalizer.std == 1)


def tiny_model(records):
    import numpy as np

    model = GnnDynamics(CONFIGS["tiny"])
    fit_normalizers(model, records, [mesh_graph(r.faces, r.rest) for r in records], TrainConfig(model="tiny"),
                    np.random.default_rng(0))
    return model


def test_windows_are_consecutive_recorded_steps(dataset):
    import numpy as np

    record = load_records(dataset)[0]
    history, targets, picked, picker = sample_windows(record, 2, 3, 10, np.random.default_rng(0))
    assert history.shape == (10, 3, len(record.rest), 3) and targets.shape == (10, 3, len(record.rest), 3)
    assert picker.shape == (10, 3, 3)
    for h, t in zip(history, targets):  # the last history frame and the window: 4 consecutive recorded frames
        frames = torch.cat([h[-1:], t])
        assert any(torch.equal(torch.from_numpy(a.positions[s:s + 4]), frames)
                   for a in record.actions for s in range(len(a.positions) - 3))


def test_a_one_step_window_scores_as_the_noise_free_one_step_loss(dataset):
    import numpy as np

    records = load_records(dataset)
    model = tiny_model(records)
    graph = mesh_graph(records[0].faces, records[0].rest)
    windows = sample_windows(records[0], model.history_length, 1, 8, np.random.default_rng(1))
    batch = (windows[0], windows[1][:, 0], windows[2], windows[3][:, 0])
    one_step = batch_loss(model, records[0], graph, batch, 0.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(rollout_loss(model, records[0], graph, windows), one_step, rtol=1e-3, atol=1e-5)


def test_later_steps_of_a_window_start_from_the_models_own_predictions(dataset):
    """Not teacher forcing: a wrong recorded first step changes the first step's score only, since the
    second step starts from the model's prediction of the first."""
    import numpy as np

    records = load_records(dataset)
    model = tiny_model(records)
    graph = mesh_graph(records[0].faces, records[0].rest)
    history, targets, picked, picker = sample_windows(records[0], model.history_length, 2, 4, np.random.default_rng(2))
    shifted = targets.clone()
    shifted[:, 0] += 0.01
    with torch.no_grad():
        two = [rollout_loss(model, records[0], graph, (history, t, picked, picker)) for t in (targets, shifted)]
        one = [rollout_loss(model, records[0], graph, (history, t[:, :1], picked, picker[:, :1])) for t in (targets, shifted)]
    assert one[1] > one[0]
    torch.testing.assert_close(2 * (two[1] - two[0]), one[1] - one[0], rtol=1e-4, atol=1e-6)
    windows = (history, targets, picked, picker)
    assert rollout_loss(model, records[0], graph, windows).requires_grad  # back-propagated through the window


def test_a_tiny_training_run_with_the_multi_step_loss(dataset, tmp_path):
    config = TrainConfig(model="tiny", epochs=2, learning_rate=1e-3, batch_size=4, batches_per_epoch=6,
                         rollout_steps=3, rollout_windows=2, max_grad_norm=1.0)
    metrics = train(dataset, tmp_path, config, progress=False, xpbd=False)
    assert len(metrics) == 2 and all(m["train_rollout_loss"] > 0 for m in metrics)
    assert (tmp_path / "model.pt").exists()
    with pytest.raises(ValueError, match="rollout_steps"):  # longer than a recorded action
        train(dataset, tmp_path / "long", TrainConfig(**{**config.__dict__, "rollout_steps": 50}), progress=False,
              xpbd=False)


def test_the_command_trains_the_global_latent_model_in_float32(dataset, tmp_path):
    from medor_dynamics.train import main

    assert main(["--data", str(dataset), "--out", str(tmp_path), "--model", "tiny-global", "--epochs", "2",
                 "--batches-per-epoch", "6", "--batch-size", "8", "--learning-rate", "1e-3", "--float32"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["config"]["autocast_bf16"] is False and metrics["config"]["model"] == "tiny-global"
    assert len(metrics["epochs"]) == 2 and all(e["val_error_m"] > 0 for e in metrics["epochs"])
    assert load_checkpoint(tmp_path / "model.pt").config.global_latent


def test_bfloat16_autocast_is_on_by_default_only_where_the_cpu_has_it():
    from medor_dynamics.train import native_bfloat16

    assert TrainConfig().autocast_bf16 == native_bfloat16() and isinstance(native_bfloat16(), bool)


def test_with_a_moving_average_the_shipped_weights_are_the_average_and_a_run_resumes_it(dataset, tmp_path):
    config = TrainConfig(model="tiny", epochs=1, learning_rate=1e-3, batch_size=8, batches_per_epoch=5,
                         ema_decay=0.9)
    first = train(dataset, tmp_path, config, progress=False, xpbd=False)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    shipped = load_checkpoint(tmp_path / "model.pt").state_dict()  # the only epoch is the best
    assert all(torch.equal(shipped[k], state["averaged"][f"module.{k}"]) for k in shipped)
    assert any(not torch.equal(shipped[k], state["state_dict"][k]) for k in shipped), "the average, not the weights"
    more = train(dataset, tmp_path, TrainConfig(**{**config.__dict__, "epochs": 2}), progress=False, xpbd=False)
    assert more[:1] == first and len(more) == 2
    resumed = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["averaged"]
    assert int(resumed["n_averaged"]) == 10  # 5 batches an epoch, counted on across the restart
