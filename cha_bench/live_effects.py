"""`cha bench live-effects`: the effects planner in the live network path, measurements on vs off.

Animates the demo avatar (bags/demo_avatar.npz: T-shirt over pants) through a motion clip
(default deepmimic_walk, 30 fps, y up) with the shipped dynamics network
(cha_core/dynamics/weights/dynamics.pt) and GarmentAnimator (solver network+global by default),
once per run:

    always simulate        every effect forced on (the reference of the error columns)
    planner, blind         the planner without its measurements (plan_measurements off: no drape
                           deviation, no layer gaps, no camera), the network path before issue 15
    planner, full view     the planner with its measurements and a viewer camera that follows the
                           whole body (512², 40°, 3 m)
    planner, portrait      the same with a viewer that follows the head and shoulders (0.7 m): the
                           pants are out of view
    planner, pants tight   full view with tight_fit_m = 25 mm: the pants (21 mm max ease) count as
                           tight, so their drape deviation decides whether skin + projection carries them

Columns: wall and CPU ms per frame of animate() (CPU: time.process_time, all threads of this
process, so that other processes' load does not enter; the first frame, a restart from the skinned
pose, is left out); per effect how often it was skipped (garment-frames) and the animator's
estimate of the ms that saved (GarmentAnimator.effect_savings); ε mm: mean vertex distance to the
always-simulate run over garments and frames (in view: only garments the run's viewer sees).
Writes out/bench/live_effects/live_effects.png (ms per frame over time, error per run).
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cha_bench.common import REPO_ROOT
from cha_core.plotting import saved_figure
from cha_core.effects.config import EFFECTS, EffectsConfig

AVATAR = REPO_ROOT / "bags" / "demo_avatar.npz"
VIEW_MARGIN_PX = EffectsConfig().view_margin_px


@dataclass
class Run:
    """One animated run: garments per frame [[(V_g, 3)]], wall and CPU ms per frame, the
    viewer camera per frame (or None) and the animator's effect savings at the end."""

    name: str
    garments: list[list[np.ndarray]]
    wall_ms: list[float]
    cpu_ms: list[float]
    cameras: list
    savings: dict


def follow_camera(params, height_m: float, distance_m: float):
    """A 512² 40° pinhole camera in front of the body (+z side), aimed height_m above its pelvis."""
    from cha_core.render import orbit_camera

    return orbit_camera(np.asarray(params.transl, np.float64) + np.array([0.0, height_m, 0.0]), yaw=0.0,
                        distance=distance_m)


def animate_run(name: str, avatar, clip, frames: int, config, dynamics, viewer) -> Run:
    from tqdm import tqdm

    from cha_core.dynamics.runtime import GarmentAnimator

    animator = GarmentAnimator(config, dynamics)
    animator.set_avatar(avatar)
    garments, wall_ms, cpu_ms, cameras = [], [], [], []
    for index in tqdm(range(frames), desc=name, leave=False):
        params = clip.params(index)
        camera = None if viewer is None else follow_camera(params, *viewer)
        wall, cpu = time.perf_counter(), time.process_time()
        frame = animator.animate(params, index * config.frame_time_s, camera)
        if index:
            wall_ms.append(1e3 * (time.perf_counter() - wall))
            cpu_ms.append(1e3 * (time.process_time() - cpu))
        garments.append(frame.garments)
        cameras.append(camera)
    return Run(name, garments, wall_ms, cpu_ms, cameras, animator.effect_savings)


def error_mm(run: Run, reference: Run, in_view: bool) -> float:
    """Mean vertex distance (mm) to the reference over frames after the first and garments; in_view:
    only garments the run's viewer sees in the reference frame (NaN when it sees none)."""
    from cha_core.effects.analysis import view_fraction

    errors = []
    for garments, truths, camera in zip(run.garments[1:], reference.garments[1:], run.cameras[1:]):
        for garment, truth in zip(garments, truths):
            if in_view and camera is not None and view_fraction(camera, truth, VIEW_MARGIN_PX) == 0.0:
                continue
            errors.append(float(np.linalg.norm(garment - truth, axis=1).mean()))
    return 1e3 * float(np.mean(errors)) if errors else float("nan")


