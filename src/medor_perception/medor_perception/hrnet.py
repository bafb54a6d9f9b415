"""HRNet backbone (Sun et al. 2019, HRNet-W32 layout) for the per-pixel canonicalization network.

Stem: two 3x3 stride-2 convolutions (input / 4). Stage 1: ``blocks`` bottleneck blocks at the stem
width (out 4 x stem). Each later stage adds one branch at half the resolution of the previous lowest
(a 3x3 stride-2 convolution from it) and runs ``modules[k]`` high-resolution modules: ``blocks`` basic
blocks per branch, then multi-resolution fusion (higher from lower: 1x1 convolution and bilinear
upsampling; lower from higher: a chain of 3x3 stride-2 convolutions), summed. The representation is
every branch upsampled to the highest branch's resolution and concatenated (HRNetV2): ``HRNet``
returns it at 1/4 of the input resolution; the heads on it (model.py: CanonicalizationNet) are
upsampled to the input size.

Any input size works (strided convolutions round up, every upsampling goes to an explicit size).

Normalisation is GroupNorm, not HRNet's BatchNorm: perception trains on batches of a few crops and
is fine-tuned on single observations; GroupNorm does not depend on the batch, has no running
statistics, and behaves the same in train and eval mode.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

NORM_GROUPS = 8  # GroupNorm groups: gcd(channels, 8), so any width works


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(channels, NORM_GROUPS), channels)


def conv_norm(inputs: int, outputs: int, kernel: int = 3, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(inputs, outputs, kernel, stride, kernel // 2, bias=False), group_norm(outputs)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def resize(x: torch.Tensor, size) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (1x1 projection when the width changes)."""

    def __init__(self, inputs: int, width: int):
        super().__init__()
        self.body = nn.Sequential(conv_norm(inputs, width), conv_norm(width, width, relu=False))
        self.shortcut = nn.Identity() if inputs == width else conv_norm(inputs, width, kernel=1, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 - 3x3 - 1x1 (x 4 width) residual block of HRNet's first stage."""

    expansion = 4

    def __init__(self, inputs: int, width: int):
        super().__init__()
        outputs = width * self.expansion
        self.body = nn.Sequential(conv_norm(inputs, width, kernel=1), conv_norm(width, width),
                                  conv_norm(width, outputs, kernel=1, relu=False))
        self.shortcut = nn.Identity() if inputs == outputs else conv_norm(inputs, outputs, kernel=1, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


class Transition(nn.Module):
    """From the branches of one stage to those of the next: the existing branches keep their
    resolution (3x3 convolution where the width changes), the new one is a 3x3 stride-2 convolution
    of the lowest-resolution input."""

    def __init__(self, in_widths: tuple[int, ...], out_widths: tuple[int, ...]):
        super().__init__()
        self.keep = nn.ModuleList(nn.Identity() if i == o else conv_norm(i, o) for i, o in zip(in_widths, out_widths))
        self.new = nn.ModuleList(conv_norm(in_widths[-1], o, stride=2) for o in out_widths[len(in_widths):])
        if len(self.new) > 1:
            raise ValueError("a transition adds one branch")

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        return [layer(x) for layer, x in zip(self.keep, xs)] + [layer(xs[-1]) for layer in self.new]


class HighResolutionModule(nn.Module):
    """Parallel branches of basic blocks, then each output the sum of all branches brought to its
    resolution and width, ReLU."""

    def __init__(self, widths: tuple[int, ...], blocks: int):
        super().__init__()
        self.branches = nn.ModuleList(nn.Sequential(*(BasicBlock(w, w) for _ in range(blocks))) for w in widths)
        self.fuse = nn.ModuleList()
        for i, wi in enumerate(widths):
            row = nn.ModuleList()
            for j, wj in enumerate(widths):
                if j == i:
                    row.append(nn.Identity())
                elif j > i:  # lower resolution -> 1x1, upsampled in forward
                    row.append(conv_norm(wj, wi, kernel=1, relu=False))
                else:  # higher resolution -> (i - j) 3x3 stride-2 convolutions
                    steps = [conv_norm(wj, wj, stride=2) for _ in range(i - j - 1)]
                    row.append(nn.Sequential(*steps, conv_norm(wj, wi, stride=2, relu=False)))
            self.fuse.append(row)

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        xs = [branch(x) for branch, x in zip(self.branches, xs)]
        if len(xs) == 1:
            return xs
        fused = []
        for i, row in enumerate(self.fuse):
            size = xs[i].shape[-2:]
            fused.append(F.relu(sum(resize(layer(x), size) for layer, x in zip(row, xs))))
        return fused


class HRNet(nn.Module):
    """image (B, in_channels, S, S) -> representation (B, sum(widths), ceil(S / 4), ceil(S / 4)).

    widths: branch widths (HRNet-W32: 32, 64, 128, 256); modules[k]: high-resolution modules of
    stage k + 2 (W32: 1, 4, 3; stage 1 is one module of ``blocks`` bottlenecks)."""

    def __init__(self, in_channels: int, stem_width: int, widths: tuple[int, ...], blocks: int,
                 modules: tuple[int, ...]):
        super().__init__()
        if len(modules) != len(widths) - 1:
            raise ValueError(f"HRNet: {len(widths)} branches need {len(widths) - 1} stage module counts, "
                             f"got {len(modules)}")
        self.stem = nn.Sequential(conv_norm(in_channels, stem_width, stride=2),
                                  conv_norm(stem_width, stem_width, stride=2))
        stage1_width = stem_width * Bottleneck.expansion
        self.stage1 = nn.Sequential(*(Bottleneck(stem_width if b == 0 else stage1_width, stem_width)
                                      for b in range(blocks)))
        self.transitions = nn.ModuleList()
        self.stages = nn.ModuleList()
        previous: tuple[int, ...] = (stage1_width,)
        for k, count in enumerate(modules):
            current = tuple(widths[:k + 2])
            self.transitions.append(Transition(previous, current))
            self.stages.append(nn.Sequential(*(HighResolutionModule(current, blocks) for _ in range(count))))
            previous = current
        if not modules:  # one branch: stage 1 then a transition to widths[0]
            self.transitions.append(Transition(previous, tuple(widths[:1])))
            self.stages.append(nn.Sequential())
        self.out_channels = sum(widths)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        xs = [self.stage1(self.stem(image))]
        for transition, stage in zip(self.transitions, self.stages):
            xs = stage(transition(xs))
        size = xs[0].shape[-2:]
        return torch.cat([resize(x, size) for x in xs], dim=1)
