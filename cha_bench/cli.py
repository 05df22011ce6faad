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
    "live-effects": ("cha_bench.live_effects", "effects planner in the live network path: skips, ms, error vs always simulating"),
    "dynamics": ("cha_bench.dynamics.bench", "cloth dynamics network vs baselines: Table I/VI, generalisation, speed, Pareto"),
    "tiers": ("cha_bench.tiers", "live quality tiers: ms per frame against eps_g/eps_e/strain vs the best tier"),
    "latency": ("cha_bench.latency", "graph latency at 30 Hz live input (demo bag or --video; --graph saved|build): "
                "per stage mean/p95, CPU ms per node, network/bridged/dropped frames, serialization"),
    "recon": ("cha_bench.recon.bench", "canonical reconstruction: P2S/Chamfer/normal vs N frames, fusion, grid; s/subject"),
    "fuzz": ("cha_bench.fuzz", "hostile messages to every node (own process): dropped, crashes, hangs, RSS"),
    "faults": ("cha_bench.faults", "SIGKILL each node of the streaming graph: respawn, time to the stream again"),
    "soak": ("cha_bench.soak", "live graph at 30 Hz for minutes: RSS per node, drop counters, drop rate (--minutes)"),
    "real": ("cha_bench.real", "real green-screen video: silhouette/garment IoU of the posed avatar; synthetic shape error"),
    "stream": ("cha_bench.stream", "compact avatar stream: bytes/frame, Mbit/s, garment/body error, encode/decode ms "
               "per coding choice; --hosts: two network namespaces, impaired link"),
    "viewer": ("cha_bench.viewer", "rerun viewer of a session bag: .rrd and bag MB per minute (raw vs JPEG images), "
               "headless screenshot"),
}


def main(argv: list[str]) -> int:
    return dispatch(BENCHMARKS, argv, "cha bench NAME [options]")
