"""GarmentNets-style garment reconstruction from one top-down depth image (MEDOR paper Table 2).

1. ``CanonicalizationNet`` (HRNet, hrnet.py): per pixel, the canonical coordinate of the garment
   surface seen there, each of x, y, z in [0, 1] as a ``bins``-way classification (cross-entropy,
   ``coordinate_loss``), and a ``feature_dim`` feature vector.
2. ``VolumeNet``: each cloth pixel's point feature, an MLP over [pixel feature, offset of its
   canonical coordinate inside its voxel, its normalised observation-space xyz], is max-pooled
   (``scatter_to_volume``) into the G^3 canonical voxel grid over [0, 1]^3 at its canonical
   coordinate; a 3D UNet (unet3d.py) turns that into a dense ``unet_out`` feature volume.
3. Two ``ImplicitDecoder``s read the volume trilinearly at query points q in [0, 1]^3 and, with q,
   predict the winding-number field (1) and the flow (3): the observation-space position of q,
   normalised by the caller as (xyz_world - center) / half_extent.

Layouts: volumes are (B, C, G, G, G) indexed [x, y, z]; voxel i of an axis covers [i / G, (i + 1) / G)
and has its centre at (i + 0.5) / G. Images are (B, C, S, S) indexed [row, column].

Training: stage 1 trains ``canonicalization``; stage 2 freezes it and trains the rest on its predicted
coordinates (``set_stage``). Configs: ``full`` (the paper's sizes, HRNet-W32), ``cpu`` (trainable for
one garment category in about an hour on a 2-core CPU, 64 x 64 crops) and ``tiny`` (tests), all on
one code path.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn
from torch.nn import functional as F

from medor_perception.hrnet import HRNet, conv_norm, resize
from medor_perception.unet3d import UNet3D


@dataclass(frozen=True)
class PerceptionConfig:
    input_size: int = 200  # S of the training crops; the networks take any S
    in_channels: int = 2  # height above the table, cloth mask
    stem_width: int = 64
    hrnet_widths: tuple[int, ...] = (32, 64, 128, 256)
    hrnet_blocks: int = 4  # residual blocks per branch (and bottlenecks of stage 1)
    hrnet_modules: tuple[int, ...] = (1, 4, 3)  # high-resolution modules of stages 2.. (stage 1: one)
    feature_dim: int = 489
    bins: int = 64
    point_feature_dim: int = 128  # width of the point MLP (not in the paper)
    volume_size: int = 32  # G
    unet_levels: int = 4
    unet_base: int = 32
    unet_out: int = 128
    decoder_hidden: int = 512
    decoder_layers: int = 3  # hidden layers of each implicit decoder

    def __post_init__(self):
        sequences = ("hrnet_widths", "hrnet_modules")
        for name in sequences:
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
            elif not isinstance(value, tuple):
                raise ValueError(f"{name} must be a tuple of positive ints, got {value!r}")
        minimum = {"bins": 2}
        for field in fields(self):
            value = getattr(self, field.name)
            items = value if field.name in sequences else (value,)
            low = minimum.get(field.name, 1)
            if not all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in items):
                raise ValueError(f"{field.name} must be {'ints' if field.name in sequences else 'an int'} >= {low}, "
                                 f"got {value!r}")
        if not self.hrnet_widths:
            raise ValueError("hrnet_widths must name at least one branch")
        if len(self.hrnet_modules) != len(self.hrnet_widths) - 1:
            raise ValueError(f"hrnet_modules must have one entry per stage after the first "
                             f"({len(self.hrnet_widths) - 1} for {len(self.hrnet_widths)} branches), "
                             f"got {self.hrnet_modules!r}")
        if self.volume_size % 2 ** (self.unet_levels - 1):
            raise ValueError(f"volume_size must be divisible by 2**(unet_levels - 1) = {2 ** (self.unet_levels - 1)}, "
                             f"got {self.volume_size}")


CONFIGS = {
    "full": PerceptionConfig(),
    # 64 x 64 crops; a 16^3 volume: the UNet alone costs 0.86 s per batch-8 step at 32^3 on one thread
    "cpu": PerceptionConfig(input_size=64, stem_width=16, hrnet_widths=(16, 32, 64), hrnet_blocks=1,
                            hrnet_modules=(1, 1), feature_dim=32, bins=64, point_feature_dim=32, volume_size=16,
                            unet_levels=3, unet_base=16, unet_out=32, decoder_hidden=128, decoder_layers=3),
    "tiny": PerceptionConfig(input_size=32, stem_width=8, hrnet_widths=(4, 8), hrnet_blocks=1, hrnet_modules=(1,),
                             feature_dim=8, bins=16, point_feature_dim=8, volume_size=8, unet_levels=2,
                             unet_base=4, unet_out=8, decoder_hidden=16, decoder_layers=2),
}


def mlp(inputs: int, hidden: int, outputs: int, layers: int, final_relu: bool = False) -> nn.Sequential:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
        width = hidden
    modules.append(nn.Linear(width, outputs))
    if final_relu:
        modules.append(nn.ReLU(inplace=True))
    return nn.Sequential(*modules)


# -- 1. canonicalization ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CanonicalizationOutput:
    """logits: (B, 3, bins, S, S) float32 over the bins of x, y, z; features: (B, feature_dim, S, S) float32."""

    logits: torch.Tensor
    features: torch.Tensor


class CanonicalizationNet(nn.Module):
    """image (B, in_channels, S, S) float32 -> ``CanonicalizationOutput``.

    On the HRNet representation (1/4 resolution): ``neck`` (1x1 convolution to ``feature_dim``,
    GroupNorm, ReLU; HRNet's last layer) gives the features, the 1x1 ``head`` on them the logits; both
    are upsampled bilinearly to S x S. The features are what the logits are read from, so stage 1
    (coordinate loss only) trains them too: stage 2 freezes this network. Applying the head before the
    upsampling equals applying it after (bilinear weights sum to 1) at 1/16 of the cost."""

    def __init__(self, config: PerceptionConfig):
        super().__init__()
        self.config = config
        self.backbone = HRNet(config.in_channels, config.stem_width, config.hrnet_widths, config.hrnet_blocks,
                              config.hrnet_modules)
        self.neck = conv_norm(self.backbone.out_channels, config.feature_dim, kernel=1)
        self.head = nn.Conv2d(config.feature_dim, 3 * config.bins, 1)

    def forward(self, image: torch.Tensor) -> CanonicalizationOutput:
        if image.dim() != 4 or image.shape[1] != self.config.in_channels:
            raise ValueError(f"image must be (B, {self.config.in_channels}, S, S), got {tuple(image.shape)}")
        b, _, h, w = image.shape
        features = self.neck(self.backbone(image))
        logits = resize(self.head(features), (h, w)).reshape(b, 3, self.config.bins, h, w)
        return CanonicalizationOutput(logits=logits, features=resize(features, (h, w)))


def bin_centres(bins: int, like: torch.Tensor) -> torch.Tensor:
    return (torch.arange(bins, device=like.device, dtype=like.dtype) + 0.5) / bins


def expected_coordinates(logits: torch.Tensor) -> torch.Tensor:
    """logits (B, 3, bins, S, S) -> (B, 3, S, S) in [0, 1]: the softmax expectation of the bin centres."""
    centres = bin_centres(logits.shape[2], logits)
    return torch.einsum("bcnhw,n->bchw", logits.softmax(dim=2), centres)


def argmax_coordinates(logits: torch.Tensor) -> torch.Tensor:
    """logits (B, 3, bins, S, S) -> (B, 3, S, S): the centre of the most likely bin."""
    return (logits.argmax(dim=2).to(logits.dtype) + 0.5) / logits.shape[2]


def coordinate_bins(target: torch.Tensor, bins: int) -> torch.Tensor:
    """target (B, 3, S, S) in [0, 1] -> (B, 3, S, S) int64 bin floor(target * bins), clipped to [0, bins - 1]
    (NaN -> 0)."""
    return torch.nan_to_num(target * bins, nan=0.0).floor().clamp(0, bins - 1).long()


def flip_canonical(coordinates: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """The canonical coordinates (x, y, z along ``dim``) of the same surface point after turning the
    garment by 180 degrees about its vertical axis: (1 - x, 1 - y, z). A garment whose front and back
    are cut from one pattern (every procedural garment of this project) looks the same from above
    lying face up or face down, so a depth image cannot tell the two canonical labellings apart."""
    x, y, z = coordinates.unbind(dim)
    return torch.stack([1 - x, 1 - y, z], dim=dim)


def _per_sample_cross_entropy(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    per_pixel = F.cross_entropy(logits.transpose(1, 2), coordinate_bins(target, logits.shape[2]), reduction="none")
    weight = mask[:, None].expand_as(per_pixel)
    return torch.where(weight, per_pixel, 0.0).flatten(1).sum(1) / weight.flatten(1).sum(1).clamp_min(1)


def coordinate_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    symmetric: bool = False) -> torch.Tensor:
    """Cross-entropy over the bins of x, y, z, averaged over the cloth pixels (``mask`` (B, S, S) bool)
    and the 3 axes; target (B, 3, S, S) in [0, 1], anything (NaN too) off the cloth is ignored. With
    ``symmetric``, each sample is scored against the nearer of its two labellings (``flip_canonical``),
    so the network commits to one of them per image instead of averaging the two. A scalar."""
    loss = _per_sample_cross_entropy(logits, target, mask)
    if symmetric:
        loss = torch.minimum(loss, _per_sample_cross_entropy(logits, flip_canonical(target), mask))
    weight = mask.flatten(1).any(1).to(loss.dtype)
    return (loss * weight).sum() / weight.sum().clamp_min(1)


def coordinate_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                     symmetric: bool = False) -> torch.Tensor:
    """Mean L2 distance between (B, 3, S, S) canonical coordinates over the cloth pixels (with
    ``symmetric``: against the nearer labelling of each sample); a scalar (NaN when no pixel is cloth)."""
    if not symmetric:
        return (pred - target).norm(dim=1)[mask].mean()
    return (pred - aligned_target(pred, target, mask)).norm(dim=1)[mask].mean()


def flipped_samples(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the samples whose predicted coordinates lie nearer the flipped labelling of the target."""
    def error(t):
        d = (pred - t).norm(dim=1)
        return torch.where(mask, d, 0.0).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1)

    return error(flip_canonical(target)) < error(target)


