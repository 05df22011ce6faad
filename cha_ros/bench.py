"""`cha bench NAME`: benchmarks print tables and write PNG plots under out/bench/."""
from __future__ import annotations

import importlib

BENCHMARKS: dict[str, tuple[str, str]] = {
    "render": ("cha_core.render.bench", "renderer ms per frame per channel set and resolution"),
    "hps": ("cha_core.hps.evaluate", "image-based HPS: MPJPE (raw, Procrustes), PCK, yaw error, ms per frame"),
    "latency": ("cha_ros.bench_latency", "graph latency at 30 Hz live input: per stage mean/p95, drops, serialization"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHMARKS:
        print("usage: cha bench NAME [options]\n\nbenchmarks:")
        for name, (_, help_text) in BENCHMARKS.items():
            print(f"  {name:<10} {help_text}")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module_name, _ = BENCHMARKS[argv[0]]
    return int(importlib.import_module(module_name).main(argv[1:]) or 0)
