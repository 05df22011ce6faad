"""`cha data`: generate the synthetic sets and their preview.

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

import numpy as np

from cha_core.data.frames import FRAME_CHANNELS, render_subject, sample_poses
from cha_core.data.loaders import ReconDataset
from cha_core.data.preview import write_contact_sheet
from cha_core.data.sets import (REPORT_HEADER, DynamicsConfig, FrameSetConfig, generate_dynamics,
                                generate_frame_set, item_seed)
from cha_core.data.storage import INDEX_NAME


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


def preview_samples(data_dir: Path, subjects: int, seed: int, resolution: int) -> tuple[list[dict], list[str]]:
    """The first `subjects` recon items of data_dir/recon, or as many generated in memory."""
    recon_dir = data_dir / "recon"
    if (recon_dir / INDEX_NAME).is_file():
        dataset = ReconDataset(recon_dir)
        samples = [dataset[index] for index in range(min(subjects, len(dataset)))]
        return samples, [f"{s['meta']['subject_id']}\n{'+'.join(s['meta']['outfit'])}" for s in samples]
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.data.subjects import make_subject
    from cha_core.render import Renderer

    anny, samples, titles = AnnyBody(), [], []
    with Renderer() as renderer:
        for index in range(subjects):
            subject_seed = item_seed(seed, "recon", index)
            subject = make_subject(subject_seed, f"preview-{index}", anny=anny)
            rng = np.random.default_rng([subject_seed, 1])
            samples.append(render_subject(renderer, subject, sample_poses(rng, subject, 1), 2, resolution, rng,
                                          FRAME_CHANNELS["recon"]))
            titles.append(f"{subject.subject_id}\n{'+'.join(subject.meta['outfit'])}")
    return samples, titles


def main(argv: list[str] | None = None) -> int:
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
