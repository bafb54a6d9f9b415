"""3D UNet over the canonical feature volume (GarmentNets: pytorch-3dunet's UNet3D with GroupNorm).

``levels`` resolutions, ``base * 2**l`` feature maps at level l; each level is a double
(3x3x3 convolution, GroupNorm, ReLU); 2x max pooling down, nearest upsampling up with the skip
connection concatenated, and a 1x1x1 output convolution. GroupNorm for the same reason as the HRNet
(hrnet.py): small batches and single-observation fine-tuning.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from medor_perception.hrnet import NORM_GROUPS


def double_conv(inputs: int, outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in (inputs, outputs):
        layers += [nn.Conv3d(width, outputs, 3, padding=1, bias=False),
                   nn.GroupNorm(math.gcd(outputs, NORM_GROUPS), outputs), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class UNet3D(nn.Module):
    """volume (B, in_channels, G, G, G) -> (B, out_channels, G, G, G); G divisible by 2**(levels - 1)
    keeps every level aligned (other sizes work: the upsampling goes to the skip's size)."""

    def __init__(self, in_channels: int, out_channels: int, levels: int, base: int):
        super().__init__()
        widths = [base * 2 ** level for level in range(levels)]
        self.encoders = nn.ModuleList(double_conv(i, o) for i, o in zip([in_channels] + widths[:-1], widths))
        self.decoders = nn.ModuleList(double_conv(widths[level] + widths[level + 1], widths[level])
                                      for level in reversed(range(levels - 1)))
        self.output = nn.Conv3d(widths[0], out_channels, 1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        skips = []
        x = volume
        for level, encoder in enumerate(self.encoders):
            if level:
                x = F.max_pool3d(x, 2, ceil_mode=True)
            x = encoder(x)
            skips.append(x)
        for decoder, skip in zip(self.decoders, reversed(skips[:-1])):
            x = decoder(torch.cat([skip, F.interpolate(x, size=skip.shape[-3:], mode="nearest")], dim=1))
        return self.output(x)
