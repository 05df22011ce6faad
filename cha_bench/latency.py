"""`cha bench latency`: a node graph under live 30 Hz input, measured end to end.

Input: bags/demo looped by the bag player as a live camera would (restamped to wall time, no
sim time; hps replays the bag's recorded body parameters), or with --video a video file played
by the `camera` node (cha_ros.video_source: wall stamps, looped; hps runs MediaPipe, the graph's
`when: estimated_body` branch), for --seconds. Graph (--graph): `saved` streams the saved
avatar (config/graph_saved_avatar.yaml); `build` is the whole graph (config/graph_demo.yaml),
which builds the avatar from the stream while streaming. The recorder logs receive times.

Prints per stage the wall latency (mean / p95), each node process's CPU ms per camera image
(psutil user + system time over the window from the first to the last recorded image, divided
by the images in it) and the machine's load average; images in / animated by the network /
bridged / dropped; with --graph build, when the avatar arrived and the output frame rate before
and after; the serialization cost of each message type. Writes a plot of end-to-end latency
(and the quality tier, from each frame's `tier: NAME` effect) over time under out/bench/.
"""
from __future__ import annotations

import argparse
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from cha_bench.common import REPO_ROOT, SHARED_DATA, Column, format_table, missing_data, saved_figure
from cha_bench.live_graphs import GRAPHS, live_graph
from cha_bench.soak import LiveGraph
from cha_ros.latency import LatencyReport, analyse_session

REAL_VIDEO = SHARED_DATA / "real_video/female-3-casual.mp4"
CPU_SAMPLE_S = 0.5


@dataclass
class CpuSample:
    """Each live node process's CPU time at wall time wall_ns: name -> (pid, user + system s)."""

    wall_ns: int
    cpu_s: dict[str, tuple[int, float]]
    load_1min: float


def cpu_sample(processes: dict) -> CpuSample:
    import psutil

    cpu_s = {}
    for name, process in list(processes.items()):
        try:
            times = psutil.Process(process.pid).cpu_times()
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        cpu_s[name] = (process.pid, times.user + times.system + times.children_user + times.children_system)
    return CpuSample(time.time_ns(), cpu_s, os.getloadavg()[0])


def cpu_per_frame(samples: list[CpuSample], report: LatencyReport) -> tuple[list[tuple], list[CpuSample]]:
    """Rows (node, pid, CPU ms per image, % of one core) over the samples taken between the first
    and the last recorded image, and those samples; a node restarted in between has no row."""
    arrivals = report.image_arrivals_ns
    inside = [s for s in samples if len(arrivals) and arrivals[0] <= s.wall_ns <= arrivals[-1]]
    if len(inside) < 2:
        return [], inside
    first, last = inside[0], inside[-1]
    images = int(np.count_nonzero((arrivals >= first.wall_ns) & (arrivals <= last.wall_ns)))
    wall_s = (last.wall_ns - first.wall_ns) * 1e-9
    rows = []
    for name, (pid, end_s) in last.cpu_s.items():
        start = first.cpu_s.get(name)
        if start is None or start[0] != pid or images == 0:
            continue
        used_s = end_s - start[1]
        rows.append((name, pid, 1e3 * used_s / images, 100.0 * used_s / wall_s))
    return sorted(rows, key=lambda row: -row[2]), inside


def serialization_costs(session: Path, repeats: int = 50) -> list[tuple[str, int, float, float]]:
    """(type, bytes, serialize ms, deserialize ms) for the first message of each recorded type."""
    from rclpy.serialization import deserialize_message, serialize_message

    from cha_ros.bag import BagReader
    from cha_ros.conversions import get_message

    samples = {}
    for _, type_name, _, raw in BagReader(session).messages():
        samples.setdefault(type_name, bytes(raw))
    rows = []
    for type_name, raw in sorted(samples.items()):
        cls = get_message(type_name)
        start = time.perf_counter()
        for _ in range(repeats):
            msg = deserialize_message(raw, cls)
        deserialize_ms = (time.perf_counter() - start) * 1e3 / repeats
        start = time.perf_counter()
        for _ in range(repeats):
            serialize_message(msg)
        serialize_ms = (time.perf_counter() - start) * 1e3 / repeats
        rows.append((type_name, len(raw), serialize_ms, deserialize_ms))
    return rows


def plot(report: LatencyReport, path: Path) -> None:
    """End-to-end latency over time (network / bridged frames; the tier on a second axis where the
    frames name one) and the distribution of each stage's latency."""
    timeline = report.timeline
    with saved_figure(path, 1, 2, dpi=120, figsize=(13, 4.5)) as (_, axes):
        for kind, chosen in (("animated by the network", timeline.network), ("bridged", ~timeline.network)):
            axes[0].plot(timeline.t_s[chosen], timeline.end_to_end_ms[chosen], ".", markersize=3, label=kind)
        for index, arrival in enumerate(t for t in report.avatar_arrivals_s if t >= 0):
            axes[0].axvline(arrival, color="grey", linestyle=":", label=None if index else "avatar arrived")
        axes[0].set(xlabel="s after the first image", ylabel="end-to-end ms", title="camera -> avatar frame latency")
        axes[0].legend(loc="upper left", fontsize=8)
        named = [i for i, tier in enumerate(timeline.tiers) if tier is not None]
        if named:
            names = list(dict.fromkeys(timeline.tiers[i] for i in named))
            tier_axis = axes[0].twinx()
            tier_axis.step(timeline.t_s[named], [names.index(timeline.tiers[i]) for i in named], where="post",
                           color="C3", alpha=0.6, linewidth=0.8)
            tier_axis.set_yticks(range(len(names)), names)
            tier_axis.set_ylabel("tier", color="C3")
        measured = {name: values for name, values in report.stages.items() if len(values)}
        for name, values in measured.items():
            axes[1].hist(values, bins=50, histtype="step", label=name)
        axes[1].set(xlabel="ms", ylabel="frames", title="latency distribution")
        if measured:
            axes[1].legend()


