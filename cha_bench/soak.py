"""`cha bench soak --minutes 10`: the live streaming graph at 30 Hz for minutes, watched.

The graph is `cha bench latency`'s (config/graph_saved_avatar.yaml, bags/demo looped and
restamped as a live camera), with the recorder keeping only /body_params and /diagnostics
and the rerun recording in a temporary folder (a 10-minute image + mesh recording is GBs).
Every --every-s seconds: each node's RSS (its process and children), the frames that came in
(/camera/image_raw) and went out (/avatar_frame) in the window, and each node's /diagnostics
counters (`dropped`; the dynamics node's `missed_frames`, the frames its newest-only input
queue replaced; other queues are depth-1 DDS queues that do not report their length).
Prints the table and the RSS growth per node after --warmup-s; writes out/bench/soak/soak.png.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from cha_bench.common import REPO_ROOT
from cha_bench.fuzz import rss_mb
from cha_bench.live_graphs import live_graph
from cha_core.plotting import saved_figure
from cha_ros import launcher

GROWTH_LIMIT = 0.05
QUEUE_KEYS = ("dropped", "missed_frames")


@dataclass
class Sample:
    t_s: float
    rss_mb: dict[str, float]
    frames_in: int
    frames_out: int
    counters: dict[str, dict[str, int]] = field(default_factory=dict)


def soak_graph(seconds: float, work_dir: Path) -> dict:
    graph = live_graph(seconds, work_dir)
    for node in graph["nodes"]:
        if node["name"] == "recorder":
            node["params"]["topics"] = ["/body_params", "/diagnostics"]
    return graph


class Watcher:
    """Counts frames in and out (raw, nothing deserialized), keeps each node's latest
    /diagnostics counters and the receive times (time.monotonic()) of avatar frames, latched
    avatars, the latest camera frame and each node's latest /diagnostics report."""

    def __init__(self, context):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from cha_ros.conversions import get_message
        from cha_ros.node_tools import LATCHED, SENSOR_STREAM

        self.node = Node("soak_watcher", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.frames_in = self.frames_out = 0
        self.counters: dict[str, dict[str, int]] = {}
        self.last_image_time = 0.0
        self.frame_times: list[float] = []
        self.avatar_times: list[float] = []
        self.report_times: dict[str, float] = {}
        self.node.create_subscription(get_message("sensor_msgs/Image"), "/camera/image_raw", self._on_image,
                                      SENSOR_STREAM, raw=True)
        self.node.create_subscription(get_message("cha_msgs/AvatarFrame"), "/avatar_frame", self._on_frame,
                                      SENSOR_STREAM, raw=True)
        self.node.create_subscription(get_message("cha_msgs/AvatarModel"), "/avatar",
                                      lambda _: self.avatar_times.append(time.monotonic()), LATCHED, raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 100)

    def _on_image(self, _) -> None:
        self.frames_in += 1
        self.last_image_time = time.monotonic()

    def _on_frame(self, _) -> None:
        self.frames_out += 1
        self.frame_times.append(time.monotonic())

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            self.report_times[status.name.lstrip("/")] = time.monotonic()
            values = {item.key: item.value for item in status.values}
            self.counters[status.name.lstrip("/")] = {key: int(values[key]) for key in QUEUE_KEYS
                                                      if values.get(key, "").isdigit()}


class LiveGraph:
    """Context manager: runs graph_for(work_dir) (a graph dict; work_dir a temporary folder,
    removed afterwards) under launcher.ProcessGraph in a thread, logs under out/, with a Watcher
    in this process (watch=False: none, so that this process adds no subscriber to the graph).
    `result` is the graph's RunResult once it ended."""

    def __init__(self, graph_for, out: Path, timeout_s: float, watch: bool = True):
        self.graph_for, self.out, self.timeout_s, self.watch = graph_for, out, timeout_s, watch

    def __enter__(self) -> LiveGraph:
        import rclpy
        from rclpy.context import Context

        self.work_dir = Path(tempfile.mkdtemp(prefix="cha_live_"))
        env = launcher.graph_environment()
        env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 120))  # not the default domain other graphs use
        os.environ.update({key: env[key] for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                                     "FASTRTPS_DEFAULT_PROFILES_FILE")})
        graph = self.graph_for(self.work_dir)
        self.runner = launcher.ProcessGraph(launcher.build_specs(graph), env=env, log_dir=self.out / "logs",
                                            output=open(self.out / "launch.log", "w"),
                                            grace_s=float(graph.get("grace_s", 2.0)), cwd=REPO_ROOT)
        self.context = Context() if self.watch else None
        if self.watch:
            rclpy.init(context=self.context)
            self.watcher = Watcher(self.context)
        self.result = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.started = time.monotonic()
        self.thread.start()
        return self

    def _run(self) -> None:
        self.result = self.runner.run(timeout_s=self.timeout_s)

    def running(self) -> bool:
        return self.thread.is_alive()

    def spin_until(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline or not self.running():
                return False
            self.watcher.executor.spin_once(timeout_sec=0.01)
        return True

    def __exit__(self, *_) -> None:
        import rclpy

        self.runner.request_stop()
        self.thread.join(timeout=60)
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)
        shutil.rmtree(self.work_dir, ignore_errors=True)


