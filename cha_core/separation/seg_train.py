"""Training of the segmentation network (`cha train seg`): class-balanced cross-entropy on
augmented crops, held-out subjects for validation, resumable checkpoints, loss plot."""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from cha_core.metrics.segmentation import confusion_matrix, segmentation_scores
from cha_core.plotting import loss_axes, plot_running_mean
from cha_core.render import SEMANTIC_CLASSES
from cha_core.separation.seg_augment import AugmentConfig, augment_batch
from cha_core.separation.seg_dataset import SegImages
from cha_core.separation.seg_model import CLASS_COUNT, SegmentationNet, SegmentationNetConfig, parameter_count
from cha_core.separation.segmentation import CHECKPOINT_VERSION, Segmenter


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
