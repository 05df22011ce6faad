"""`cha bench NAME`: benchmarks print tables and write PNG plots under out/bench/."""
from __future__ import annotations

from cha_ros.cli import dispatch

BENCHMARKS: dict[str, tuple[str, str]] = {
    "render": ("cha_bench.render", "renderer ms per frame per channel set and resolution"),
    "hps": ("cha_bench.hps", "image-based HPS: MPJPE (raw, Procrustes), PCK, yaw error, ms per frame"),
    "cloth": ("cha_bench.cloth", "cloth stage: segmentation mIoU/mAcc per keyframe count; recovery and L x K edge collapse vs quadric"),
    "physics": ("cha_bench.physics.bench", "cloth solver sweep vs the reference and newton: eps_g, eps_c, ms/frame"),
    "friction": ("cha_bench.friction", "reference solver drift from the skinned garment with and without Coulomb friction"),
    "effects": ("cha_bench.effects", "scene effects planner: time saved and error per effect"),
    "dynamics": ("cha_bench.dynamics.bench", "cloth dynamics network vs baselines: Table I/VI, generalisation, speed, Pareto"),
    "latency": ("cha_bench.latency", "graph latency at 30 Hz live input: per stage mean/p95, drops, serialization"),
    "recon": ("cha_bench.recon.bench", "canonical reconstruction: P2S/Chamfer/normal vs N frames, fusion, grid; s/subject"),
}


def main(argv: list[str]) -> int:
    return dispatch(BENCHMARKS, argv, "cha bench NAME [options]")
