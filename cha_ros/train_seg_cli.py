"""`cha train seg`: trains the clothing segmentation network (cha_core.separation.seg_train) on a
`cha data seg` set; writes OUT/segmentation.pt (resumable), OUT/segmentation_loss.png and, with
--ship, a slim checkpoint (weights, configs, data recipe, command, validation mIoU)."""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from cha_ros.train_cli import resume_state
from cha_core.render import SEMANTIC_CLASSES
from cha_core.separation.seg_dataset import load_seg_images, split_by_subject
from cha_core.separation.seg_augment import AugmentConfig
from cha_core.separation.seg_model import SegmentationNetConfig, parameter_count
from cha_core.separation.seg_train import SegTrainConfig, SegTrainer, plot_loss


def _parser() -> argparse.ArgumentParser:
    defaults, model = SegTrainConfig(), SegmentationNetConfig()
    parser = argparse.ArgumentParser(prog="cha train seg", description=__doc__.split("\n")[0])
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
    state = resume_state(checkpoint) if args.resume else None
    if args.resume and state is None:
        return 2
    if state is not None:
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
