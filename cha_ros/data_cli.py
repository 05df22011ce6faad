"""`cha data`: generate the synthetic sets (cha_core.data), their preview and the embedded demo bag.

    cha data demo     [--out bags/demo] [--avatar bags/demo_avatar.npz] [--seed S]
    cha data recon    [--subjects N] [--views N] [--poses N] [--resolution PX] [--seed S] [--out DIR]
    cha data seg      (same options)
    cha data dynamics [--sequences N] [--frames T] [--seed S] [--out DIR] [--simulator module:function]
    cha data preview  [--data DIR] [--subjects N] [--seed S] [--resolution PX] [--out DIR]

Sets go to DIR/<set>/ (default data/, git-ignored). Each run prints items, MB on disk,
seconds and seconds per item. preview draws the first subjects of DIR/recon when it exists,
otherwise it generates them in memory, and writes <out>/contact_sheet.png.
"""
from __future__ import annotations

import argparse
from pathlib import Path


from cha_core.data.frames import FRAME_CHANNELS
from cha_core.data.preview import write_contact_sheet
from cha_core.data.sets import (REPORT_HEADER, DynamicsConfig, FrameSetConfig, generate_dynamics,
                                generate_frame_set)
from cha_core.data.preview import preview_samples


def _frame_options(parser: argparse.ArgumentParser) -> None:
    defaults = FrameSetConfig()
    parser.add_argument("--subjects", type=int, default=defaults.subjects, help="subjects to generate")
    parser.add_argument("--views", type=int, default=defaults.views, help="orbit cameras per pose")
    parser.add_argument("--poses", type=int, default=defaults.poses, help="random clip poses besides the A-pose")
    parser.add_argument("--resolution", type=int, default=defaults.resolution, help="image width = height, px")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--out", type=Path, default=Path("data"), help="data directory")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cha data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    for name in FRAME_CHANNELS:
        _frame_options(commands.add_parser(name, help=f"generate the {name} set"))
    dynamics = commands.add_parser("dynamics", help="generate the dynamics set")
    defaults = DynamicsConfig()
    dynamics.add_argument("--sequences", type=int, default=defaults.sequences)
    dynamics.add_argument("--frames", type=int, default=defaults.frames, help="frames per sequence (at most)")
    dynamics.add_argument("--seed", type=int, default=defaults.seed)
    dynamics.add_argument("--out", type=Path, default=Path("data"), help="data directory")
    dynamics.add_argument("--simulator", default=None,
                          help="cloth simulator 'module:function' whose output is stored as ground truth")
    preview = commands.add_parser("preview", help="contact sheet PNG of subjects")
    preview.add_argument("--data", type=Path, default=Path("data"), help="data directory holding recon/")
    preview.add_argument("--subjects", type=int, default=4)
    preview.add_argument("--seed", type=int, default=0, help="seed of in-memory subjects")
    preview.add_argument("--resolution", type=int, default=256, help="resolution of in-memory subjects")
    preview.add_argument("--out", type=Path, default=Path("out/preview"))
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv and argv[0] == "demo":
        from cha_ros.demo_bag import main as demo_main

        return demo_main(argv[1:])
    arguments = _parser().parse_args(argv)
    if arguments.command == "preview":
        samples, titles = preview_samples(arguments.data, arguments.subjects, arguments.seed, arguments.resolution)
        path = write_contact_sheet(arguments.out / "contact_sheet.png", samples, titles)
        print(f"wrote {path} ({len(samples)} subjects)")
        return 0
    if arguments.command == "dynamics":
        report = generate_dynamics(DynamicsConfig(arguments.sequences, arguments.frames, arguments.seed,
                                                  simulator=arguments.simulator), arguments.out)
    else:
        report = generate_frame_set(arguments.command, FrameSetConfig(
            arguments.subjects, arguments.views, arguments.poses, arguments.resolution, arguments.seed),
            arguments.out)
    print(REPORT_HEADER)
    print(report.row())
    return 0
