"""2D clothing segmentation: a compact U-Net trained on the data engine's renders (`cha train seg`).

No package ships a garment-class segmentation model (ENVIRONMENT.md), so this one is trained
here on the `seg` set (cha_core.data.sets), whose label maps carry every SEMANTIC_CLASSES
class: background, skin, hair (a short-hair scalp cap: the synthetic bodies have no hair
geometry), upper garment, lower garment, dress, shoes (the feet: the bodies wear no shoe
geometry). The network therefore learns "scalp" and "feet" for hair and shoes.

Training crops the person with random scale, shift, rotation and mirror, replaces the rendered
background by random colour fields, and varies colour, lighting (gain, gamma), blur and noise,
so that the network does not learn the renderer's few background and light settings.

Inference (Segmenter.predict) crops a square box around the person (given, e.g. the projected
body mesh, or the whole image), runs the network at its input size and warps the class
probabilities back to the full image; pixels outside the crop are background.

    cha train seg --data data/seg [--minutes M] [--steps N] [--resume] [--ship PATH]
writes out/train/segmentation.pt (resumable), out/train/segmentation_loss.png and, with
--ship, a slim checkpoint (weights, configs, data recipe, command, validation mIoU).
"""
from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from cha_core.plotting import loss_axes, plot_running_mean
from cha_core.data import storage
from cha_core.render import SEMANTIC_CLASSES

CLASS_COUNT = len(SEMANTIC_CLASSES)
CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "segmentation.pt"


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


# ---------------------------------------------------------------------------------------------
# crops: square boxes <-> network input (torch affine grids, align_corners=False)


def projected_box(vertices: np.ndarray, camera) -> tuple[float, float, float, float] | None:
    """Pixel box (x0, y0, x1, y1) of the vertices (N, 3) that project in front of the camera (a
    cha_core.render Camera), the person box Segmenter.predict crops around; None if none does."""
    pixels, _ = camera.project(vertices)
    pixels = pixels[np.all(np.isfinite(pixels), axis=1)]
    if len(pixels) == 0:
        return None
    return (*pixels.min(axis=0), *pixels.max(axis=0))


def square_box(box: tuple[float, float, float, float] | None, width: int, height: int,
               margin: float = 1.0) -> tuple[float, float, float]:
    """(centre x, centre y, side) of the square crop around a pixel box (x0, y0, x1, y1),
    side = margin x its longer edge; None: the square around the whole image."""
    if box is None:
        return (width - 1) / 2.0, (height - 1) / 2.0, float(max(width, height))
    x0, y0, x1, y1 = (float(value) for value in box)
    if not all(math.isfinite(value) for value in (x0, y0, x1, y1)) or x1 < x0 or y1 < y0:
        raise ValueError(f"box must be finite (x0, y0, x1, y1) with x1 >= x0, y1 >= y0, got {box}")
    side = max(margin * max(x1 - x0, y1 - y0), 8.0)
    return 0.5 * (x0 + x1), 0.5 * (y0 + y1), side


def crop_theta(centre_x: float, centre_y: float, side: float, width: int, height: int) -> torch.Tensor:
    """(2, 3) affine_grid matrix from crop-normalised to image-normalised coordinates."""
    return torch.tensor([[side / width, 0.0, (2.0 * centre_x + 1.0) / width - 1.0],
                         [0.0, side / height, (2.0 * centre_y + 1.0) / height - 1.0]], dtype=torch.float32)


def uncrop_theta(centre_x: float, centre_y: float, side: float, width: int, height: int) -> torch.Tensor:
    """(2, 3) inverse of crop_theta: image-normalised to crop-normalised coordinates."""
    return torch.tensor([[width / side, 0.0, (width - 1.0 - 2.0 * centre_x) / side],
                         [0.0, height / side, (height - 1.0 - 2.0 * centre_y) / side]], dtype=torch.float32)


