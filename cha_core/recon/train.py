"""Training of the reconstruction networks: `cha train recon`.

Stage "normal": NormalNet on random crops of the recon set's frames (rgb + body prior ->
ground-truth camera-frame normals and silhouette), with augmentation (augment.py); loss L1 on
the normals inside the ground-truth silhouette + binary cross-entropy of the silhouette.

Stage "implicit": ImplicitReconstructor on random keyframe subsets (1..max_frames frames of one
subject, mixing poses and views) with the normal maps the trained NormalNet predicts for them
(ground truth when no NormalNet is given). Loss per step (Eq. 5-7): L1 between the canonical
SDF and the posed-space ground truth of one of the chosen frames' poses (in cm), the Eikonal
term (|grad| - 1)^2 on all query points, and L1 between the normalised SDF gradient and the
canonical surface normal at outer-surface samples.

    cha train recon --data data/recon_train/recon [--stage all|normal|implicit] [--resume] ...
writes OUT/recon_normal.pt, OUT/recon_implicit.pt (model, configs, data recipe, optimiser,
history; resumable) with a loss PNG beside each (OUT/recon_normal_loss.png, ...); --ship copies
the model part to cha_core/recon/weights/.
"""
from __future__ import annotations

import abc
import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as functional
from tqdm import tqdm

from cha_core.plotting import loss_axes, plot_running_mean
from cha_core.recon.augment import AugmentConfig, augment
from cha_core.recon.dataset import PrepareConfig, SubjectCache, prepare_set
from cha_core.recon.model import (CHECKPOINT_VERSION, ImplicitConfig, ImplicitReconstructor, NormalNet,
                                  NormalNetConfig, body_sdf_feature, load_normal_net)
from cha_core.recon.reconstruct import WEIGHTS_DIR
from cha_core.recon.skinning import BodySkinWeights


@dataclass(frozen=True)
class TrainConfig:
    """Schedule of one stage. steps / minutes: budgets (whichever ends first)."""

    steps: int = 3000
    minutes: float = 15.0
    learning_rate: float = 1e-3
    batch: int = 8
    points: int = 1024
    surface_points: int = 256
    max_frames: int = 5
    crop: int = 64
    eikonal_weight: float = 0.1
    normal_weight: float = 0.5
    checkpoint_every: int = 200
    seed: int = 0

    def validate(self) -> None:
        if self.steps < 1 or not self.minutes > 0 or not self.learning_rate > 0:
            raise ValueError(f"need steps >= 1, minutes > 0, learning_rate > 0: {self}")
        if min(self.batch, self.points, self.surface_points, self.max_frames) < 1 or self.crop < 8:
            raise ValueError(f"need batch, points, surface_points, max_frames >= 1 and crop >= 8: {self}")


@dataclass
class HistoryEntry:
    step: int
    loss: float
    parts: dict


class _StageTrainer(abc.ABC):
    """Shared loop: steps, time budget, checkpoints, history; a stage defines losses()."""

    name = ""

    def __init__(self, model: torch.nn.Module, config: TrainConfig, recipe: dict):
        config.validate()
        self.model, self.config, self.recipe = model, config, recipe
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
        self.step, self.seconds = 0, 0.0
        self.history: list[HistoryEntry] = []

    @abc.abstractmethod
    def losses(self) -> dict[str, torch.Tensor]:
        """The named loss terms of one training batch (summed for the step)."""

    def train_step(self) -> HistoryEntry:
        parts = self.losses()
        loss = sum(parts.values())
        entry = HistoryEntry(self.step, float(loss.item()), {key: float(value.item()) for key, value in parts.items()})
        self.optimizer.zero_grad(set_to_none=True)
        if math.isfinite(entry.loss):
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.optimizer.step()
        self.step += 1
        self.history.append(entry)
        return entry

    def run(self, steps: int | None = None, minutes: float | None = None, progress: bool = True,
            checkpoint: Path | None = None) -> None:
        steps = self.config.steps if steps is None else steps
        minutes = self.config.minutes if minutes is None else minutes
        bar = tqdm(total=steps, initial=min(self.step, steps), desc=f"train recon {self.name}", unit="step",
                   disable=not progress)
        while self.step < steps and self.seconds < 60.0 * minutes:
            started = time.perf_counter()
            entry = self.train_step()
            self.seconds += time.perf_counter() - started
            bar.update(1)
            bar.set_postfix(loss=f"{entry.loss:.4f}")
            if checkpoint is not None and self.step % self.config.checkpoint_every == 0:
                self.save(checkpoint)
        bar.close()
        if checkpoint is not None:
            self.save(checkpoint)

    def model_state(self) -> dict:
        return {"version": CHECKPOINT_VERSION, "kind": self.name, "model": self.model.state_dict(),
                "model_config": asdict(self.model.config), "recipe": self.recipe,
                "step": self.step, "seconds": self.seconds}

    def checkpoint(self) -> dict:
        return {**self.model_state(), "train_config": asdict(self.config),
                "optimizer": self.optimizer.state_dict(), "rng": self.rng.bit_generator.state,
                "generator": self.generator.get_state(), "history": [asdict(entry) for entry in self.history]}

    def save(self, path: str | Path, model_only: bool = False) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.model_state() if model_only else self.checkpoint(), temporary)
        temporary.replace(path)
        return path

    def restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.seconds = int(state["step"]), float(state["seconds"])
        self.rng.bit_generator.state = state["rng"]
        self.generator.set_state(state["generator"])
        self.history = [HistoryEntry(**entry) for entry in state["history"]]

    def recent_loss(self, window: int = 50) -> float:
        return float(np.mean([entry.loss for entry in self.history[-window:]]))


