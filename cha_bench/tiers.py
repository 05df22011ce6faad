"""`cha bench tiers`: what each quality tier of the live path costs in time and in accuracy.

The built demo avatar (bags/demo_avatar.npz, T-shirt + pants) animated by the dynamics node's
algorithm (GarmentAnimator, solver network+global) over the recorded body parameters of
bags/demo, once per tier held fixed (DeadlineConfig.fixed_tier), and by skinning for scale.
Per tier: animate() ms per frame (mean / p95, torch and garment threads as the node runs them),
ε_g: mean vertex distance to the best tier's garments, mm; ε_e: frame energy per kg (inertia +
StVK strain + bending + gravity, cha_core.metrics.energy) in the simulation frame (y up), J/kg;
strain p50 / p99 (principal stretch − 1, %); and the share of garment vertices inside the body.
The first frames (start and the profiling runs of the traced network) are left out of the ms.
Writes out/bench/tiers.png (ms against ε_g per tier).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_bench.common import REPO_ROOT, Column, format_table, saved_figure

WARMUP_FRAMES = 5


def demo_frames(frames: int):
    """(SmplxParams, stamp s) of the first `frames` recorded body parameters of bags/demo."""
    from cha_ros.bag import BagReader
    from cha_ros.conversions import body_params_from_msg, stamp_to_ns

    motion = []
    for _, type_name, _, raw in BagReader(REPO_ROOT / "bags/demo").messages(["/recorded/body_params"]):
        msg = BagReader.deserialize(type_name, raw)
        motion.append((body_params_from_msg(msg), stamp_to_ns(msg.header.stamp) * 1e-9))
    return motion[:frames]


def run_tier(avatar, motion, tier: str | None, garment_threads: int, batched: bool):
    """(T, V_all, 3) garments in the simulation frame, body (T, N, 3), animate() ms per frame."""
    from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator, rotation_to_y_up
    from cha_core.dynamics.tiers import DeadlineConfig

    config = AnimatorConfig(solver="skinning") if tier is None else AnimatorConfig(
        garment_threads=garment_threads, batch_garments=batched, deadline=DeadlineConfig(fixed_tier=tier))
    animator = GarmentAnimator(config)
    animator.set_avatar(avatar)
    rotation = rotation_to_y_up(config.up)
    garments, bodies, ms = [], [], []
    for params, stamp in motion:
        started = time.perf_counter()
        frame = animator.animate(params, stamp)
        ms.append(1e3 * (time.perf_counter() - started))
        garments.append([g.astype(np.float64) @ rotation.T for g in frame.garments])
        bodies.append(frame.body.astype(np.float64) @ rotation.T)
    return garments, bodies, np.array(ms[WARMUP_FRAMES:])


def measure(avatar, garments, bodies, reference, dt: float) -> tuple[float, float, float, float, float]:
    """(ε_g mm vs reference, ε_e J/kg, strain p50 %, strain p99 %, % vertices inside the body)."""
    from cha_core.metrics.energy import frame_energy
    from cha_core.metrics.penetration import signed_distances
    from cha_core.metrics.strain import principal_stretch
    from cha_core.physics import ClothParameters
    from cha_core.physics.topology import ClothTopology

    distance = [np.linalg.norm(np.concatenate(a) - np.concatenate(b), axis=1).mean()
                for a, b in zip(garments[WARMUP_FRAMES:], reference[WARMUP_FRAMES:])]
    energies, stretch, inside = [], [], []
    for index, garment in enumerate(avatar.garments):
        topology = ClothTopology.from_mesh(garment.mesh.vertices, garment.mesh.faces).to(torch.float64)
        params = ClothParameters.from_materials(garment.material(), torch.float64)
        mass = float(topology.vertex_masses(params.density).sum())
        for frame in range(max(2, WARMUP_FRAMES), len(garments)):
            x = [torch.as_tensor(garments[frame - lag][index])[None] for lag in (0, 1, 2)]
            energies.append(float(frame_energy(*x, topology, params, dt)[0]) / mass)
            stretch.append(principal_stretch(garments[frame][index], topology))
            inside.append(signed_distances(garments[frame][index], bodies[frame], avatar.body.faces) < 0.0)
    stretch, inside = np.concatenate(stretch), np.concatenate(inside)
    return (1e3 * float(np.mean(distance)), float(np.mean(energies)), 100.0 * float(np.percentile(stretch, 50)),
            100.0 * float(np.percentile(stretch, 99)), 100.0 * float(inside.mean()))


def plot(rows, path: Path) -> None:
    with saved_figure(path, dpi=120, figsize=(6, 4)) as (_, axis):
        for name, ms, _, error, *_ in rows:
            axis.scatter(ms, error)
            axis.annotate(name, (ms, error), textcoords="offset points", xytext=(4, 4))
        axis.set(xlabel="ms per frame (animate)", ylabel="ε_g vs the best tier, mm", title="live quality tiers")


def main(argv: list[str] | None = None) -> int:
    from cha_core.avatar.model import load_avatar
    from cha_core.dynamics.runtime import AnimatorConfig

    parser = argparse.ArgumentParser(prog="cha bench tiers", description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=120, help="frames of bags/demo's motion (<= 168)")
    parser.add_argument("--garment-threads", type=int, default=AnimatorConfig().garment_threads,
                        help="garments stepped at once (the dynamics node's garment_threads)")
    parser.add_argument("--batch", action=argparse.BooleanOptionalAction, default=AnimatorConfig().batch_garments,
                        help="one network call for both garments (the dynamics node's batch_garments)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench")
    args = parser.parse_args(argv)
    if args.frames <= 2 * WARMUP_FRAMES:
        parser.error(f"--frames must exceed {2 * WARMUP_FRAMES}")
    torch.set_num_threads(1)  # as the dynamics node (torch_threads: 1)
    avatar = load_avatar(REPO_ROOT / "bags/demo_avatar.npz")
    motion = demo_frames(args.frames)
    config = AnimatorConfig()
    tiers = list(config.deadline.tier_names) + [None]
    runs = {tier: run_tier(avatar, motion, tier, args.garment_threads, args.batch)
            for tier in tqdm(tiers, desc="tiers")}
    reference = runs[tiers[0]][0]
    rows = []
    for tier, fraction in zip(tiers, list(config.deadline.tier_fractions) + [0.0]):
        garments, bodies, ms = runs[tier]
        error, energy, p50, p99, inside = measure(avatar, garments, bodies, reference, config.frame_time_s)
        rows.append((tier or "skinning", float(np.mean(ms)), float(np.percentile(ms, 95)), error, energy, p50, p99,
                     inside, fraction))
    vertices = sum(len(g.mesh.vertices) for g in avatar.garments)
    print(f"\nquality tiers: demo avatar ({vertices} garment vertices), {len(motion)} frames of bags/demo, "
          f"garment_threads {args.garment_threads}{', batched' if args.batch else ''}, torch 1 thread "
          f"({time.strftime('%Y-%m-%d')}, "
          f"{Path('/proc/cpuinfo').read_text().count('processor')} cores)")
    print(format_table([Column("tier", 0, width=12, align="<"), Column("simulated", 8, ".3f", 9),
                        Column("ms mean", 1, ".1f", 8), Column("ms p95", 2, ".1f", 7),
                        Column(f"ε_g vs {tiers[0]} mm", 3, ".2f", 20), Column("ε_e J/kg", 4, ".3f", 9),
                        Column("strain p50 %", 5, ".2f", 12), Column("p99 %", 6, ".2f", 7),
                        Column("inside body %", 7, ".2f", 13)], rows))
    plot(rows, args.out / "tiers.png")
    print(f"\nplot: {args.out / 'tiers.png'}")
    return 0
