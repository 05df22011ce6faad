"""`cha train NAME`: training commands of the networks the method needs (trained here, on data this
project generates)."""
from __future__ import annotations

import importlib

TRAINERS: dict[str, tuple[str, str]] = {
    "dynamics": ("cha_core.dynamics.train", "dual-layer KNN graph cloth network, physics self-supervision"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in TRAINERS:
        print("usage: cha train NAME [options]\n\ntrainers:")
        for name, (_, help_text) in TRAINERS.items():
            print(f"  {name:<10} {help_text}")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module_name, _ = TRAINERS[argv[0]]
    return int(importlib.import_module(module_name).main(argv[1:]) or 0)
