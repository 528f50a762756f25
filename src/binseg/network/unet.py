"""The real-time default network for the CPU: a compact U-Net. (B, C, s, s) float32 -> (B, 2, s, s)
logits, s a multiple of 2**levels, C the input channels (1: the heights; 2: heights and slope).

Each level is two 3x3 conv + BatchNorm + ReLU blocks (optionally depthwise separable); the decoder
upsamples by nearest neighbour and concatenates the skip. The first block can run at half resolution
(``stem_stride=2``), which quarters the cost of the most expensive, full-resolution layers; the logits are
then upsampled bilinearly, which costs little accuracy on plate-like parts whose edges span several pixels.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _conv_block(in_channels: int, out_channels: int, separable: bool) -> nn.Sequential:
    if separable and in_channels > 1:
        layers = [nn.Conv2d(in_channels, in_channels, 3, padding=1, groups=in_channels, bias=False),
                  nn.Conv2d(in_channels, out_channels, 1, bias=False)]
    else:
        layers = [nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)]
    return nn.Sequential(*layers, nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """Compact U-Net.

    Parameters
    ----------
    base_channels : channels of the first level; level i has base_channels * 2**i.
    levels : number of resolution levels (levels - 1 poolings).
    separable : depthwise separable 3x3 convolutions (fewer multiply-adds; faster only at wide levels).
    stem_stride : 1, or 2 to run the network at half the frame resolution (a strided first conv).
    in_channels : C of the input (PreprocessConfig.input_channels).
    """

    def __init__(self, base_channels: int = 16, levels: int = 4, separable: bool = False, stem_stride: int = 1,
                 in_channels: int = 1):
        super().__init__()
        channels = [base_channels * 2 ** i for i in range(levels)]
        self.stem_stride = stem_stride
        self.stem = nn.Sequential(nn.Conv2d(in_channels, channels[0], 3, stride=stem_stride, padding=1, bias=False),
                                  nn.BatchNorm2d(channels[0]), nn.ReLU(inplace=True))
        self.down = nn.ModuleList()
        previous = channels[0]
        for index, width in enumerate(channels):
            first = _conv_block(previous, width, separable) if index else nn.Identity()
            self.down.append(nn.Sequential(first, _conv_block(width, width, separable)))
            previous = width
        self.up = nn.ModuleList(
            nn.Sequential(_conv_block(channels[i + 1] + channels[i], channels[i], separable),
                          _conv_block(channels[i], channels[i], separable))
            for i in reversed(range(levels - 1)))
        self.head = nn.Conv2d(channels[0], 2, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        x = self.stem(x)
        skips = []
        for index, block in enumerate(self.down):
            x = block(x if index == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = block(torch.cat([F.interpolate(x, scale_factor=2.0, mode="nearest"), skip], dim=1))
        logits = self.head(x)
        if self.stem_stride != 1:
            logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
        return logits


def build_unet(*, base_channels: int = 16, levels: int = 4, separable: bool = False, stem_stride: int = 1,
               in_channels: int = 1) -> UNet:
    return UNet(base_channels=base_channels, levels=levels, separable=separable, stem_stride=stem_stride,
                in_channels=in_channels)
