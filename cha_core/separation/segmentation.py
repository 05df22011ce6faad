"""2D clothing segmentation: a compact U-Net trained on the data engine's renders (`cha train seg`).

No package ships a garment-class segmentation model (ENVIRONMENT.md), so this one is trained
here on the `seg` set (cha_core.data.sets), whose label maps carry every SEMANTIC_CLASSES
class: background, skin, hair (a short-hair scalp cap: the synthetic bodies have no hair
geometry), upper garment, lower garment, dress, shoes (the feet: the bodies wear no shoe
geometry). The network therefore learns "scalp" and "feet" for hair and shoes.

The network is seg_model.SegmentationNet; training (seg_train, seg_augment, seg_dataset) crops
the person with random scale, shift, rotation and mirror, replaces the rendered background by
random colour fields, and varies colour, lighting (gain, gamma), blur and noise, so that the
network does not learn the renderer's few background and light settings.

Inference (Segmenter.predict) crops a square box around the person (given, e.g. the projected
body mesh, or the whole image), runs the network at its input size and warps the class
probabilities back to the full image; pixels outside the crop are background.

    cha train seg --data data/seg [--minutes M] [--steps N] [--resume] [--ship PATH]
writes out/train/segmentation.pt (resumable), out/train/segmentation_loss.png and, with
--ship, a slim checkpoint (weights, configs, data recipe, command, validation mIoU).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cha_core.separation.seg_model import CLASS_COUNT, SegmentationNet, SegmentationNetConfig

CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "segmentation.pt"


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


# ---------------------------------------------------------------------------------------------
# metrics


# ---------------------------------------------------------------------------------------------
# training