class Segmenter:
    """A trained SegmentationNet ready for inference (CPU, eval mode).

    Example:
        segmenter = Segmenter.load()                      # the shipped checkpoint
        probabilities = segmenter.predict(rgb, box=(x0, y0, x1, y1))   # (C, H, W) float32
    """

    def __init__(self, model: SegmentationNet, crop_margin: float = 1.15, mirror: bool = False,
                 metadata: dict | None = None):
        if not crop_margin >= 1.0:
            raise ValueError(f"crop_margin must be >= 1, got {crop_margin}")
        self.model = model.eval()
        self.crop_margin = crop_margin
        self.mirror = mirror
        self.metadata = metadata or {}

    @classmethod
    def load(cls, path: str | Path = DEFAULT_WEIGHTS, crop_margin: float = 1.15, mirror: bool = False) -> "Segmenter":
        """Segmenter of a `cha train seg` checkpoint; mirror: also segment the mirrored crop and
        average (test-time augmentation, twice the network time)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no segmentation checkpoint at {path} (train one with `cha train seg`)")
        state = torch.load(path, map_location="cpu", weights_only=False)
        model = SegmentationNet(SegmentationNetConfig(**state["model_config"]))
        model.load_state_dict(state["model"])
        return cls(model, crop_margin, mirror, {key: value for key, value in state.items() if key != "model"})

    @property
    def input_size(self) -> int:
        return self.model.config.input_size

    def predict(self, rgb: np.ndarray, box: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """Class probabilities of one image.

        Args:
            rgb: (H, W, 3) uint8 image.
            box: pixel box (x0, y0, x1, y1) around the person, or None for the whole image.
        Returns:
            (CLASS_COUNT, H, W) float32 probabilities (sum 1 per pixel; background outside the crop).
        """
        return self.predict_batch([rgb], [box])[0]

    def predict_batch(self, images: list[np.ndarray], boxes: list | None = None) -> list[np.ndarray]:
        """predict() for several images in one network pass."""
        boxes = [None] * len(images) if boxes is None else list(boxes)
        if len(boxes) != len(images):
            raise ValueError(f"got {len(images)} images and {len(boxes)} boxes")
        size = self.input_size
        crops, squares = [], []
        for rgb, box in zip(images, boxes):
            rgb = np.asarray(rgb)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
            height, width = rgb.shape[:2]
            square = square_box(box, width, height, self.crop_margin if box is not None else 1.0)
            image = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
            grid = F.affine_grid(crop_theta(*square, width, height)[None], [1, 3, size, size], align_corners=False)
            crops.append(F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False))
            squares.append(square)
        batch = torch.cat(crops)
        with torch.inference_mode():
            probabilities = torch.softmax(self.model(batch), dim=1)
            if self.mirror:
                mirrored = torch.softmax(self.model(batch.flip(-1)), dim=1).flip(-1)
                probabilities = 0.5 * (probabilities + mirrored)
        results = []
        for rgb, square, crop_probabilities in zip(images, squares, probabilities):
            height, width = rgb.shape[:2]
            grid = F.affine_grid(uncrop_theta(*square, width, height)[None], [1, CLASS_COUNT, height, width],
                                 align_corners=False)
            full = F.grid_sample(crop_probabilities[None], grid, mode="bilinear", padding_mode="zeros",
                                 align_corners=False)[0]
            full[0] += (1.0 - full.sum(dim=0)).clamp_min(0.0)  # outside the crop: background
            results.append(full.numpy().astype(np.float32))
        return results


# ---------------------------------------------------------------------------------------------
# data and augmentation


@dataclass
class SegImages:
    """All images of a seg set: rgb (N, H, W, 3) uint8, labels (N, H, W) uint8, subject (N,) int."""

    rgb: np.ndarray
    labels: np.ndarray
    subject: np.ndarray
    index: dict = field(default_factory=dict)

    def select(self, keep: np.ndarray) -> "SegImages":
        return SegImages(self.rgb[keep], self.labels[keep], self.subject[keep], self.index)


def load_seg_images(directory: str | Path, progress: bool = False) -> SegImages:
    """Every (pose, view) image of a `cha data seg` set directory, in memory."""
    directory = Path(directory)
    index = storage.read_index(directory, "seg")
    rgb, labels, subject = [], [], []
    for number, entry in enumerate(tqdm(index["items"], desc="load seg", unit="subject", disable=not progress)):
        arrays = storage.read_npz(directory / entry["file"])
        images = arrays["rgb"].reshape(-1, *arrays["rgb"].shape[-3:])
        rgb.append(images)
        labels.append(arrays["labels"].reshape(-1, *arrays["labels"].shape[-2:]))
        subject.append(np.full(len(images), number, np.int64))
    if not rgb:
        raise ValueError(f"{directory} holds no subjects")
    return SegImages(np.concatenate(rgb), np.concatenate(labels), np.concatenate(subject), index)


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


# ---------------------------------------------------------------------------------------------
# metrics


def confusion_matrix(predicted: np.ndarray, truth: np.ndarray, classes: int = CLASS_COUNT) -> np.ndarray:
    """(classes, classes) int64 counts, rows = truth, columns = prediction."""
    predicted, truth = np.asarray(predicted).ravel(), np.asarray(truth).ravel()
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} differ")
    return np.bincount(truth.astype(np.int64) * classes + predicted.astype(np.int64),
                       minlength=classes * classes).reshape(classes, classes)


def segmentation_scores(confusion: np.ndarray, include_background: bool = False) -> dict[str, float | list]:
    """mIoU and mAcc of a confusion matrix (rows truth).

    IoU per class over classes with a non-empty union, accuracy (recall) per class over classes
    present in the truth; background (class 0) is left out of both means unless asked for.
    Returns {"miou", "macc", "pixel_accuracy", "iou": per class (NaN where undefined), "acc"}.
    """
    confusion = np.asarray(confusion, np.float64)
    true_positive = np.diag(confusion)
    truth_count, predicted_count = confusion.sum(axis=1), confusion.sum(axis=0)
    union = truth_count + predicted_count - true_positive
    iou = np.divide(true_positive, union, out=np.full_like(union, np.nan), where=union > 0)
    accuracy = np.divide(true_positive, truth_count, out=np.full_like(union, np.nan), where=truth_count > 0)
    first = 0 if include_background else 1
    total = confusion.sum()
    return {"miou": float(np.nanmean(iou[first:])) if np.any(union[first:] > 0) else float("nan"),
            "macc": float(np.nanmean(accuracy[first:])) if np.any(truth_count[first:] > 0) else float("nan"),
            "pixel_accuracy": float(true_positive.sum() / total) if total > 0 else float("nan"),
            "iou": iou.tolist(), "acc": accuracy.tolist()}


# ---------------------------------------------------------------------------------------------
# training


@dataclass(frozen=True)
class SegTrainConfig:
    """Schedule: steps / minutes budgets (whichever ends first), batch images per step, Adam with a
    cosine decay from learning_rate to final_learning_rate over the budget; the last
    validation_subjects subjects of the set are held out."""

    steps: int = 6000
    minutes: float = 35.0
    batch: int = 8
    learning_rate: float = 3e-3
    final_learning_rate: float = 1e-4
    weight_decay: float = 1e-5
    checkpoint_every: int = 200
    validation_subjects: int = 4
    seed: int = 0

    def validate(self) -> None:
        if self.steps < 1 or not self.minutes > 0 or self.batch < 1:
            raise ValueError(f"need steps >= 1, minutes > 0, batch >= 1: {self}")
        if not 0 < self.final_learning_rate <= self.learning_rate or self.validation_subjects < 0:
            raise ValueError(f"need 0 < final_learning_rate <= learning_rate, validation_subjects >= 0: {self}")


def class_weights(labels: np.ndarray, power: float = 0.5) -> np.ndarray:
    """(CLASS_COUNT,) float32 cross-entropy weights (frequency^-power, mean 1 over present classes)."""
    counts = np.bincount(np.asarray(labels).ravel(), minlength=CLASS_COUNT).astype(np.float64)
    present = counts > 0
    weights = np.zeros(CLASS_COUNT)
    weights[present] = (counts[present] / counts.sum()) ** -power
    weights[present] /= weights[present].mean()
    weights[~present] = 1.0
    return weights.astype(np.float32)


class SegTrainer:
    """Trains a SegmentationNet on SegImages with augmentation and weighted cross-entropy."""

    def __init__(self, train: SegImages, validation: SegImages | None = None,
                 model_config: SegmentationNetConfig | None = None, train_config: SegTrainConfig | None = None,
                 augment_config: AugmentConfig | None = None, recipe: dict | None = None):
        if len(train.rgb) == 0:
            raise ValueError("no training images")
        self.train, self.validation = train, validation
        self.train_config = train_config or SegTrainConfig()
        self.train_config.validate()
        self.augment_config = augment_config or AugmentConfig()
        self.augment_config.validate()
        self.recipe = recipe or {}
        torch.manual_seed(self.train_config.seed)
        # channels-last convolutions run about twice as fast on the CPU
        self.model = SegmentationNet(model_config).to(memory_format=torch.channels_last)
        self.generator = torch.Generator().manual_seed(self.train_config.seed)
        self.weights = torch.from_numpy(class_weights(train.labels))
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=self.train_config.learning_rate,
                                           weight_decay=self.train_config.weight_decay)
        self.step, self.seconds = 0, 0.0
        self.history: list[dict] = []

    def learning_rate(self) -> float:
        config = self.train_config
        progress = min(1.0, max(self.step / config.steps, self.seconds / (60.0 * config.minutes)))
        return config.final_learning_rate + 0.5 * (config.learning_rate - config.final_learning_rate) * (
            1.0 + math.cos(math.pi * progress))

    def train_step(self) -> float:
        """One optimisation step on a random augmented batch; returns its loss."""
        self.model.train()
        chosen = torch.randint(len(self.train.rgb), (self.train_config.batch,), generator=self.generator).numpy()
        images, target = augment_batch(self.train.rgb[chosen], self.train.labels[chosen],
                                       self.model.config.input_size, self.augment_config, self.generator)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate()
        logits = self.model(images.contiguous(memory_format=torch.channels_last))
        loss = F.cross_entropy(logits, target, weight=self.weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step += 1
        value = float(loss.detach())
        self.history.append({"step": self.step, "loss": value})
        return value

    def evaluate(self, images: SegImages | None = None, limit: int = 64) -> dict:
        """Per-image network mIoU / mAcc on (up to `limit` evenly spaced) validation images, scored
        at the network resolution of the whole-image crop."""
        images = self.validation if images is None else images
        if images is None or len(images.rgb) == 0:
            return {}
        chosen = np.unique(np.linspace(0, len(images.rgb) - 1, min(limit, len(images.rgb))).round().astype(int))
        segmenter = Segmenter(self.model)
        confusion = np.zeros((CLASS_COUNT, CLASS_COUNT), np.int64)
        for start in range(0, len(chosen), 16):
            batch = chosen[start:start + 16]
            for probabilities, truth in zip(segmenter.predict_batch(list(images.rgb[batch])), images.labels[batch]):
                confusion += confusion_matrix(probabilities.argmax(axis=0), truth)
        scores = segmentation_scores(confusion)
        return {"step": self.step, "images": len(chosen), **scores}

    def run(self, steps: int | None = None, minutes: float | None = None, progress: bool = True,
            checkpoint: Path | None = None) -> None:
        steps = self.train_config.steps if steps is None else steps
        minutes = self.train_config.minutes if minutes is None else minutes
        bar = tqdm(total=steps, initial=min(self.step, steps), desc="train seg", unit="step", disable=not progress)
        recent: list[float] = []
        while self.step < steps and self.seconds < 60.0 * minutes:
            started = time.perf_counter()
            recent = (recent + [self.train_step()])[-50:]
            self.seconds += time.perf_counter() - started
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(recent):.3f}", lr=f"{self.learning_rate():.1e}")
            if checkpoint is not None and self.step % self.train_config.checkpoint_every == 0:
                self.save(checkpoint)
        bar.close()
        if checkpoint is not None:
            self.save(checkpoint)

    def checkpoint(self, slim: bool = False) -> dict:
        state = {"version": CHECKPOINT_VERSION, "model": self.model.state_dict(),
                 "model_config": asdict(self.model.config), "train_config": asdict(self.train_config),
                 "augment_config": asdict(self.augment_config), "recipe": self.recipe,
                 "classes": list(SEMANTIC_CLASSES), "step": self.step, "seconds": self.seconds,
                 "parameters": parameter_count(self.model)}
        if not slim:
            state |= {"optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                      "history": self.history}
        return state

    def save(self, path: str | Path, slim: bool = False, extra: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.checkpoint(slim) | (extra or {}), temporary)
        temporary.replace(path)
        return path

    def restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.step, self.seconds = int(state["step"]), float(state["seconds"])
        self.history = list(state["history"])


def plot_loss(history: list[dict], path: str | Path, validation: list[dict] | None = None) -> Path:
    """Training loss per step (and its running mean) as a PNG; validation mIoU on a second axis."""
    with loss_axes(path, "clothing segmentation training", "weighted cross-entropy", "upper left") as axis:
        plot_running_mean(axis, [entry["step"] for entry in history], [entry["loss"] for entry in history],
                          "loss", color="C0")
        axis.set_yscale("log")
        if validation:
            twin = axis.twinx()
            twin.plot([entry["step"] for entry in validation], [entry["miou"] for entry in validation], "o-",
                      color="C3", label="validation mIoU")
            twin.set_ylabel("validation mIoU (foreground classes)")
            twin.set_ylim(0.0, 1.0)
            twin.legend(loc="upper right")
    return Path(path)


def split_by_subject(images: SegImages, validation_subjects: int) -> tuple[SegImages, SegImages | None]:
    """(train, validation): the last `validation_subjects` subjects are held out."""
    subjects = np.unique(images.subject)
    if validation_subjects <= 0:
        return images, None
    if validation_subjects >= len(subjects):
        raise ValueError(f"cannot hold out {validation_subjects} of {len(subjects)} subjects")
    held_out = np.isin(images.subject, subjects[-validation_subjects:])
    return images.select(~held_out), images.select(held_out)


def _parser() -> argparse.ArgumentParser:
    defaults, model = SegTrainConfig(), SegmentationNetConfig()
    parser = argparse.ArgumentParser(prog="cha train seg", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/seg", help="`cha data seg` set directory")
    parser.add_argument("--out", default="out/train", help="output folder (checkpoint, loss PNG)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint path (default OUT/segmentation.pt)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    parser.add_argument("--ship", default=None, help="also write a slim inference checkpoint here")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="total optimisation steps")
    parser.add_argument("--minutes", type=float, default=defaults.minutes, help="total training minutes")
    parser.add_argument("--batch", type=int, default=defaults.batch)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--validation-subjects", type=int, default=defaults.validation_subjects)
    parser.add_argument("--input-size", type=int, default=model.input_size)
    parser.add_argument("--base-channels", type=int, default=model.base_channels)
    parser.add_argument("--levels", type=int, default=model.levels)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    checkpoint = Path(args.checkpoint) if args.checkpoint else out / "segmentation.pt"
    images = load_seg_images(args.data, progress=not args.no_progress)
    state = None
    if args.resume:
        if not checkpoint.exists():
            print(f"no checkpoint to resume at {checkpoint}")
            return 2
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        model_config = SegmentationNetConfig(**state["model_config"])
        train_config = SegTrainConfig(**(state["train_config"] | {"steps": args.steps, "minutes": args.minutes}))
        augment_config = AugmentConfig(**{key: tuple(value) if isinstance(value, list) else value
                                          for key, value in state["augment_config"].items()})
        recipe = state["recipe"]
    else:
        model_config = SegmentationNetConfig(args.input_size, args.base_channels, args.levels)
        train_config = SegTrainConfig(steps=args.steps, minutes=args.minutes, batch=args.batch,
                                      learning_rate=args.learning_rate,
                                      validation_subjects=args.validation_subjects, seed=args.seed)
        augment_config = AugmentConfig()
        recipe = {"data": str(args.data), "data_config": images.index.get("config", {}),
                  "data_command": "cha data seg " + " ".join(
                      f"--{key} {images.index['config'][key]}" for key in ("subjects", "views", "poses",
                                                                           "resolution", "seed"))
                                  + f" --out {Path(args.data).parent}",
                  "images": int(len(images.rgb))}
    recipe = recipe | {"train_command": "cha train seg " + shlex.join(argv)}
    train, validation = split_by_subject(images, train_config.validation_subjects)
    trainer = SegTrainer(train, validation, model_config, train_config, augment_config, recipe)
    if state is not None:
        trainer.restore(state)
    print(f"model: {parameter_count(trainer.model):,} parameters, input {model_config.input_size}²; "
          f"{len(train.rgb)} training images, {0 if validation is None else len(validation.rgb)} held out")
    trainer.run(progress=not args.no_progress, checkpoint=checkpoint)
    scores = trainer.evaluate()
    plot = plot_loss(trainer.history, out / "segmentation_loss.png", [scores] if scores else None)
    recent = [entry["loss"] for entry in trainer.history[-100:]]
    print(f"{trainer.step} steps, {trainer.seconds / 60:.1f} min; recent mean loss {np.mean(recent):.4f}; "
          f"checkpoint {checkpoint}; curve {plot}")
    if scores:
        print(f"held-out images ({scores['images']}): mIoU {100 * scores['miou']:.1f} %, "
              f"mAcc {100 * scores['macc']:.1f} %, pixel accuracy {100 * scores['pixel_accuracy']:.1f} %")
        for name, iou, accuracy in zip(SEMANTIC_CLASSES, scores["iou"], scores["acc"]):
            print(f"  {name:<14} IoU {100 * iou:5.1f} %  acc {100 * accuracy:5.1f} %")
    if args.ship:
        shipped = trainer.save(args.ship, slim=True, extra={"validation": scores})
        print(f"shipped {shipped} ({shipped.stat().st_size / 1e6:.2f} MB)")
    return 0