def aligned_target(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The target in the labelling each sample's prediction chose (see ``flip_canonical``)."""
    flip = flipped_samples(pred, target, mask)[:, None, None, None]
    return torch.where(flip, flip_canonical(target), target)


# -- 2. feature scattering and the volume network -------------------------------------------------
def voxel_indices(canonical: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """canonical (B, 3, ...) in [0, 1] -> flat voxel index (B, ...) int64 ((x G + y) G + z, clipped into
    the grid) and the offset inside the voxel (B, 3, ...) in [0, 1]."""
    scaled = canonical * size
    cell = scaled.detach().floor().clamp(0, size - 1)
    index = cell.long()
    flat = (index[:, 0] * size + index[:, 1]) * size + index[:, 2]
    return flat, scaled - cell


def scatter_to_volume(point_features: torch.Tensor, voxel_index: torch.Tensor, mask: torch.Tensor,
                      size: int) -> torch.Tensor:
    """Max-pool points into a (B, C, G, G, G) volume (G = ``size``); empty voxels are 0.

    point_features: (B, C, P) or per pixel (B, C, S, S); voxel_index: (B, P) / (B, S, S) int64 flat
    index (x G + y) G + z in [0, G^3); mask: (B, P) / (B, S, S) bool, the points that count."""
    b, c = point_features.shape[:2]
    cells = size ** 3
    features = point_features.reshape(b, c, -1)
    index = torch.where(mask.reshape(b, -1), voxel_index.reshape(b, -1), cells)  # masked-out -> spare voxel
    volume = features.new_zeros(b, c, cells + 1)
    volume.scatter_reduce_(2, index[:, None].expand(-1, c, -1), features, reduce="amax", include_self=False)
    return volume[:, :, :cells].reshape(b, c, size, size, size)


class VolumeNet(nn.Module):
    """Point MLP, scatter-max into the canonical grid, 3D UNet.

    forward(features (B, feature_dim, S, S) float32, canonical (B, 3, S, S) in [0, 1], observed
    (B, 3, S, S) normalised observation xyz, mask (B, S, S) bool) -> (B, unet_out, G, G, G) float32.
    Off the cloth, canonical and observed are ignored (NaN allowed). The point MLP ends in a ReLU, so
    an occupied voxel's features are >= those of an empty one (0)."""

    def __init__(self, config: PerceptionConfig):
        super().__init__()
        self.config = config
        p = config.point_feature_dim
        self.point_mlp = mlp(config.feature_dim + 6, p, p, 1, final_relu=True)
        self.unet = UNet3D(p, config.unet_out, config.unet_levels, config.unet_base)

    def point_features(self, features: torch.Tensor, canonical: torch.Tensor, observed: torch.Tensor,
                       mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, point_feature_dim, S, S) point features (0 off the cloth) and (B, S, S) flat voxel indices."""
        on_cloth = mask[:, None]
        canonical = torch.where(on_cloth, canonical, 0.5)
        observed = torch.where(on_cloth, observed, 0.0)
        index, offset = voxel_indices(canonical, self.config.volume_size)
        inputs = torch.cat([features, offset - 0.5, observed], dim=1).permute(0, 2, 3, 1)  # (B, S, S, F + 6)
        points = inputs.new_zeros(*inputs.shape[:3], self.config.point_feature_dim)
        points = points.index_put((mask,), self.point_mlp(inputs[mask]))  # the MLP only on cloth pixels
        return points.permute(0, 3, 1, 2), index

    def forward(self, features: torch.Tensor, canonical: torch.Tensor, observed: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        mask = mask.bool()
        points, index = self.point_features(features, canonical, observed, mask)
        return self.unet(scatter_to_volume(points, index, mask, self.config.volume_size))


# -- 3. implicit decoders --------------------------------------------------------------------------
def sample_volume(volume: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Trilinear features of volume (B, C, G, G, G) (indexed [x, y, z]) at queries (B, Q, 3) in
    [0, 1]^3 -> (B, Q, C). Exact voxel values at voxel centres (i + 0.5) / G; outside the centres'
    range the border voxels' values (``padding_mode="border"``).

    ``grid_sample`` reads grid[..., 0] along the last volume dimension (W), [..., 1] along H and
    [..., 2] along D, so the query is flipped to (z, y, x); with ``align_corners=False`` -1 and +1
    are the outer faces of the grid, so q in [0, 1] maps to 2 q - 1."""
    b, q, _ = queries.shape
    grid = (queries.flip(-1) * 2 - 1).reshape(b, q, 1, 1, 3).to(volume.dtype)
    sampled = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled.reshape(b, volume.shape[1], q).transpose(1, 2)


class ImplicitDecoder(nn.Module):
    """forward(volume (B, in_channels, G, G, G), queries (B, Q, 3) in [0, 1]^3) -> (B, Q, out_channels):
    an MLP (``layers`` hidden layers of ``hidden``) over [sampled volume features, query]."""

    def __init__(self, in_channels: int, out_channels: int, hidden: int, layers: int):
        super().__init__()
        self.mlp = mlp(in_channels + 3, hidden, out_channels, layers)

    def forward(self, volume: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([sample_volume(volume, queries), queries.to(volume.dtype)], dim=-1))


# -- the whole model -------------------------------------------------------------------------------
STAGES = (1, 2)  # 1: canonicalization; 2: volume and decoders on the frozen canonicalization


@dataclass(frozen=True, eq=False)
class PerceptionOutput:
    """logits (B, 3, bins, S, S), canonical (B, 3, S, S) (the coordinates the volume used), volume
    (B, unet_out, G, G, G), wnf (B, Q_wnf), flow (B, Q_flow, 3); all float32."""

    logits: torch.Tensor
    canonical: torch.Tensor
    volume: torch.Tensor
    wnf: torch.Tensor
    flow: torch.Tensor


class PerceptionModel(nn.Module):
    """The four networks: ``canonicalization``, ``volume``, ``wnf_decoder``, ``flow_decoder``."""

    def __init__(self, config: PerceptionConfig = CONFIGS["full"]):
        super().__init__()
        self.config = config
        self.canonicalization = CanonicalizationNet(config)
        self.volume = VolumeNet(config)
        self.wnf_decoder = ImplicitDecoder(config.unet_out, 1, config.decoder_hidden, config.decoder_layers)
        self.flow_decoder = ImplicitDecoder(config.unet_out, 3, config.decoder_hidden, config.decoder_layers)

    def stage_modules(self, stage: int) -> list[nn.Module]:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        return [self.canonicalization] if stage == 1 else [self.volume, self.wnf_decoder, self.flow_decoder]

    def parameters_of(self, stage: int) -> list[nn.Parameter]:
        """The parameters training stage ``stage`` optimises."""
        return [p for module in self.stage_modules(stage) for p in module.parameters()]

    def set_stage(self, stage: int) -> list[nn.Parameter]:
        """Let only stage ``stage``'s parameters require gradients (the rest frozen); returns them."""
        trained = {id(p) for p in self.parameters_of(stage)}
        for p in self.parameters():
            p.requires_grad_(id(p) in trained)
        return self.parameters_of(stage)

    def canonicalize(self, image: torch.Tensor) -> CanonicalizationOutput:
        """image (B, in_channels, S, S) -> logits (B, 3, bins, S, S) and features (B, feature_dim, S, S)."""
        return self.canonicalization(image)

    def encode(self, image: torch.Tensor, observed: torch.Tensor, mask: torch.Tensor,
               canonical: torch.Tensor | None = None) -> torch.Tensor:
        """The (B, unet_out, G, G, G) feature volume of image (B, in_channels, S, S), observed (B, 3, S, S),
        mask (B, S, S) bool, at ``canonical`` (B, 3, S, S) or, if None, the predicted expected coordinates."""
        return self._encode(image, observed, mask, canonical)[2]

    def _encode(self, image, observed, mask, canonical):
        out = self.canonicalize(image)
        if canonical is None:
            canonical = expected_coordinates(out.logits)
        return out.logits, canonical, self.volume(out.features, canonical, observed, mask)

    def winding_number(self, volume: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """volume (B, unet_out, G, G, G), queries (B, Q, 3) in [0, 1]^3 -> winding number (B, Q)."""
        return self.wnf_decoder(volume, queries)[..., 0]

    def flow(self, volume: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """volume (B, unet_out, G, G, G), queries (B, Q, 3) in [0, 1]^3 -> normalised observation xyz (B, Q, 3)."""
        return self.flow_decoder(volume, queries)

    def forward(self, image: torch.Tensor, observed: torch.Tensor, mask: torch.Tensor, wnf_queries: torch.Tensor,
                flow_queries: torch.Tensor, canonical: torch.Tensor | None = None) -> PerceptionOutput:
        """One pass for training: canonicalize, encode and decode both fields at their queries."""
        logits, canonical, volume = self._encode(image, observed, mask, canonical)
        return PerceptionOutput(logits=logits, canonical=canonical, volume=volume,
                                wnf=self.winding_number(volume, wnf_queries), flow=self.flow(volume, flow_queries))


# -- checkpoints -----------------------------------------------------------------------------------
RESERVED = ("config", "state_dict")


def _check_plain(value, where: str) -> None:
    """Only what ``torch.load(weights_only=True)`` reads back: tensors, plain numbers and strings, and
    lists, tuples and dicts of them (an optimizer's state_dict is one)."""
    scalars = (bool, int, float, str, type(None))
    if isinstance(value, (torch.Tensor, *scalars)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, scalars):
                raise ValueError(f"extra field {where!r}: a key of type {type(key).__name__}")
            _check_plain(item, f"{where}.{key}")
        return
    raise ValueError(f"extra field {where!r}: {type(value).__name__} is not a tensor or plain Python type")


def save_checkpoint(path, model: PerceptionModel, extra: dict | None = None) -> None:
    """Atomically write config, weights and ``extra`` (tensors and plain Python types): a hidden
    temporary file in the same directory, then ``os.replace``."""
    extra = dict(extra or {})
    for key in extra:
        if key in RESERVED:
            raise ValueError(f"extra field {key!r} is reserved for the checkpoint itself")
        _check_plain(extra[key], str(key))
    payload = {"config": asdict(model.config), "state_dict": model.state_dict(), **extra}
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(directory, f".{name}.{os.getpid()}.tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_checkpoint(path, device: str = "cpu") -> tuple[PerceptionModel, dict]:
    """Load with ``weights_only=True`` -> (model in eval mode on ``device``, the extra fields); a bad
    file or field fails with ValueError naming the file and the field."""
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as error:
        raise ValueError(f"{path}: cannot load the perception checkpoint: {str(error).splitlines()[0]}") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: a checkpoint is a dict with 'config' and 'state_dict', got {type(payload).__name__}")
    for field in RESERVED:
        if field not in payload:
            raise ValueError(f"{path}: checkpoint has no '{field}' field")
    raw = payload["config"]
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: field 'config' must be a dict, got {type(raw).__name__}")
    names = {f.name for f in fields(PerceptionConfig)}
    unknown, missing = sorted(set(map(str, raw)) - names), sorted(names - set(raw))
    if unknown or missing:
        problems = ([f"unknown field(s) {', '.join(map(repr, unknown))}"] if unknown else []) + \
                   ([f"missing field(s) {', '.join(map(repr, missing))}"] if missing else [])
        raise ValueError(f"{path}: field 'config' is invalid: {'; '.join(problems)}")
    try:
        config = PerceptionConfig(**raw)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: field 'config' is invalid: {error}") from None
    model = PerceptionModel(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as error:
        raise ValueError(f"{path}: field 'state_dict' does not match config {config}: {error}") from None
    extra = {key: value for key, value in payload.items() if key not in RESERVED}
    return model.to(device).eval(), extra
