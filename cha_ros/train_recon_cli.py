"""`cha train recon`: trains the reconstruction networks (cha_core.recon.train) on a `cha data recon`
set: stage "normal" (NormalNet), then stage "implicit" (the multi-frame implicit SDF with the
normal maps the trained NormalNet predicts).

    cha train recon --data data/recon_train/recon [--stage all|normal|implicit] [--resume] ...
writes OUT/recon_normal.pt, OUT/recon_implicit.pt (model, configs, data recipe, optimiser,
history; resumable) with a loss PNG beside each (OUT/recon_normal_loss.png, ...); --ship copies
the model part to cha_core/recon/weights/.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from cha_core.recon.dataset import PrepareConfig, SubjectCache, prepare_set
from cha_core.recon.model import ImplicitConfig, NormalNetConfig, load_normal_net
from cha_core.recon.reconstruct import WEIGHTS_DIR
from cha_core.recon.train import (ImplicitTrainer, NormalTrainer, TrainConfig, cache_source_config, data_command,
                                  plot_history, predict_normals)


def _parser() -> argparse.ArgumentParser:
    defaults, prepare, implicit = TrainConfig(), PrepareConfig(), ImplicitConfig()
    parser = argparse.ArgumentParser(prog="cha train recon", description=__doc__.split("\n")[0])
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


def _stage(trainer: NormalTrainer | ImplicitTrainer, checkpoint: Path, resume: bool, steps: int, minutes: float, progress: bool) -> None:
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
