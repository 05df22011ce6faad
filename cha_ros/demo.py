"""`cha demo`: the embedded default end to end.

Replays bags/demo through the whole pipeline (config/graph_demo.yaml): pass 1 selects the
keyframes and builds the avatar from them (reconstructor -> segmenter -> recovery; saved under
out/avatars), pass 2 animates it with the dynamics node (garments by the dynamics network and
the global optimisation, or --solver). --saved-avatar skips the building and animates the
saved avatar bags/demo_avatar.npz instead (config/graph_saved_avatar.yaml). Writes the rerun
recording out/demo.rrd and the session bag out/session, then prints the per-stage latency
table and, for a bag with ground truth (bags/demo has it), how far the avatar's garments are from
the true ones at rest and while animated (with --saved-avatar the avatar is the true subject
itself, so the animated distances are the garment dynamics' own error). With --serve the rerun web viewer is served on 127.0.0.1 and the graph keeps running
after the bag until Ctrl-C.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from cha_core.dynamics.runtime import SOLVERS
from cha_ros import launcher
from cha_ros.accuracy import avatar_accuracy
from cha_ros.latency import analyse_session

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha demo", description=__doc__.split("\n")[0])
    parser.add_argument("--bag", default=str(REPO / "bags/demo"), help="bag to replay")
    parser.add_argument("--out", type=Path, default=REPO / "out", help="output folder")
    parser.add_argument("--serve", action="store_true",
                        help="serve the rerun web viewer on 127.0.0.1:9090 and keep running until Ctrl-C")
    parser.add_argument("--timeout", type=float, default=600.0, help="stop the graph after this many seconds")
    parser.add_argument("--solver", choices=SOLVERS, help="garment solver of the dynamics node "
                        "(default: AnimatorConfig's, network+global)")
    parser.add_argument("--saved-avatar", action="store_true",
                        help="animate bags/demo_avatar.npz instead of building the avatar from the bag")
    parser.add_argument("--checkpoint", help="dynamics network checkpoint (default: the shipped one)")
    args = parser.parse_args(argv)
    if not Path(args.bag).is_dir():
        print(f"cha demo: bag {args.bag} not found (regenerate it with `cha data demo`)")
        return 2
    session = args.out / "session"
    shutil.rmtree(session, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = [f"recorder.output={session}", f"rerun_bridge.output={args.out / 'demo.rrd'}"]
    graph = REPO / ("config/graph_saved_avatar.yaml" if args.saved_avatar else "config/graph_demo.yaml")
    if not args.saved_avatar:
        overrides.append(f"avatar_store.save_dir={args.out / 'avatars'}")
    if args.serve:
        overrides += ["rerun_bridge.mode=serve", "bag_player.exit_on_end=false"]
    if args.solver:
        overrides.append(f"dynamics.solver={args.solver}")
    if args.checkpoint:
        overrides.append(f"dynamics.checkpoint={Path(args.checkpoint).resolve()}")
    launch_args = [str(graph), "--bag", args.bag, "--timeout", str(args.timeout)]
    for override in overrides:
        launch_args += ["--set", override]
    code = launcher.main(launch_args)
    if code != 0:
        return code
    print(f"\nrerun recording: {args.out / 'demo.rrd'} (open with: .venv/bin/rerun {args.out / 'demo.rrd'})")
    print(f"session bag: {session}")
    if not args.saved_avatar:
        print(f"built avatars: {args.out / 'avatars'}")
    print()
    print(analyse_session(session).table())
    accuracy = avatar_accuracy(session, args.bag)
    if accuracy is not None:
        print()
        print(accuracy.table())
    return 0
