"""`cha bench latency`: the demo graph under live 30 Hz input, measured end to end.

The bag player replays bags/demo in a loop as a live camera would (restamped to wall
time, no sim time) for --seconds; the recorder logs receive times. Prints per-stage and
end-to-end latency (mean / p95), frames dropped, and the serialization cost of each
message type; writes out/bench/latency.png.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import yaml

from cha_bench.common import REPO_ROOT, Column, format_table, saved_figure
from cha_ros import launcher
from cha_ros.latency import analyse_session

def live_graph(seconds: float, out: Path) -> dict:
    """The demo graph with its bag player turned into a looping, restamping live source: the nodes
    `cha launch --bag bags/demo` starts (the bag's recorded body parameters replayed), all run."""
    graph = yaml.safe_load((REPO_ROOT / "config/graph_saved_avatar.yaml").read_text())
    nodes = []
    for node in graph["nodes"]:
        if not launcher.node_runs(node.get("when", "always"), bag=True):
            continue
        node = dict(node, when="always", params=dict(node.get("params") or {}))
        if node["name"] == "bag_player":
            node["params"].update(bag=str(REPO_ROOT / "bags/demo"), loop=True, restamp=True, publish_clock=False,
                                  duration_s=seconds)
        if node["name"] == "recorder":
            node["params"]["output"] = str(out / "latency_session")
        if node["name"] == "rerun_bridge":
            node["params"]["output"] = str(out / "latency.rrd")
        nodes.append(node)
    return dict(graph, nodes=nodes)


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


def plot(report, path: Path) -> None:
    with saved_figure(path, 1, 2, dpi=120, figsize=(12, 4)) as (_, axes):
        for name, values in report.stages.items():
            axes[0].plot(values, label=name, linewidth=0.8)
            axes[1].hist(values, bins=50, histtype="step", label=name)
        axes[0].set(xlabel="frame", ylabel="ms", title="latency per frame")
        axes[1].set(xlabel="ms", ylabel="frames", title="latency distribution")
        for axis in axes:
            axis.legend()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench latency", description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="duration of the live input")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    session = args.out / "latency_session"
    import shutil

    shutil.rmtree(session, ignore_errors=True)
    graph_file = args.out / "graph_latency.yaml"
    graph_file.write_text(yaml.safe_dump(live_graph(args.seconds, args.out), sort_keys=False))
    code = launcher.main([str(graph_file), "--timeout", str(args.seconds + 90)])
    if code != 0:
        return code
    report = analyse_session(session, live_stamps=True)
    print(f"\nlive input: bags/demo looped at 30 Hz for {args.seconds:.0f} s "
          f"({time.strftime('%Y-%m-%d')}, {Path('/proc/cpuinfo').read_text().count('processor')} cores)")
    print(report.table())
    print("\n" + format_table([Column("message type", 0, width=34, align="<"), Column("bytes", 1, "d", 9),
                               Column("serialize ms", 2, ".3f", 13), Column("deserialize ms", 3, ".3f", 15)],
                              serialization_costs(session), rule=False))
    plot(report, args.out / "latency.png")
    print(f"\nplot: {args.out / 'latency.png'}")
    return 0
