"""`cha motion`: the real motion clips (cha_core.motion.library) retargeted to SMPL-X body parameters.

    cha motion list     clips with duration, frames and peak joint speed
    cha motion errors   retargeting error of every clip on the default anny body (cha_bench.motion)
"""
from __future__ import annotations

import argparse
import sys

from cha_bench.motion import print_retarget_errors
from cha_core.motion.library import CMU_DIRECTORY, summarize_clips
from cha_core.motion.retarget import OUTPUT_FPS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha motion", description="real motion clips retargeted to SMPL-X")
    commands = parser.add_subparsers(dest="command", required=True)
    listing = commands.add_parser("list", help="list clips with duration, frames and peak joint speed")
    listing.add_argument("--fps", type=float, default=OUTPUT_FPS, help="output frame rate (Hz)")
    errors = commands.add_parser("errors", help="retargeting error of every clip on the default anny body")
    errors.add_argument("--fps", type=float, default=OUTPUT_FPS, help="output frame rate (Hz)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "list":
        summaries = summarize_clips(args.fps)
        if not summaries:
            print("no clips found", file=sys.stderr)
            return 1
        print(f"{'clip':<26} {'duration s':>10} {'frames':>7} {'peak m/s':>9} {'load ms':>8}")
        for summary in summaries:
            print(f"{summary.name:<26} {summary.duration_s:>10.2f} {summary.frames:>7d} "
                  f"{summary.peak_speed_m_s:>9.2f} {summary.load_ms:>8.1f}")
    if args.command == "errors":
        print_retarget_errors(args.fps)
    if not CMU_DIRECTORY.is_dir():
        print(f"(CMU clips skipped: {CMU_DIRECTORY} is absent)", file=sys.stderr)
    return 0