def print_build_timing(report: LatencyReport) -> None:
    arrivals = [t for t in report.avatar_arrivals_s if t >= 0]
    end_s = report.duration_s
    if not arrivals:
        print(f"\navatar: none arrived in the {end_s:.0f} s of input; output {report.output_rate(0, end_s):.1f} "
              "frames/s throughout")
        return
    arrived = arrivals[0]
    more = f" (then {len(arrivals) - 1} more: " + ", ".join(f"{t:.1f}" for t in arrivals[1:]) + " s)" if arrivals[1:] else ""
    print(f"\navatar arrived {arrived:.1f} s after the first image{more}")
    print(f"output frames/s before it: {report.output_rate(0, arrived):.1f} "
          f"(network {report.output_rate(0, arrived, network_only=True):.1f}); after it: "
          f"{report.output_rate(arrived, end_s):.1f} (network {report.output_rate(arrived, end_s, network_only=True):.1f})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench latency", description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="duration of the live input")
    parser.add_argument("--video", type=Path, help=f"play this video as the live camera (MediaPipe hps) instead of "
                                                   f"bags/demo; a real clip: {REAL_VIDEO}")
    parser.add_argument("--graph", choices=sorted(GRAPHS), default="saved",
                        help="saved: stream the saved avatar; build: build the avatar while streaming")
    parser.add_argument("--rate-hz", type=float, default=30.0, help="camera rate with --video")
    parser.add_argument("--max-size", type=int, default=512, help="--video frames downscaled to this longer side, px")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench")
    args = parser.parse_args(argv)
    if args.video is not None and not args.video.is_file():
        print(missing_data(args.video, "cha bench latency --video") if args.video.resolve() == REAL_VIDEO.resolve()
              else f"cha bench latency: video {args.video} not found")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    session = args.out / "latency_session"
    shutil.rmtree(session, ignore_errors=True)
    graph = live_graph(args.seconds, args.out, args.graph, args.video and args.video.resolve(), args.rate_hz,
                       args.max_size)
    (args.out / "graph_latency.yaml").write_text(yaml.safe_dump(graph, sort_keys=False))
    samples: list[CpuSample] = []
    print(f"running {GRAPHS[args.graph]} for {args.seconds:.0f} s of live input; node output in "
          f"{args.out / 'launch.log'}", flush=True)
    with LiveGraph(lambda _: graph, args.out, args.seconds + 240, watch=False) as live:
        while live.running():
            time.sleep(CPU_SAMPLE_S)
            samples.append(cpu_sample(live.runner.processes))
    if live.result is None or live.result.exit_code != 0 or not session.exists():
        print(f"graph failed: {live.result and live.result.reason}; see {args.out / 'launch.log'}")
        return 1
    report = analyse_session(session, live_stamps=True)
    source = (f"{args.video} played as a live camera at {args.rate_hz:g} Hz (MediaPipe hps)" if args.video
              else "bags/demo looped at 30 Hz (recorded body parameters replayed)")
    print(f"\n`cha bench latency --graph {args.graph}`: {source}, {args.seconds:.0f} s; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores")
    print(report.table())
    rows, window = cpu_per_frame(samples, report)
    if window:
        loads = [s.load_1min for s in window]
        print(f"\nCPU per node process over {(window[-1].wall_ns - window[0].wall_ns) * 1e-9:.0f} s of input "
              f"(load average, 1 min: mean {np.mean(loads):.2f}, max {max(loads):.2f}; {os.cpu_count()} cores)")
        total = ("all nodes", None, sum(row[2] for row in rows), sum(row[3] for row in rows))
        print(format_table([Column("node", 0, width=16, align="<"), Column("pid", 1, "d", 8, missing=""),
                            Column("CPU ms/image", 2, ".1f", 13), Column("% of a core", 3, ".0f", 12)],
                           [*rows, total], rule=False))
    if args.graph == "build":
        print_build_timing(report)
    print("\n" + format_table([Column("message type", 0, width=34, align="<"), Column("bytes", 1, "d", 9),
                               Column("serialize ms", 2, ".3f", 13), Column("deserialize ms", 3, ".3f", 15)],
                              serialization_costs(session), rule=False))
    name = "latency" if args.graph == "saved" and args.video is None else \
        f"latency_{args.graph}_{args.video.stem if args.video else 'demo'}"
    plot(report, args.out / f"{name}.png")
    print(f"\nplot: {args.out / f'{name}.png'}")
    return 0
