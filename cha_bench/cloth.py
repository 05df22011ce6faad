"""`cha bench cloth`: the cloth stage's benchmarks, in two parts.

- `--part segmentation` (cha_bench.separation): Table V analogue, mIoU / mAcc of the
  garment labels for 1, 3, 5 keyframes and the time each takes;
- `--part recovery` (cha_bench.recovery): static recovery (wrinkle energy, distance
  to the rest template, time) and C = L × K edge collapse vs quadric decimation;
- `--part all` (default): both, one after the other.

Every other option goes to the part's own main (`cha bench cloth --part recovery --help`);
with `--part all` give no part-specific options.
"""
from __future__ import annotations

import argparse
import importlib

PARTS = {"segmentation": "cha_bench.separation", "recovery": "cha_bench.recovery"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench cloth", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, add_help=False)
    parser.add_argument("--part", choices=[*PARTS, "all"], default="all")
    args, rest = parser.parse_known_args(argv)
    if args.part == "all" and any(option in ("-h", "--help") for option in rest):
        parser.print_help()
        return 0
    if args.part == "all" and rest:
        parser.error(f"options {rest} need one --part")
    status = 0
    for part in PARTS if args.part == "all" else [args.part]:
        status = max(status, int(importlib.import_module(PARTS[part]).main(rest) or 0))
    return status
