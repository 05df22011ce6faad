"""`cha bench NAME`: benchmarks print tables and write PNG plots under out/bench/."""
from __future__ import annotations

from cha_ros.cli import dispatch

BENCHMARKS: dict[str, tuple[str, str]] = {
    "render": ("cha_core.render.bench", "renderer ms per frame per channel set and resolution"),
    "hps": ("cha_core.hps.evaluate", "image-based HPS: MPJPE (raw, Procrustes), PCK, yaw error, ms per frame"),
    "cloth": ("cha_core.cloth.bench", "cloth stage: segmentation mIoU/mAcc per keyframe count; recovery and L x K edge collapse vs quadric"),
    "physics": ("cha_core.physics_crosscheck.bench", "cloth solver sweep vs the reference and newton: eps_g, eps_c, ms/frame"),
    "effects": ("cha_core.effects.bench", "scene effects planner: time saved and error per effect"),
    "dynamics": ("cha_core.dynamics.bench", "cloth dynamics network vs baselines: Table I/VI, generalisation, speed, Pareto"),
    "latency": ("cha_ros.bench_latency", "graph latency at 30 Hz live input: per stage mean/p95, drops, serialization"),
    "fuzz": ("cha_bench.fuzz", "hostile messages to every node (own process): dropped, crashes, hangs, RSS"),
    "faults": ("cha_bench.faults", "SIGKILL each node of the streaming graph: respawn, time to the stream again"),
    "soak": ("cha_bench.soak", "live graph at 30 Hz for minutes: RSS per node, drop counters, drop rate (--minutes)"),
    "recon": ("cha_core.recon.bench", "canonical reconstruction: P2S/Chamfer/normal vs N frames, fusion, grid; s/subject"),
}


def main(argv: list[str]) -> int:
    return dispatch(BENCHMARKS, argv, "cha bench NAME [options]")