def live_samples(samples: list[Sample]) -> list[Sample]:
    """The samples taken while the input was live: up to the last one after which camera frames
    still came in (the graph stops after that; its last window is partial)."""
    last = max((i for i in range(len(samples) - 1) if samples[i + 1].frames_in > samples[i].frames_in), default=0)
    return samples[:last + 1]


def rss_table(samples: list[Sample], every_s: float = 60.0) -> str:
    names = list(samples[0].rss_mb) if samples else []
    lines = [f"{'t s':>6} " + " ".join(f"{name[:14]:>14}" for name in names) + "   (RSS MB)"]
    next_row = 0.0
    for sample in samples:
        if sample.t_s >= next_row or sample is samples[-1]:
            next_row = sample.t_s + every_s - 1e-6
            lines.append(f"{sample.t_s:>6.0f} " + " ".join(f"{sample.rss_mb.get(name, float('nan')):>14.0f}"
                                                           for name in names))
    return "\n".join(lines)


def growth_table(samples: list[Sample], warmup_s: float) -> tuple[str, dict[str, float]]:
    warm = next((s for s in samples if s.t_s >= warmup_s), samples[0])
    last = samples[-1]
    growth = {name: (last.rss_mb[name] - warm.rss_mb[name]) / warm.rss_mb[name]
              for name in warm.rss_mb if last.rss_mb.get(name) and warm.rss_mb[name]}
    lines = [f"{'node':<16} {'RSS at ' + format(warm.t_s, '.0f') + ' s MB':>16} {'at end MB':>10} {'growth':>8} "
             f"{'max MB':>8}"]
    for name, value in growth.items():
        peak = max(s.rss_mb.get(name, 0.0) for s in samples)
        lines.append(f"{name:<16} {warm.rss_mb[name]:>16.0f} {last.rss_mb[name]:>10.0f} {100 * value:>7.1f}% {peak:>8.0f}")
    return "\n".join(lines), growth


def window_table(samples: list[Sample]) -> str:
    nodes = sorted({name for s in samples for name in s.counters})
    lines = [f"{'t s':>6} {'in':>5} {'out':>5} {'drop %':>7}  " + " ".join(f"{n[:14]:>14}" for n in nodes)
             + "   (dropped / missed_frames so far)"]
    previous = Sample(0.0, {}, 0, 0)
    for sample in samples:
        frames_in, frames_out = sample.frames_in - previous.frames_in, sample.frames_out - previous.frames_out
        rate = 100.0 * (1 - frames_out / frames_in) if frames_in else float("nan")
        cells = ["/".join(str(v) for v in sample.counters.get(n, {}).values()) or "-" for n in nodes]
        lines.append(f"{sample.t_s:>6.0f} {frames_in:>5} {frames_out:>5} {rate:>7.1f}  "
                     + " ".join(f"{c:>14}" for c in cells))
        previous = sample
    return "\n".join(lines)


