"""Perception model (tiny config): shapes, stage gradients, scatter-max, grid sampling, coordinate
bins and loss, overfitting one sample, configs and checkpoints."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from medor_perception.hrnet import HRNet
from medor_perception.model import (CONFIGS, CanonicalizationNet, ImplicitDecoder, PerceptionConfig, PerceptionModel,
                                    VolumeNet, argmax_coordinates, coordinate_bins, coordinate_error, coordinate_loss,
                                    expected_coordinates, load_checkpoint, sample_volume, save_checkpoint,
                                    scatter_to_volume)
from medor_perception.unet3d import UNet3D

torch.set_num_threads(1)

TINY = CONFIGS["tiny"]


def sample(config: PerceptionConfig = TINY, batch: int = 2, seed: int = 0):
    """A synthetic observation: an elliptic cloth blob whose canonical coordinates vary smoothly."""
    generator = torch.Generator().manual_seed(seed)
    s = config.input_size
    rows, cols = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
    mask = ((rows / 0.7) ** 2 + (cols / 0.8) ** 2 < 1)[None].repeat(batch, 1, 1)
    height = 0.1 * (1 - rows ** 2 - cols ** 2).clamp_min(0)
    image = torch.stack([height * mask[0], mask[0].float()])[None].repeat(batch, 1, 1, 1)
    image = image + 0.01 * torch.randn(image.shape, generator=generator)
    canonical = torch.stack([0.5 + 0.25 * cols, 0.5 + 0.25 * rows, 0.5 + height])[None].repeat(batch, 1, 1, 1)
    observed = torch.stack([cols, rows, height])[None].repeat(batch, 1, 1, 1)
    observed = torch.where(mask[:, None], observed, torch.nan)  # no depth off the cloth
    canonical = torch.where(mask[:, None], canonical, torch.nan)
    return image, observed, mask, canonical


def queries(batch: int, count: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(batch, count, 3, generator=torch.Generator().manual_seed(seed))


def wnf_target(q: torch.Tensor) -> torch.Tensor:
    return (((q - 0.5) ** 2).sum(-1) < 0.3 ** 2).float()


def flow_target(q: torch.Tensor) -> torch.Tensor:
    return torch.stack([2 * q[..., 0] - 1, 1 - 2 * q[..., 1], q[..., 2] - 0.5], dim=-1)


# -- shapes ----------------------------------------------------------------------------------------
def test_every_block_gives_the_documented_shapes():
    torch.manual_seed(0)
    image, observed, mask, canonical = sample(batch=2)
    s, g, bins = TINY.input_size, TINY.volume_size, TINY.bins
    backbone = HRNet(2, TINY.stem_width, TINY.hrnet_widths, TINY.hrnet_blocks, TINY.hrnet_modules)
    assert backbone(image).shape == (2, sum(TINY.hrnet_widths), s // 4, s // 4)
    out = CanonicalizationNet(TINY)(image)
    assert out.logits.shape == (2, 3, bins, s, s) and out.features.shape == (2, TINY.feature_dim, s, s)
    assert expected_coordinates(out.logits).shape == (2, 3, s, s)
    assert argmax_coordinates(out.logits).shape == (2, 3, s, s)
    volume = VolumeNet(TINY)(out.features, canonical, observed, mask)
    assert volume.shape == (2, TINY.unet_out, g, g, g) and torch.isfinite(volume).all(), "NaN off the cloth is ignored"
    assert UNet3D(5, 7, 2, 4)(torch.randn(1, 5, 8, 8, 8)).shape == (1, 7, 8, 8, 8)
    decoder = ImplicitDecoder(TINY.unet_out, 3, TINY.decoder_hidden, TINY.decoder_layers)
    assert decoder(volume, queries(2, 11)).shape == (2, 11, 3)

    model = PerceptionModel(TINY)
    assert model.canonicalize(image).logits.shape == (2, 3, bins, s, s)
    encoded = model.encode(image, observed, mask)
    assert encoded.shape == (2, TINY.unet_out, g, g, g)
    assert model.encode(image, observed, mask, canonical=canonical).shape == encoded.shape
    assert model.winding_number(encoded, queries(2, 13)).shape == (2, 13)
    assert model.flow(encoded, queries(2, 5)).shape == (2, 5, 3)
    full = model(image, observed, mask, queries(2, 13), queries(2, 5))
    assert full.wnf.shape == (2, 13) and full.flow.shape == (2, 5, 3) and full.canonical.shape == (2, 3, s, s)


@pytest.mark.parametrize("size", [30, 36, 17])
def test_canonicalization_takes_any_input_size(size):
    out = CanonicalizationNet(TINY)(torch.randn(1, 2, size, size))
    assert out.logits.shape == (1, 3, TINY.bins, size, size) and out.features.shape[-2:] == (size, size)


def test_canonicalization_rejects_a_wrong_channel_count():
    with pytest.raises(ValueError, match="image must be"):
        CanonicalizationNet(TINY)(torch.randn(1, 3, 32, 32))


def test_volume_ignores_everything_off_the_cloth():
    torch.manual_seed(0)
    image, observed, mask, canonical = sample(batch=1)
    net = VolumeNet(TINY)
    features = torch.randn(1, TINY.feature_dim, TINY.input_size, TINY.input_size)
    reference = net(features, canonical, observed, mask)
    off = ~mask[:, None]
    changed = net(torch.where(off, 100.0, features), torch.where(off, 0.1, canonical), torch.where(off, 5.0, observed),
                  mask)
    torch.testing.assert_close(changed, reference, rtol=0, atol=0)


# -- stage gradients -------------------------------------------------------------------------------
def stage_losses(model, image, observed, mask, canonical):
    qw, qf = queries(image.shape[0], 64), queries(image.shape[0], 32, seed=2)
    out = model(image, observed, mask, qw, qf)
    return (coordinate_loss(out.logits, canonical, mask),
            (out.wnf - wnf_target(qw)).square().mean() + (out.flow - flow_target(qf)).square().mean())


def test_stage_1_trains_every_canonicalization_parameter():
    torch.manual_seed(0)
    model = PerceptionModel(TINY)
    trained = model.set_stage(1)
    assert {id(p) for p in trained} == {id(p) for p in model.canonicalization.parameters()}
    coordinates, _ = stage_losses(model, *sample())
    coordinates.backward()
    for name, p in model.canonicalization.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in model.parameters_of(2)), "the stage-1 loss does not reach the rest"


def test_stage_2_trains_the_rest_with_the_canonicalization_frozen():
    torch.manual_seed(0)
    model = PerceptionModel(TINY)
    trained = model.set_stage(2)
    rest = [model.volume, model.wnf_decoder, model.flow_decoder]
    assert {id(p) for p in trained} == {id(p) for m in rest for p in m.parameters()}
    _, fields = stage_losses(model, *sample())
    fields.backward()
    for name, p in model.named_parameters():
        if name.startswith("canonicalization."):
            assert p.grad is None and not p.requires_grad, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="stage"):
        model.parameters_of(3)


# -- scatter-max and sampling ----------------------------------------------------------------------
def test_scatter_max_takes_the_maximum_per_voxel_and_leaves_empty_voxels_at_zero():
    g = 2
    voxel = lambda x, y, z: (x * g + y) * g + z  # noqa: E731
    features = torch.tensor([[[1.0, 5.0, 100.0, -2.0, 3.0],
                              [4.0, 2.0, 100.0, -7.0, -1.0]]], requires_grad=True)  # (1, C=2, P=5)
    index = torch.tensor([[voxel(1, 0, 1), voxel(1, 0, 1), voxel(1, 0, 1), voxel(0, 0, 0), voxel(0, 1, 1)]])
    mask = torch.tensor([[True, True, False, True, True]])  # point 2 (the 100s) does not count
    volume = scatter_to_volume(features, index, mask, g)
    assert volume.shape == (1, 2, g, g, g)
    expected = torch.zeros(1, 2, g, g, g)
    expected[0, :, 1, 0, 1] = torch.tensor([5.0, 4.0])
    expected[0, :, 0, 0, 0] = torch.tensor([-2.0, -7.0])  # negative maxima stay (include_self=False)
    expected[0, :, 0, 1, 1] = torch.tensor([3.0, -1.0])
    torch.testing.assert_close(volume, expected, rtol=0, atol=0)
    volume.sum().backward()
    assert features.grad.tolist() == [[[0.0, 1.0, 0.0, 1.0, 1.0], [1.0, 0.0, 0.0, 1.0, 1.0]]], "to the maxima"
    per_pixel = scatter_to_volume(features.detach().reshape(1, 2, 1, 5), index.reshape(1, 1, 5),
                                  mask.reshape(1, 1, 5), g)
    torch.testing.assert_close(per_pixel, expected, rtol=0, atol=0)


def test_sampling_at_voxel_centres_returns_the_voxel_values():
    g = 4
    volume = torch.randn(2, 3, g, g, g, generator=torch.Generator().manual_seed(0))
    index = torch.stack(torch.meshgrid(*[torch.arange(g)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)  # [x, y, z]
    centres = ((index + 0.5) / g)[None].repeat(2, 1, 1)
    sampled = sample_volume(volume, centres)  # (2, 64, 3)
    torch.testing.assert_close(sampled, volume[:, :, index[:, 0], index[:, 1], index[:, 2]].transpose(1, 2),
                               rtol=0, atol=1e-6)
    # half-way between the centres of voxels x = 1 and x = 2 (y = 0, z = 3): their mean
    between = sample_volume(volume, torch.tensor([[[2.0 / g, 0.5 / g, 3.5 / g]]]).repeat(2, 1, 1))[:, 0]
    torch.testing.assert_close(between, (volume[:, :, 1, 0, 3] + volume[:, :, 2, 0, 3]) / 2, rtol=0, atol=1e-6)
    # outside the centres' range: the border voxel
    corner = sample_volume(volume, torch.zeros(2, 1, 3))[:, 0]
    torch.testing.assert_close(corner, volume[:, :, 0, 0, 0], rtol=0, atol=1e-6)


def test_the_decoder_reads_the_sampled_features_and_the_query():
    decoder = ImplicitDecoder(3, 2, 8, 1)
    volume = torch.randn(1, 3, 4, 4, 4)
    q = torch.rand(1, 6, 3)
    inputs = torch.cat([sample_volume(volume, q), q], dim=-1)
    torch.testing.assert_close(decoder(volume, q), decoder.mlp(inputs))


# -- coordinates -----------------------------------------------------------------------------------
def one_hot_logits(bins: torch.Tensor, count: int) -> torch.Tensor:
    """bins (B, 3, S, S) int64 -> (B, 3, count, S, S) logits all but certain of those bins."""
    return torch.nn.functional.one_hot(bins, count).permute(0, 1, 4, 2, 3).float() * 100.0


def test_expected_and_argmax_coordinates_of_a_one_hot_map_are_the_bin_centres():
    bins = torch.randint(0, TINY.bins, (2, 3, 5, 5), generator=torch.Generator().manual_seed(0))
    logits = one_hot_logits(bins, TINY.bins)
    centres = (bins.float() + 0.5) / TINY.bins
    torch.testing.assert_close(expected_coordinates(logits), centres, rtol=0, atol=1e-6)
    torch.testing.assert_close(argmax_coordinates(logits), centres, rtol=0, atol=0)
    uniform = expected_coordinates(torch.zeros(1, 3, TINY.bins, 2, 2))
    torch.testing.assert_close(uniform, torch.full((1, 3, 2, 2), 0.5))


def test_coordinate_bins_floor_and_clip():
    target = torch.tensor([0.0, 0.03, 0.0625, 0.5, 0.999, 1.0, -0.2, 1.5, math.nan]).reshape(1, 1, 3, 3)
    assert coordinate_bins(target, 16).flatten().tolist() == [0, 0, 1, 8, 15, 15, 0, 15, 0]


def test_coordinate_loss_is_lower_for_the_right_bins_and_only_counts_cloth_pixels():
    generator = torch.Generator().manual_seed(0)
    target = torch.rand(2, 3, 6, 6, generator=generator)
    mask = torch.rand(2, 6, 6, generator=generator) > 0.4
    right = coordinate_bins(target, TINY.bins)
    wrong = (right + TINY.bins // 2) % TINY.bins
    right_loss = coordinate_loss(one_hot_logits(right, TINY.bins) * 0.05, target, mask)
    wrong_loss = coordinate_loss(one_hot_logits(wrong, TINY.bins) * 0.05, target, mask)
    assert right_loss.dim() == 0 and right_loss < math.log(TINY.bins) < wrong_loss
    # off the cloth: neither the target (NaN too) nor the logits matter
    noisy = torch.where(mask[:, None], target, torch.nan)
    logits = one_hot_logits(right, TINY.bins) * 0.05
    scrambled = torch.where(mask[:, None, None], logits, torch.randn(logits.shape, generator=generator))
    torch.testing.assert_close(coordinate_loss(scrambled, noisy, mask), right_loss)
    empty = coordinate_loss(logits.requires_grad_(), target, torch.zeros_like(mask))
    assert empty.item() == 0.0 and empty.requires_grad


def test_coordinate_error_is_the_mean_distance_on_cloth_pixels():
    target = torch.zeros(1, 3, 2, 2)
    pred = torch.zeros(1, 3, 2, 2)
    pred[0, :, 0, 0] = torch.tensor([0.3, 0.4, 0.0])  # 0.5 away
    pred[0, :, 1, 1] = 9.0  # off the cloth
    mask = torch.tensor([[[True, True], [False, False]]])
    assert coordinate_error(pred, target, mask).item() == pytest.approx(0.25)


# -- learning --------------------------------------------------------------------------------------
def test_a_tiny_model_overfits_one_sample():
    torch.manual_seed(0)
    image, observed, mask, canonical = sample(batch=1)
    model = PerceptionModel(TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    history = []
    for _ in range(100):
        coordinates, fields = stage_losses(model, image, observed, mask, canonical)
        optimizer.zero_grad()
        (coordinates + fields).backward()
        optimizer.step()
        history.append((coordinates.item(), fields.item()))
    first, last = history[0], min(history[-5:])
    assert last[0] < first[0] / 5 and last[1] < first[1] / 5, (first, last)


# -- configs and checkpoints -----------------------------------------------------------------------
def test_configs_share_one_code_path_and_validate_their_fields():
    assert set(CONFIGS) == {"full", "cpu", "tiny"} and CONFIGS["full"] == PerceptionConfig()
    assert all(type(c) is PerceptionConfig for c in CONFIGS.values())
    full = CONFIGS["full"]
    assert (full.hrnet_widths, full.hrnet_modules, full.feature_dim, full.bins, full.volume_size) == \
        ((32, 64, 128, 256), (1, 4, 3), 489, 64, 32)
    assert dataclasses.replace(TINY, hrnet_widths=[4, 8]).hrnet_widths == (4, 8), "lists become tuples"
    for field, value in [("bins", 1), ("feature_dim", 0), ("volume_size", -8), ("decoder_layers", True),
                         ("input_size", 32.0), ("input_size", (32,)), ("hrnet_widths", (4, 0)), ("hrnet_widths", 4),
                         ("hrnet_modules", (1, 1)), ("volume_size", 7)]:
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(TINY, **{field: value})


def test_a_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    image, observed, mask, _ = sample(batch=1)
    model = PerceptionModel(TINY).eval()
    q = queries(1, 20)
    optimizer = torch.optim.Adam(model.parameters())
    coordinate_loss(model.canonicalize(image).logits, sample(batch=1)[3], mask).backward()
    optimizer.step()
    path = tmp_path / "perception.pt"
    save_checkpoint(path, model, {"epoch": 3, "losses": [0.5, 0.25], "stats": torch.arange(3.0), "note": "x",
                                  "optimizer": optimizer.state_dict()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["perception.pt"], "no temporary file left"
    loaded, extra = load_checkpoint(path)
    assert loaded.config == TINY and not loaded.training
    assert extra["epoch"] == 3 and extra["losses"] == [0.5, 0.25] and extra["note"] == "x"
    assert torch.equal(extra["stats"], torch.arange(3.0))
    resumed = torch.optim.Adam(loaded.parameters())
    resumed.load_state_dict(extra["optimizer"])
    assert torch.equal(resumed.state_dict()["state"][0]["exp_avg"], optimizer.state_dict()["state"][0]["exp_avg"])
    with torch.no_grad():
        expected = model(image, observed, mask, q, q)
        got = loaded(image, observed, mask, q, q)
    for name in ("logits", "volume", "wnf", "flow"):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name


def test_save_checkpoint_accepts_only_plain_extra_fields(tmp_path):
    import numpy as np

    model = PerceptionModel(TINY)
    with pytest.raises(ValueError, match="'stats'"):
        save_checkpoint(tmp_path / "a.pt", model, {"stats": np.zeros(3)})
    with pytest.raises(ValueError, match="'config'"):
        save_checkpoint(tmp_path / "a.pt", model, {"config": {}})
    assert list(tmp_path.iterdir()) == []


def test_a_bad_checkpoint_fails_naming_the_file_and_the_field(tmp_path):
    good = tmp_path / "good.pt"
    save_checkpoint(good, PerceptionModel(TINY))
    payload = torch.load(good, weights_only=True)

    def write(name, content):
        path = tmp_path / name
        torch.save(content, path)
        return path

    cpu_state = PerceptionModel(CONFIGS["cpu"]).state_dict()
    cases = [
        (tmp_path / "missing.pt", "cannot load"),
        (write("list.pt", [1, 2]), "a checkpoint is a dict"),
        (write("no_config.pt", {"state_dict": payload["state_dict"]}), "'config'"),
        (write("no_state.pt", {"config": payload["config"]}), "'state_dict'"),
        (write("config_type.pt", {**payload, "config": [1]}), "'config' must be a dict"),
        (write("unknown.pt", {**payload, "config": {**payload["config"], "colour": 3}}), "'config'.*'colour'"),
        (write("lacking.pt", {**payload, "config": {k: v for k, v in payload["config"].items() if k != "bins"}}),
         "'config'.*'bins'"),
        (write("bad_value.pt", {**payload, "config": {**payload["config"], "bins": 0}}), "'config'.*bins"),
        (write("mismatch.pt", {**payload, "state_dict": cpu_state}), "'state_dict'"),
        (write("not_a_state.pt", {**payload, "state_dict": 7}), "'state_dict'"),
    ]
    for path, message in cases:
        with pytest.raises(ValueError, match=message) as error:
            load_checkpoint(path)
        assert str(path) in str(error.value), (path, error.value)


def test_the_symmetric_coordinate_loss_scores_each_frame_against_its_nearer_labelling():
    from medor_perception.model import aligned_target, coordinate_loss, flip_canonical, flipped_samples

    torch.manual_seed(0)
    target = torch.rand(2, 3, 5, 5)
    mask = torch.ones(2, 5, 5, dtype=torch.bool)
    assert torch.allclose(flip_canonical(flip_canonical(target)), target)
    logits = torch.randn(2, 3, 16, 5, 5)
    plain = coordinate_loss(logits, target, mask)
    turned = coordinate_loss(logits, flip_canonical(target), mask)
    symmetric = coordinate_loss(logits, target, mask, symmetric=True)
    assert symmetric <= min(plain, turned) + 1e-6
    # a prediction of the turned labelling in sample 1 is recognised and aligned with
    predicted = torch.stack([target[0], flip_canonical(target[1:], dim=1)[0]])
    assert flipped_samples(predicted, target, mask).tolist() == [False, True]
    assert torch.allclose(aligned_target(predicted, target, mask), predicted)
