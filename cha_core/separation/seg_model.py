"""The clothing segmentation network: a compact U-Net over SEMANTIC_CLASSES (cha_core.render)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cha_core.render import SEMANTIC_CLASSES

CLASS_COUNT = len(SEMANTIC_CLASSES)


@dataclass(frozen=True)
class SegmentationNetConfig:
    """U-Net size: input_size x input_size RGB, `levels` resolutions, base_channels doubling per level."""

    input_size: int = 128
    base_channels: int = 16
    levels: int = 4

    def validate(self) -> None:
        if self.levels < 2 or self.base_channels < 4:
            raise ValueError(f"need levels >= 2 and base_channels >= 4: {self}")
        if self.input_size < 16 or self.input_size % (2 ** (self.levels - 1)):
            raise ValueError(f"input_size must be >= 16 and divisible by 2^(levels-1): {self}")


def _conv_block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True))


class SegmentationNet(nn.Module):
    """Small U-Net: (N, 3, S, S) RGB in [0, 1] -> (N, CLASS_COUNT, S, S) logits."""

    def __init__(self, config: SegmentationNetConfig | None = None):
        super().__init__()
        self.config = config or SegmentationNetConfig()
        self.config.validate()
        channels = [self.config.base_channels * 2 ** level for level in range(self.config.levels)]
        self.encoder = nn.ModuleList(
            [_conv_block(3 if level == 0 else channels[level - 1], channels[level])
             for level in range(self.config.levels)])
        self.decoder = nn.ModuleList(
            [_conv_block(channels[level + 1] + channels[level], channels[level])
             for level in reversed(range(self.config.levels - 1))])
        self.head = nn.Conv2d(channels[0], CLASS_COUNT, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, S, S), got {tuple(images.shape)}")
        features = images - 0.5
        skips = []
        for level, block in enumerate(self.encoder):
            if level > 0:
                features = F.max_pool2d(features, 2)
            features = block(features)
            skips.append(features)
        for block, skip in zip(self.decoder, reversed(skips[:-1])):
            features = F.interpolate(features, size=skip.shape[-2:], mode="nearest")
            features = block(torch.cat([features, skip], dim=1))
        return self.head(features)


def parameter_count(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())
