"""`cha train dynamics`: self-supervised training of the dual-layer cloth dynamics network
(cha_core.dynamics.train), or with --evaluate the held-out rollout table of a checkpoint
(cha_bench.dynamics.evaluate).

    cha train dynamics [--steps N] [--minutes M] [--resume] [--out out/train] ...
writes out/train/dynamics.pt (model, configs, data recipe, command, held-out evaluation data,
optimiser, history; resumable with --resume) and out/train/dynamics_loss.png.
    cha train dynamics --evaluate [--checkpoint PATH] [--eval-frames 90] [--reference-frames N]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cha_bench.dynamics.evaluate import evaluate_checkpoint
from cha_ros.train_cli import resume_state
from cha_core.config import config_from_dict
from cha_core.dynamics.features import FeatureConfig
from cha_core.dynamics.inference import Projection
from cha_core.dynamics.loss import DEFAULT_FRICTION_STIFFNESS
from cha_core.dynamics.model import LevelConfig, ModelConfig, parameter_count
from cha_core.dynamics.sequences import (DEFAULT_CLIPS, DEFAULT_GARMENTS, HELD_OUT_CLIPS, HELD_OUT_SEED_START,
                                         build_sequences, check_not_held_out, default_recipe, recipe_from_dicts,
                                         recipe_to_dicts)
from cha_core.dynamics.train import TrainConfig, Trainer, plot_history


def _parser() -> argparse.ArgumentParser:
    defaults, features, model = TrainConfig(), FeatureConfig(), ModelConfig()
    parser = argparse.ArgumentParser(prog="cha train dynamics", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="out/train", help="output folder (checkpoint, loss PNG)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint path (default OUT/dynamics.pt)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="total optimisation steps")
    parser.add_argument("--minutes", type=float, default=defaults.minutes, help="total training minutes")
    parser.add_argument("--coarse-fraction", type=float, default=defaults.coarse_fraction)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--rollout-frames", type=int, default=defaults.rollout_frames)
    parser.add_argument("--strain-limit-iterations", type=int, default=defaults.strain_limit_iterations,
                        help="strain limiting passes at the end of each training-rollout step (0: off; "
                             "also applies on --resume)")
    parser.add_argument("--friction-stiffness", type=float, default=defaults.friction_stiffness,
                        help="contact friction κ of the loss, 1/s² (0: frictionless body, as the shipped checkpoint; "
                             f"{DEFAULT_FRICTION_STIFFNESS:g} is the loss module's suggestion; also applies on --resume)")
    parser.add_argument("--sequences", type=int, default=21, help="training sequences to build")
    parser.add_argument("--frames", type=int, default=90, help="frames per sequence (at most)")
    parser.add_argument("--garments", default=",".join(DEFAULT_GARMENTS), help="comma-separated garment types")
    parser.add_argument("--clips", default=",".join(DEFAULT_CLIPS), help="comma-separated motion clips")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--k", type=int, default=features.k, help="KNN neighbours")
    parser.add_argument("--coarse-ratio", type=float, default=features.coarse_ratio)
    parser.add_argument("--coarse-latent", type=int, default=model.coarse.latent)
    parser.add_argument("--coarse-steps", type=int, default=model.coarse.steps)
    parser.add_argument("--fine-latent", type=int, default=model.fine.latent)
    parser.add_argument("--fine-steps", type=int, default=model.fine.steps)
    parser.add_argument("--rebuild-every", type=int, default=features.rebuild_every,
                        help="frames between KNN graph rebuilds")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--evaluate", action="store_true",
                        help="instead of training: roll the checkpoint out on the held-out clips and bodies "
                             "(network, network without projection, skinning; --reference adds the solver)")
    parser.add_argument("--eval-frames", type=int, default=90, help="frames per held-out rollout")
    parser.add_argument("--eval-garments", default="tshirt,pants,dress,tanktop")
    parser.add_argument("--eval-clips", default=",".join(HELD_OUT_CLIPS[:2]))
    parser.add_argument("--tether-slack", type=float, default=Projection().tether_slack,
                        help="with --evaluate: the projection's tether slack, m (0: no tether)")
    parser.add_argument("--reference-frames", type=int, default=0,
                        help="with --evaluate: also run the reference solver for this many frames (slow)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    checkpoint = Path(args.checkpoint) if args.checkpoint else out / "dynamics.pt"
    if args.evaluate:
        print(evaluate_checkpoint(checkpoint, args.eval_frames, tuple(args.eval_garments.split(",")),
                                  tuple(args.eval_clips.split(",")), args.reference_frames, not args.no_progress,
                                  args.tether_slack))
        return 0
    state = resume_state(checkpoint) if args.resume else None
    if args.resume and state is None:
        return 2
    if state is not None:
        recipe = recipe_from_dicts(state["recipe"])
        model_config = config_from_dict(ModelConfig, state["model_config"])
        feature_config = FeatureConfig(**state["feature_config"])
        train_config = replace(TrainConfig(**state["train_config"]), steps=args.steps, minutes=args.minutes,
                               strain_limit_iterations=args.strain_limit_iterations,
                               friction_stiffness=args.friction_stiffness)
    else:
        recipe = default_recipe(args.sequences, args.frames, args.seed, tuple(args.garments.split(",")),
                                tuple(args.clips.split(",")))
        check_not_held_out(recipe)
        model_config = ModelConfig(LevelConfig(args.coarse_latent, args.coarse_steps),
                                   LevelConfig(args.fine_latent, args.fine_steps))
        feature_config = replace(FeatureConfig(), k=args.k, coarse_ratio=args.coarse_ratio,
                                 rebuild_every=args.rebuild_every)
        train_config = TrainConfig(steps=args.steps, minutes=args.minutes, coarse_fraction=args.coarse_fraction,
                                   learning_rate=args.learning_rate, rollout_frames=args.rollout_frames,
                                   strain_limit_iterations=args.strain_limit_iterations,
                                   friction_stiffness=args.friction_stiffness, seed=args.seed)
    sequences = build_sequences(recipe, progress=not args.no_progress)
    command = "cha train dynamics " + " ".join(sys.argv[1:] if argv is None else argv)
    provenance = {"command": command if state is None else state.get("command", ""),
                  "resumed_with": [] if state is None else list(state.get("resumed_with", [])) + [command],
                  "held_out": {"clips": list(HELD_OUT_CLIPS), "subject_seeds_from": HELD_OUT_SEED_START}}
    trainer = Trainer(sequences, model_config, feature_config, train_config, recipe_to_dicts(recipe), provenance)
    if state is not None:
        trainer.restore(state)
    print(f"model: {parameter_count(trainer.model):,} parameters; {len(sequences)} sequences, "
          f"{sum(len(s.rest_vertices) for s in sequences) / len(sequences):.0f} garment vertices on average")
    trainer.run(progress=not args.no_progress, checkpoint=checkpoint)
    plot = plot_history(trainer.history, out / "dynamics_loss.png", trainer.stage_switch_step)
    recent = [entry.relative_loss for entry in trainer.history[-100:]]
    print(f"{trainer.step} steps, stage {trainer.stage}, {trainer.seconds / 60:.1f} min; recent mean relative "
          f"loss {np.mean(recent):+.4f} J/kg; checkpoint {checkpoint} "
          f"({checkpoint.stat().st_size / 1e6:.1f} MB); curve {plot}")
    return 0
