"""Augmentation of segmentation training crops: random crop geometry, random-colour backgrounds,
colour, lighting, blur and noise (so the network does not learn the renderer's few settings)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    """Random changes of the training crops (uniform ranges unless stated).

    zoom: crop side relative to the image (below 1 zooms in); shift: crop centre offset as a
    fraction of the crop; rotation_deg; mirror_probability; background_probability: chance the
    rendered background is replaced by a random colour field; gain / gamma / saturation: per
    image lighting and colour; channel_gain: per colour channel; blur_probability with
    blur_sigma pixels; noise_std (0-1 units).
    """

    zoom: tuple[float, float] = (0.75, 1.35)
    shift: float = 0.12
    rotation_deg: float = 12.0
    mirror_probability: float = 0.5
    background_probability: float = 0.8
    gain: tuple[float, float] = (0.55, 1.45)
    gamma: tuple[float, float] = (0.7, 1.5)
    saturation: tuple[float, float] = (0.4, 1.5)
    channel_gain: tuple[float, float] = (0.85, 1.15)
    blur_probability: float = 0.3
    blur_sigma: tuple[float, float] = (0.4, 1.6)
    noise_std: tuple[float, float] = (0.0, 0.04)

    def validate(self) -> None:
        for name in ("zoom", "gain", "gamma", "saturation", "channel_gain", "blur_sigma", "noise_std"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"{name} must be an ordered non-negative range, got {(low, high)}")
        if self.zoom[0] <= 0 or self.gamma[0] <= 0:
            raise ValueError("zoom and gamma must be positive")
        for name in ("mirror_probability", "background_probability", "blur_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")


def _uniform(generator: torch.Generator, low: float, high: float, shape: tuple[int, ...]) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator)


def random_backgrounds(count: int, size: int, generator: torch.Generator) -> torch.Tensor:
    """(count, 3, size, size) random backgrounds: smooth colour fields of random coarseness plus
    fine value noise, in [0, 1]."""
    backgrounds = torch.empty(count, 3, size, size)
    for index in range(count):
        cells = int(torch.randint(2, 17, (1,), generator=generator))
        field_colours = torch.rand(1, 3, cells, cells, generator=generator)
        smooth = F.interpolate(field_colours, size=(size, size), mode="bicubic", align_corners=False)
        fine = torch.rand(1, 1, size // 4, size // 4, generator=generator)
        texture = F.interpolate(fine, size=(size, size), mode="bilinear", align_corners=False)
        backgrounds[index] = (smooth + _uniform(generator, 0.0, 0.3, ()) * (texture - 0.5))[0]
    return backgrounds.clamp(0.0, 1.0)


def _gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = max(1, int(math.ceil(2.5 * sigma)))
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = (kernel / kernel.sum()).to(images.dtype)
    channels = images.shape[1]
    horizontal = kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1)
    vertical = kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1)
    padded = F.pad(images, (radius, radius, radius, radius), mode="replicate")
    return F.conv2d(F.conv2d(padded, horizontal, groups=channels), vertical, groups=channels)


def augment_batch(rgb: np.ndarray, labels: np.ndarray, size: int, config: AugmentConfig,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Augmented network inputs from rendered images.

    Args:
        rgb: (N, H, W, 3) uint8; labels: (N, H, W) uint8 class ids.
        size: output side S.
    Returns:
        images (N, 3, S, S) float32 in [0, 1] and labels (N, S, S) int64.
    """
    count, height, width = labels.shape
    images = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 255.0
    label_maps = torch.from_numpy(np.ascontiguousarray(labels)).float()[:, None]
    zoom = _uniform(generator, *config.zoom, (count,))
    angle = torch.deg2rad(_uniform(generator, -config.rotation_deg, config.rotation_deg, (count,)))
    mirror = torch.where(torch.rand(count, generator=generator) < config.mirror_probability, -1.0, 1.0)
    shift = _uniform(generator, -config.shift, config.shift, (count, 2)) * zoom[:, None] * 2.0
    cosine, sine = torch.cos(angle) * zoom, torch.sin(angle) * zoom
    theta = torch.stack([torch.stack([cosine * mirror, -sine, shift[:, 0]], dim=1),
                         torch.stack([sine * mirror, cosine, shift[:, 1]], dim=1)], dim=1)
    # anti-alias before resampling when the crop shrinks the image
    reduction = min(height, width) / size
    if reduction >= 1.5:
        images = F.avg_pool2d(images, kernel_size=int(reduction))
    grid = F.affine_grid(theta, [count, 3, size, size], align_corners=False)
    images = F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)
    label_maps = F.grid_sample(label_maps, grid, mode="nearest", padding_mode="border", align_corners=False)
    target = label_maps[:, 0].round().long()

    replace = (torch.rand(count, generator=generator) < config.background_probability).view(-1, 1, 1, 1)
    background = (target == 0)[:, None] & replace
    images = torch.where(background, random_backgrounds(count, size, generator), images)

    gain = _uniform(generator, *config.gain, (count, 1, 1, 1))
    channel = _uniform(generator, *config.channel_gain, (count, 3, 1, 1))
    gamma = _uniform(generator, *config.gamma, (count, 1, 1, 1))
    saturation = _uniform(generator, *config.saturation, (count, 1, 1, 1))
    images = (images * gain * channel).clamp(0.0, 1.0) ** gamma
    grey = images.mean(dim=1, keepdim=True)
    images = grey + saturation * (images - grey)
    if float(torch.rand((), generator=generator)) < config.blur_probability:
        images = _gaussian_blur(images, float(_uniform(generator, *config.blur_sigma, ())))
    noise = _uniform(generator, *config.noise_std, (count, 1, 1, 1))
    images = images + noise * torch.randn(images.shape, generator=generator)
    return images.clamp(0.0, 1.0), target