def plot(samples: list[Sample], warmup_s: float, path: Path) -> None:
    with saved_figure(path, 1, 2, figsize=(13, 4.5), dpi=120) as (figure, axes):
        times = [s.t_s for s in samples]
        for name in samples[-1].rss_mb:
            axes[0].plot(times, [s.rss_mb.get(name, float("nan")) for s in samples], label=name)
        axes[0].axvline(warmup_s, color="grey", linestyle=":", label="end of warm-up")
        axes[0].set(xlabel="s", ylabel="RSS MB", title="RSS per node")
        axes[0].legend(fontsize=7)
        rates, previous = [], Sample(0.0, {}, 0, 0)
        for sample in samples:
            frames_in = sample.frames_in - previous.frames_in
            rates.append(100.0 * (1 - (sample.frames_out - previous.frames_out) / frames_in) if frames_in else float("nan"))
            previous = sample
        axes[1].plot(times, rates)
        axes[1].set(xlabel="s", ylabel="% of camera frames without an avatar frame", title="drop rate per window")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench soak", description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="duration of the live input")
    parser.add_argument("--every-s", type=float, default=10.0, help="sampling period")
    parser.add_argument("--warmup-s", type=float, default=60.0, help="RSS growth is measured from here")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench/soak")
    parser.add_argument("--samples", type=Path, help="report on the samples.json of an earlier run instead of running")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.samples:
        saved = json.loads(args.samples.read_text())
        print(f"\n`cha bench soak` samples of {saved['date']} ({saved['command']}), {saved['cores']} CPU cores")
        return report([Sample(**sample) for sample in saved["samples"]], args)
    seconds = 60.0 * args.minutes
    samples: list[Sample] = []
    with LiveGraph(lambda work_dir: soak_graph(seconds, work_dir), args.out, seconds + 120) as live:
        next_sample = live.started + args.every_s
        while live.running():
            live.watcher.executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if now >= next_sample and live.runner.processes:
                next_sample += args.every_s
                watcher = live.watcher
                samples.append(Sample(now - live.started, {name: rss_mb(p.pid) for name, p in live.runner.processes.items()
                                                           if p.poll() is None},
                                      watcher.frames_in, watcher.frames_out,
                                      {name: dict(c) for name, c in watcher.counters.items()}))
                print(f"{samples[-1].t_s:6.0f} s: {watcher.frames_in} frames in, {watcher.frames_out} out", flush=True)
    result = live.result
    command = f"cha bench soak --minutes {args.minutes:g}"
    (args.out / "samples.json").write_text(json.dumps({
        "command": command, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cores": os.cpu_count(),
        "samples": [asdict(sample) for sample in samples]}))
    print(f"\n`{command}` on {time.strftime('%Y-%m-%d')}, {os.cpu_count()} CPU cores: "
          f"bags/demo looped at 30 Hz as a live camera; graph exit {result.exit_code} ({result.reason})")
    return report(samples, args)


def report(samples: list[Sample], args) -> int:
    print(window_table(samples))
    samples = live_samples(samples)
    print(f"\nRSS per node while the input was live (every {args.every_s:g} s in {args.out / 'samples.json'}):")
    print(rss_table(samples))
    text, growth = growth_table(samples, args.warmup_s)
    print(f"\nRSS growth after the {args.warmup_s:.0f} s warm-up (limit {100 * GROWTH_LIMIT:.0f} %):\n{text}")
    plot(samples, args.warmup_s, args.out / "soak.png")
    print(f"\nplot: {args.out / 'soak.png'}")
    return 0 if all(value < GROWTH_LIMIT for value in growth.values()) else 1