def print_table(runs: list[Run], reference: Run) -> list[dict]:
    rows = []
    header = (f"{'run':<22} {'wall ms':>8} {'CPU ms':>7} " + " ".join(f"{e[:11]:>11}" for e in EFFECTS)
              + f" {'saved ms/fr':>11} {'ε mm':>6} {'ε view mm':>9}")
    print(header)
    print("-" * len(header))
    for run in runs:
        frames = len(run.wall_ms)
        row = dict(run=run.name, wall=float(np.mean(run.wall_ms)), cpu=float(np.mean(run.cpu_ms)),
                   skipped={e: run.savings[e].skipped for e in EFFECTS},
                   saved=sum(s.saved_ms for s in run.savings.values()) / max(frames, 1),
                   error=error_mm(run, reference, False), view_error=error_mm(run, reference, True))
        rows.append(row)
        print(f"{run.name:<22} {row['wall']:8.1f} {row['cpu']:7.1f} "
              + " ".join(f"{row['skipped'][e]:>11d}" for e in EFFECTS)
              + f" {row['saved']:11.1f} {row['error']:6.2f} {row['view_error']:9.2f}")
    print(f"(skips are garment-frames out of {2 * len(reference.wall_ms)}; saved ms/fr: the animator's estimate, "
          f"per frame; ε: mean vertex distance to '{reference.name}')")
    return rows


def plot(runs: list[Run], rows: list[dict], path: Path) -> None:
    with saved_figure(path, 1, 2, figsize=(13, 4.5), gridspec_kw=dict(width_ratios=[3, 2])) as (figure, axes):
        time_axis, error_axis = axes
        for run in runs:
            time_axis.plot(np.arange(1, len(run.cpu_ms) + 1), run.cpu_ms, label=run.name, linewidth=1)
        time_axis.set_xlabel("frame")
        time_axis.set_ylabel("CPU ms per frame (animate)")
        time_axis.legend(fontsize=8)
        names = [row["run"] for row in rows]
        positions = np.arange(len(rows))
        error_axis.barh(positions - 0.2, [row["error"] for row in rows], 0.4, label="all garments")
        error_axis.barh(positions + 0.2, [row["view_error"] for row in rows], 0.4, label="garments in view")
        error_axis.set_yticks(positions, names, fontsize=8)
        error_axis.set_xlabel("mean vertex distance to always-simulate, mm")
        error_axis.legend(fontsize=8)
        figure.suptitle("effects planner in the live network path")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench live-effects", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=60, help="frames of the clip (default 60: 2 s)")
    parser.add_argument("--clip", default="deepmimic_walk", help="motion clip (`cha motion list`)")
    parser.add_argument("--solver", default="network+global", choices=("network", "network+global"))
    parser.add_argument("--out", type=Path, default=Path("out/bench/live_effects"))
    args = parser.parse_args(argv)
    if args.frames < 3:
        parser.error("--frames must be >= 3")
    os.environ.setdefault("ANNY_CACHE_DIR", str(REPO_ROOT / ".cache" / "anny"))
    import torch

    from cha_core.avatar import load_avatar
    from cha_core.dynamics.runtime import AnimatorConfig, load_dynamics
    from cha_core.dynamics.tiers import DeadlineConfig
    from cha_core.motion.library import load_clip

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    avatar = load_avatar(AVATAR)
    clip = load_clip(args.clip)
    frames = min(args.frames, clip.frame_count)
    base = AnimatorConfig(solver=args.solver, up=(0.0, 1.0, 0.0), deadline=DeadlineConfig(enabled=False))
    dynamics = load_dynamics(base.checkpoint, base.garment_threads)
    print(f"{avatar.avatar_id}: " + ", ".join(f"{g.name} {len(g.mesh.vertices)} vertices" for g in avatar.garments)
          + f"; {args.clip}, {frames} frames at 30 fps; solver {args.solver}; checkpoint {base.checkpoint}")
    always = EffectsConfig().with_force(**dict.fromkeys(EFFECTS, True))
    full_view, portrait = (0.0, 3.0), (0.5, 0.7)
    cases = [("always simulate", replace(base, effects=always), full_view),
             ("planner, blind", replace(base, plan_measurements=False), full_view),
             ("planner, full view", base, full_view),
             ("planner, portrait", base, portrait),
             ("planner, pants tight", replace(base, effects=EffectsConfig(tight_fit_m=0.025)), full_view)]
    runs = [animate_run(name, avatar, clip, frames, config, dynamics, viewer) for name, config, viewer in cases]
    rows = print_table(runs, runs[0])
    path = args.out / "live_effects.png"
    plot(runs, rows, path)
    print(f"wrote {path}")
    return 0
