"""`cha bench faults`: SIGKILL each node of the running streaming graph in turn; respawn
brings it back.

The graph is config/graph_saved_avatar.yaml on bags/demo as `cha bench soak` runs it (looped,
restamped as a live camera), every node with `respawn: true`. For each node: the launcher's
restart after the kill; the new process's start (its first /diagnostics report; for
bag_player, which reports none, its first camera frame; the recorder has neither); the time
from that start to the next /avatar_frame (the goal is <= 2 s); the longest /avatar_frame gap
from the kill to SETTLE_S after that frame; and whether the latched /avatar came back (a new
latched avatar from the restarted store; the dynamics node streams again only once it has the
store's latched avatar).
"""
from __future__ import annotations

import argparse
import itertools
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from cha_bench.common import REPO_ROOT
from cha_bench.soak import LiveGraph, soak_graph

STREAM_GOAL_S = 2.0
FIRST_FRAME_TIMEOUT_S = 120.0
BACK_TIMEOUT_S = 60.0
SETTLE_S = 5.0
KILL_ORDER = ("dynamics", "avatar_store", "hps", "rerun_bridge", "recorder", "bag_player")


@dataclass
class KillReport:
    node: str
    respawn_s: float
    process_up_s: float | None
    frame_after_up_s: float | None
    longest_gap_s: float | None
    avatar_relatched: str


def faults_graph(seconds: float, work_dir: Path) -> dict:
    graph = soak_graph(seconds, work_dir)
    for node in graph["nodes"]:
        node.update(respawn=True, respawn_delay_s=0.0)
    return graph


def kill_and_watch(live: LiveGraph, name: str) -> KillReport:
    watcher, runner = live.watcher, live.runner
    starts = len(runner.start_times[name])
    avatars = len(watcher.avatar_times)
    killed_at = time.monotonic()
    os.killpg(runner.processes[name].pid, signal.SIGKILL)
    live.spin_until(lambda: len(runner.start_times[name]) > starts, BACK_TIMEOUT_S)
    restarted_at = runner.start_times[name][-1] if len(runner.start_times[name]) > starts else None
    up_at = None
    if name == "bag_player":  # no /diagnostics: up once camera frames flow again
        if restarted_at is not None and live.spin_until(lambda: watcher.last_image_time > restarted_at, BACK_TIMEOUT_S):
            up_at = watcher.last_image_time
    elif name != "recorder" and restarted_at is not None and live.spin_until(
            lambda: watcher.report_times.get(name, 0.0) > restarted_at, BACK_TIMEOUT_S):
        up_at = watcher.report_times[name]
    reference = up_at or restarted_at or killed_at
    live.spin_until(lambda: watcher.frame_times and watcher.frame_times[-1] > reference, BACK_TIMEOUT_S)
    frame_at = next((t for t in watcher.frame_times if t > reference), None)
    live.spin_until(lambda: False, SETTLE_S)
    around = [killed_at] + [t for t in watcher.frame_times if t >= killed_at] + [time.monotonic()]
    gaps = [b - a for a, b in itertools.pairwise(around)]
    relatched = "-"
    if name == "avatar_store":
        relatched = "yes" if len(watcher.avatar_times) > avatars else "NO"
    elif name == "dynamics":
        relatched = "yes" if frame_at is not None else "NO"
    return KillReport(name, (restarted_at or float("nan")) - killed_at,
                      None if up_at is None else up_at - restarted_at,
                      None if frame_at is None else frame_at - reference,
                      max(gaps) if gaps else None, relatched)


def table(reports: list[KillReport]) -> str:
    def cell(value):
        return f"{value:.2f}" if value is not None else "-"

    lines = [f"{'killed node':<15} {'respawn s':>9} {'process up s':>12} {'1st frame after up s':>20} "
             f"{'longest frame gap s':>19} {'/avatar back':>12}"]
    for r in reports:
        lines.append(f"{r.node:<15} {cell(r.respawn_s):>9} {cell(r.process_up_s):>12} {cell(r.frame_after_up_s):>20} "
                     f"{cell(r.longest_gap_s):>19} {r.avatar_relatched:>12}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench faults", description=__doc__.split("\n")[0])
    parser.add_argument("--nodes", nargs="*", default=list(KILL_ORDER), help="nodes to kill, in order")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench/faults")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = FIRST_FRAME_TIMEOUT_S + len(args.nodes) * (BACK_TIMEOUT_S + SETTLE_S)
    reports = []
    with LiveGraph(lambda work_dir: faults_graph(seconds, work_dir), args.out, seconds + 60) as live:
        if not live.spin_until(lambda: len(live.watcher.frame_times) > 30, FIRST_FRAME_TIMEOUT_S):
            print(f"no avatar frames within {FIRST_FRAME_TIMEOUT_S:.0f} s (logs: {args.out / 'logs'})")
            return 1
        for name in args.nodes:
            reports.append(kill_and_watch(live, name))
            print(table(reports[-1:]).splitlines()[1], flush=True)
    print(f"\n`cha bench faults` on {time.strftime('%Y-%m-%d')}, {os.cpu_count()} CPU cores: "
          "graph_saved_avatar.yaml, bags/demo looped live, every node respawn: true, SIGKILL one at a time")
    print(table(reports))
    ok = all(r.frame_after_up_s is not None and r.frame_after_up_s <= STREAM_GOAL_S and r.avatar_relatched != "NO"
             for r in reports)
    print(f"\nstream back within {STREAM_GOAL_S:.0f} s of the new process, latched avatars back: {'yes' if ok else 'NO'}")
    return 0 if ok else 1