class NormalTrainer(_StageTrainer):
    """Trains a NormalNet on the frames of cached subjects."""

    name = "normal"

    def __init__(self, cache: SubjectCache, model_config: NormalNetConfig = NormalNetConfig(),
                 config: TrainConfig = TrainConfig(), augment_config: AugmentConfig = AugmentConfig(),
                 recipe: dict | None = None):
        augment_config.validate()
        super().__init__(NormalNet(model_config), config, recipe or {})
        self.cache, self.augment_config = cache, augment_config

    def batch(self) -> dict[str, torch.Tensor]:
        subjects = self.rng.integers(len(self.cache), size=self.config.batch)
        frames = [self.cache.keyframes(int(s), [int(self.rng.integers(self.cache.frame_count(int(s))))])
                  for s in subjects]
        raw = {"rgb": torch.cat([f.rgb for f in frames]), "body_normal": torch.cat([f.body_normal for f in frames]),
               "body_depth": torch.cat([f.body_depth for f in frames]),
               "normal": torch.cat([f.normal[:, :3] for f in frames]),
               "mask": torch.cat([f.normal[:, 3:] for f in frames])}
        augmented = augment(raw, self.generator, self.augment_config)
        size = raw["rgb"].shape[-1]
        crop = min(self.config.crop, size)
        # the network is fully convolutional: random crops train it at a quarter of the cost
        corners = self.rng.integers(0, size - crop + 1, size=(self.config.batch, 2))
        return {key: torch.stack([value[i, :, top:top + crop, left:left + crop]
                                  for i, (top, left) in enumerate(corners)]) for key, value in augmented.items()}

    def losses(self, batch: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        batch = self.batch() if batch is None else batch
        output = self.model(batch["rgb"], batch["body_normal"], batch["body_depth"])
        mask = batch["mask"]
        normal_error = ((output[:, :3] - batch["normal"]).abs().sum(dim=1, keepdim=True) * mask).sum()
        normal_loss = normal_error / mask.sum().clamp_min(1.0)
        silhouette = functional.binary_cross_entropy_with_logits(output[:, 3:], mask)
        return {"normal_l1": normal_loss, "silhouette_bce": silhouette}

    def evaluation_loss(self, subject: int = 0) -> float:
        """Loss on every frame of one subject, without augmentation; no parameter changes."""
        frames = self.cache.keyframes(subject, list(range(self.cache.frame_count(subject))))
        batch = {"rgb": frames.rgb, "body_normal": frames.body_normal, "body_depth": frames.body_depth,
                 "normal": frames.normal[:, :3], "mask": frames.normal[:, 3:]}
        with torch.no_grad():
            return float(sum(self.losses(batch).values()))


class ImplicitTrainer(_StageTrainer):
    """Trains an ImplicitReconstructor on keyframe subsets of cached subjects.

    predicted: per subject (P*V, h, w, 4) NormalNet outputs (None: ground-truth normals).
    """

    name = "implicit"

    def __init__(self, cache: SubjectCache, model_config: ImplicitConfig = ImplicitConfig(),
                 config: TrainConfig = TrainConfig(), predicted: list[np.ndarray] | None = None,
                 recipe: dict | None = None):
        super().__init__(ImplicitReconstructor(model_config), config, recipe or {})
        self.cache, self.predicted = cache, predicted
        self.query_weights = []
        for arrays in cache.subjects:
            skin = BodySkinWeights(arrays["body_vertices"], arrays["skin_bones"], arrays["skin_weights"],
                                   arrays["skinning"].shape[1])
            self.query_weights.append(torch.from_numpy(skin.query(arrays["queries"]).astype(np.float32)))

    def _draw(self, subject: int, frames: list[int], pose: int, index: np.ndarray, surface: int) -> tuple:
        """(keyframes, points, weights, closest, sign, target sdf of `pose`, surface count, surface
        normals) for query indices `index` whose first `surface` entries are surface samples."""
        arrays = self.cache.subjects[subject]
        keyframes = self.cache.keyframes(subject, frames, None if self.predicted is None else self.predicted[subject])
        return (keyframes, torch.from_numpy(arrays["queries"][index]), self.query_weights[subject][index],
                torch.from_numpy(arrays["body_closest"][index]),
                torch.from_numpy(np.sign(arrays["body_sdf"][index])), torch.from_numpy(arrays["sdf"][pose, index]),
                surface, torch.from_numpy(arrays["surface_normals"][index[:surface]]))

    def sample(self) -> tuple:
        """A random draw: one subject, 1..max_frames of its frames, one of their poses as the
        supervision, surface_points + points query points."""
        config = self.config
        subject = int(self.rng.integers(len(self.cache)))
        arrays = self.cache.subjects[subject]
        count = int(self.rng.integers(1, config.max_frames + 1))
        frames = self.rng.choice(self.cache.frame_count(subject), size=count, replace=False).tolist()
        pose = int(frames[int(self.rng.integers(count))] // arrays["rgb"].shape[1])
        surface_count = len(arrays["surface_normals"])
        surface = self.rng.choice(surface_count, size=min(config.surface_points, surface_count), replace=False)
        others = self.rng.choice(np.arange(surface_count, len(arrays["queries"])), size=config.points, replace=False)
        return self._draw(subject, frames, pose, np.concatenate([surface, others]), len(surface))

    def losses(self) -> dict[str, torch.Tensor]:
        return self._losses(*self.sample())

    def evaluation_loss(self, subject: int = 0, frames: int = 3, seed: int = 1234) -> float:
        """Loss over all query points of one subject seen by `frames` fixed keyframes (drawn from
        `seed`), supervised by the first keyframe's pose; no parameter changes."""
        arrays = self.cache.subjects[subject]
        count = min(frames, self.cache.frame_count(subject))
        chosen = np.random.default_rng(seed).choice(self.cache.frame_count(subject), size=count, replace=False).tolist()
        sample = self._draw(subject, chosen, chosen[0] // arrays["rgb"].shape[1], np.arange(len(arrays["queries"])),
                            len(arrays["surface_normals"]))
        return float(sum(value.detach() for value in self._losses(*sample).values()))

    def _losses(self, keyframes, points, weights, closest, sign, target, surface, normals) -> dict[str, torch.Tensor]:
        points = points.clone().requires_grad_(True)
        sdf = self.model(points, weights, body_sdf_feature(points, closest, sign), keyframes)
        gradient = torch.autograd.grad(sdf.sum(), points, create_graph=True)[0]
        sdf_loss = (sdf - target).abs().mean() / 0.01
        eikonal = ((gradient.norm(dim=-1) - 1.0) ** 2).mean()
        predicted_normal = functional.normalize(gradient[:surface], dim=-1, eps=1e-6)
        normal = (predicted_normal - normals).abs().sum(dim=-1).mean()
        return {"sdf_l1_cm": sdf_loss, "eikonal": self.config.eikonal_weight * eikonal,
                "normal_l1": self.config.normal_weight * normal}


def predict_normals(model: NormalNet, cache: SubjectCache, batch: int = 16, progress: bool = True) -> list[np.ndarray]:
    """NormalNet.predict for every frame of every cached subject: per subject (P*V, h, w, 4) float16."""
    model.eval()
    results = []
    with torch.no_grad():
        for subject in tqdm(range(len(cache)), desc="predict normals", unit="subject", disable=not progress):
            count = cache.frame_count(subject)
            outputs = []
            for first in range(0, count, batch):
                frames = cache.keyframes(subject, list(range(first, min(first + batch, count))))
                outputs.append(model.predict(frames).permute(0, 2, 3, 1).numpy().astype(np.float16))
            results.append(np.concatenate(outputs))
    model.train()
    return results


def plot_history(history: list[HistoryEntry], path: str | Path, title: str) -> Path:
    """Loss curve PNG: every loss part per step (running mean) and the total."""
    steps = [entry.step for entry in history]
    series = {"total": [entry.loss for entry in history]}
    for key in (history[0].parts if history else {}):
        series[key] = [entry.parts[key] for entry in history]
    with loss_axes(path, title, "loss") as axis:
        for key, values in series.items():
            plot_running_mean(axis, steps, values, key, max_window=50, raw=False,
                              linewidth=1.4 if key == "total" else 0.9)
        axis.set_yscale("log")
    return Path(path)


def _parser() -> argparse.ArgumentParser:
    defaults, prepare, implicit = TrainConfig(), PrepareConfig(), ImplicitConfig()
    parser = argparse.ArgumentParser(prog="cha train recon", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/recon_train/recon", help="recon set (cha data recon) to train on")
    parser.add_argument("--stage", choices=("all", "normal", "implicit"), default="all")
    parser.add_argument("--out", default="out/train", help="output folder (checkpoints, loss PNGs)")
    parser.add_argument("--resume", action="store_true", help="continue each stage from its checkpoint")
    parser.add_argument("--normal-steps", type=int, default=defaults.steps)
    parser.add_argument("--normal-minutes", type=float, default=defaults.minutes)
    parser.add_argument("--implicit-steps", type=int, default=defaults.steps)
    parser.add_argument("--implicit-minutes", type=float, default=defaults.minutes)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--batch", type=int, default=defaults.batch, help="normal stage: images per step")
    parser.add_argument("--crop", type=int, default=defaults.crop, help="normal stage: random crop size, px")
    parser.add_argument("--points", type=int, default=defaults.points, help="implicit stage: query points per step")
    parser.add_argument("--max-frames", type=int, default=defaults.max_frames)
    parser.add_argument("--fusion", choices=("attention", "average"), default=implicit.fusion)
    parser.add_argument("--image-size", type=int, default=prepare.image_size, help="working resolution, px")
    parser.add_argument("--normal-width", type=int, default=NormalNetConfig().width)
    parser.add_argument("--normal-net", default=None,
                        help="implicit stage: NormalNet checkpoint (default OUT/recon_normal.pt; 'none': ground truth)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--ship", action="store_true", help="copy the trained models to cha_core/recon/weights/")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _stage(trainer: _StageTrainer, checkpoint: Path, resume: bool, steps: int, minutes: float, progress: bool) -> None:
    if resume and checkpoint.exists():
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        trainer.restore(state)
    trainer.run(steps, minutes, progress=progress, checkpoint=checkpoint)
    plot = plot_history(trainer.history, checkpoint.with_name(f"{checkpoint.stem}_loss.png"),
                        f"{checkpoint.stem} network")
    first = float(np.mean([entry.loss for entry in trainer.history[:50]]))
    print(f"{trainer.name}: {trainer.step} steps, {trainer.seconds / 60:.1f} min; loss first 50 {first:.4f} -> "
          f"last 50 {trainer.recent_loss():.4f}; checkpoint {checkpoint}; curve {plot}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    progress = not args.no_progress
    prepare = replace(PrepareConfig(), image_size=args.image_size, seed=args.seed)
    cache = SubjectCache(prepare_set(args.data, prepare, progress=progress))
    base = TrainConfig(learning_rate=args.learning_rate, batch=args.batch, crop=args.crop, points=args.points,
                       max_frames=args.max_frames, seed=args.seed)
    recipe = {"command": "cha train recon " + shlex.join(argv), "data": str(args.data),
              "data_command": data_command(cache_source_config(cache)["source"], Path(args.data)),
              "data_config": cache_source_config(cache), "prepare": asdict(prepare), "subjects": len(cache)}
    normal_checkpoint = out / "recon_normal.pt"
    if args.stage in ("all", "normal"):
        trainer = NormalTrainer(cache, NormalNetConfig(width=args.normal_width),
                                replace(base, steps=args.normal_steps, minutes=args.normal_minutes), recipe=recipe)
        _stage(trainer, normal_checkpoint, args.resume, args.normal_steps, args.normal_minutes, progress)
        if args.ship:
            trainer.save(WEIGHTS_DIR / "normal_net.pt", model_only=True)
    if args.stage in ("all", "implicit"):
        normal_path = Path(args.normal_net) if args.normal_net and args.normal_net != "none" else normal_checkpoint
        predicted = None
        if args.normal_net != "none":
            predicted = predict_normals(load_normal_net(normal_path), cache, progress=progress)
        name = "recon_implicit.pt" if args.fusion == "attention" else f"recon_implicit_{args.fusion}.pt"
        trainer = ImplicitTrainer(cache, replace(ImplicitConfig(), fusion=args.fusion),
                                  replace(base, steps=args.implicit_steps, minutes=args.implicit_minutes),
                                  predicted,
                                  recipe={**recipe, "normal_net": None if predicted is None else str(normal_path)})
        _stage(trainer, out / name, args.resume, args.implicit_steps, args.implicit_minutes, progress)
        if args.ship:
            trainer.save(WEIGHTS_DIR / name.replace("recon_", ""), model_only=True)
    return 0


def data_command(source: dict, recon_dir: Path) -> str:
    """The `cha data recon` command that generates a recon set with this index config."""
    return (f"cha data recon --subjects {source['subjects']} --views {source['views']} --poses {source['poses']} "
            f"--resolution {source['resolution']} --seed {source['seed']} --out {recon_dir.parent}")


def cache_source_config(cache: SubjectCache) -> dict:
    return json.loads((cache.directory / "cache.json").read_text())
