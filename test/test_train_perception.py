"""Perception training on real collected frames: both stages' losses fall, a killed run resumes where
it stopped, the outputs are written and model.pt loads with its normalisers."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from test_train_dynamics import tiny_collection

torch.set_num_threads(1)

TRAIN = ("from medor_perception.frames import FrameConfig; from medor_perception.train import TrainConfig, train; "
         "import sys, torch; torch.set_num_threads(1); "
         "train(sys.argv[1], sys.argv[2], TrainConfig(model='tiny', stage1_epochs=int(sys.argv[3]), "
         "stage2_epochs=int(sys.argv[4]), batch_size=4, learning_rate=3e-3, validation_fraction=0.25, workers=0), "
         "FrameConfig(image_size=64, wnf_queries=512, wnf_pool=4096, flow_queries=256), progress=False)")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return tiny_collection(tmp_path_factory.mktemp("perception-data"), "Shirt", trajectories=4, length=3)


def run(dataset, out, stage1: int, stage2: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", TRAIN, str(dataset), str(out), str(stage1), str(stage2)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_a_tiny_training_run_lowers_both_losses_and_resumes_after_a_kill(dataset, tmp_path):
    from medor_perception.model import load_checkpoint

    first = run(dataset, tmp_path, 6, 6)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and first.poll() is None:
        metrics = tmp_path / "metrics.json"
        if metrics.exists() and len(json.loads(metrics.read_text())["epochs"]) >= 3:
            break
        time.sleep(0.2)
    first.send_signal(signal.SIGKILL)
    first.wait()
    done_before = len(json.loads((tmp_path / "metrics.json").read_text())["epochs"])
    assert 3 <= done_before < 12, "the kill came too late to test a resume"
    torch.load(tmp_path / "checkpoint.pt", weights_only=True)  # written atomically: whole after the kill

    second = run(dataset, tmp_path, 6, 6)
    output = second.communicate(timeout=600)[0]
    assert second.returncode == 0, output
    history = json.loads((tmp_path / "metrics.json").read_text())["epochs"]
    assert [(h["stage"], h["epoch"]) for h in history] == \
        [("canonicalization", e) for e in range(1, 7)] + [("completion", e) for e in range(1, 7)]
    for stage in ("canonicalization", "completion"):
        losses = [h["train_loss"] for h in history if h["stage"] == stage]
        assert np.mean(losses[-2:]) < np.mean(losses[:2]), (stage, losses)
    last = history[-1]
    assert {"coordinate_error", "mean_coordinate_error", "wnf_mse", "wnf_side_accuracy", "flow_error_mm"} <= set(last)
    assert (tmp_path / "loss.png").stat().st_size > 5000

    model, extra = load_checkpoint(tmp_path / "model.pt")
    normalisers = json.loads(extra["normalisers"])
    assert model.config.feature_dim == 8 and normalisers["category"] == "Shirt" and extra["stage"] == "completion"
    assert len(normalisers["box_size"]) == 3 and min(normalisers["box_size"]) > 0.05

    # a finished run resumed does nothing more
    again = run(dataset, tmp_path, 6, 6)
    assert again.communicate(timeout=120)[0] is not None and again.returncode == 0
    assert len(json.loads((tmp_path / "metrics.json").read_text())["epochs"]) == 12

    # a finished run asked for more stage-2 epochs goes on with stage 2 alone (how Trousers got 90)
    longer = run(dataset, tmp_path, 6, 8)
    output = longer.communicate(timeout=300)[0]
    assert longer.returncode == 0, output
    history = json.loads((tmp_path / "metrics.json").read_text())["epochs"]
    assert [(h["stage"], h["epoch"]) for h in history[12:]] == [("completion", 7), ("completion", 8)]


def test_a_bad_dataset_is_refused_with_the_reason(dataset, tmp_path):
    from medor_perception.train import main

    assert main(["--data", str(dataset), "--out", str(tmp_path), "--category", "Dress", "--model", "tiny"]) == 2
    assert main(["--data", str(tmp_path / "nothing"), "--out", str(tmp_path), "--model", "tiny"]) == 2


def test_a_run_started_from_a_model_begins_at_its_weights_and_refuses_a_mismatched_one(dataset, tmp_path, capsys):
    """--init-from (fine-tuning a shipped model on new data): with a learning rate of 0 the new run's
    model.pt carries the given model's parameters exactly; a model of another config is refused at
    start-up naming the file and the field."""
    from medor_perception.frames import FrameConfig
    from medor_perception.model import load_checkpoint
    from medor_perception.train import TrainConfig, main, train

    frames = FrameConfig(image_size=64, wnf_queries=512, wnf_pool=4096, flow_queries=256)
    config = TrainConfig(model="tiny", stage1_epochs=1, stage2_epochs=1, batch_size=4, learning_rate=3e-3,
                         validation_fraction=0.25, workers=0)
    train(dataset, tmp_path / "first", config, frames, progress=False)
    given = dict(load_checkpoint(tmp_path / "first" / "model.pt")[0].named_parameters())

    still = replace(config, learning_rate=0.0, seed=5, init_from=str(tmp_path / "first" / "model.pt"))
    train(dataset, tmp_path / "warm", still, frames, progress=False)
    warm, _ = load_checkpoint(tmp_path / "warm" / "model.pt")
    for name, parameter in warm.named_parameters():
        assert torch.equal(parameter, given[name]), name
    fresh = replace(config, learning_rate=0.0, seed=5)  # the same run without it starts elsewhere
    train(dataset, tmp_path / "cold", fresh, frames, progress=False)
    cold, _ = load_checkpoint(tmp_path / "cold" / "model.pt")
    assert any(not torch.equal(p, given[n]) for n, p in cold.named_parameters())

    model_pt = tmp_path / "first" / "model.pt"
    assert main(["--data", str(dataset), "--out", str(tmp_path / "bad"), "--model", "cpu",
                 "--init-from", str(model_pt)]) == 2
    error = capsys.readouterr().err
    assert str(model_pt) in error and "field 'config'" in error
    assert main(["--data", str(dataset), "--out", str(tmp_path / "bad2"), "--model", "tiny",
                 "--init-from", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err
