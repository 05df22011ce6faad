"""`cha bench fuzz`: every node of the demo graphs, each in its own process, fed hostile
messages on every topic it subscribes to (cha_bench.fuzz_messages, hypothesis).

Per node: messages sent, messages dropped with a reason (the node's /diagnostics `dropped`
counter) and the most frequent reasons, crashes (the process died; it is restarted and the
campaign goes on), hangs (no /diagnostics from the node for HANG_S while it runs, or none
within HANG_S after the campaign), RSS before and after. Each message waits for the node's
verdict (its drop report) up to VERDICT_S, so messages are not lost to newest-only queues;
those not dropped were accepted (or replaced by a newer one in a depth-1 queue). The dynamics
node first gets bags/demo_avatar.npz (PRELOAD_AVATAR).

bag_player and recorder are not fuzzed: they subscribe raw (bytes are stored, or only their
arrival counts) and never deserialize.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from cha_bench.common import REPO_ROOT
from cha_bench.fuzz_messages import NODE_TOPICS, TOPIC_TYPES, node_messages
from cha_core.plotting import saved_figure
from cha_ros import launcher

GRAPHS = ("graph_demo.yaml", "graph_saved_avatar.yaml")
VERDICT_S = 0.02
HANG_S = 10.0
START_TIMEOUT_S = 120.0
PRELOAD_AVATAR = {"dynamics": REPO_ROOT / "bags" / "demo_avatar.npz"}
"""Nodes that get an avatar before the campaign (as the avatar store gives the dynamics node
one in the graph), so that hostile body parameters reach the animation."""


@dataclass
class NodeReport:
    label: str
    sent: int = 0
    dropped: int = 0
    crashes: int = 0
    hangs: int = 0
    rss_before_mb: float = 0.0
    rss_after_mb: float = 0.0
    seconds: float = 0.0
    reasons: Counter = field(default_factory=Counter)
    crash_logs: list[str] = field(default_factory=list)


def reason_class(message: str) -> str:
    """'dropped image: data has 12 bytes, step*height = 144' -> 'image: data has # bytes, step*height = #'."""
    text = message.removeprefix("dropped ")
    text = re.sub(r"'[^']*'|\"[^\"]*\"", "'…'", text)
    text = re.sub(r"[-+]?\d[\d.e+-]*", "#", text)
    return text[:70]


def graph_targets() -> dict[str, dict]:
    """label -> graph node entry, for every fuzzed node of the demo graphs (hps once per backend;
    a node in both graphs with its parameters merged, e.g. avatar_store loads and saves)."""
    targets: dict[str, dict] = {}
    for graph_name in GRAPHS:
        for node in yaml.safe_load((REPO_ROOT / "config" / graph_name).read_text())["nodes"]:
            params = node.get("params") or {}
            label = f"hps ({params['backend']})" if node["name"] == "hps" else node["name"]
            if label not in NODE_TOPICS:
                continue
            merged = targets.setdefault(label, dict(node, when="always", params={}))
            merged["params"].update(params)
    return targets


def node_spec(entry: dict, work_dir: Path) -> launcher.ProcessSpec:
    """The node's process as `cha launch` starts it, with its outputs under work_dir."""
    entry = dict(entry, params=dict(entry["params"]))
    outputs = {"rerun_bridge": {"output": str(work_dir / "fuzz.rrd")},
               "avatar_store": {"save_dir": str(work_dir / "avatars")}}
    entry["params"].update(outputs.get(entry["name"], {}))
    return launcher.build_specs({"nodes": [entry]})[0]


def rss_mb(pid: int) -> float:
    import psutil

    try:
        process = psutil.Process(pid)
        return sum(p.memory_info().rss for p in [process] + process.children(recursive=True)) / 2**20
    except psutil.NoSuchProcess:
        return 0.0


class Fuzzer:
    """An rclpy probe with a publisher on each of a node's topics that follows the node's
    /diagnostics (its `dropped` counter, drop reasons and liveness)."""

    def __init__(self, context, node_name: str, topics: list[str], executor=None, verdict_s: float = VERDICT_S):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from cha_ros.conversions import get_message

        # Reliable + transient-local matches every subscription QoS of the nodes.
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node = Node(f"fuzzer_{node_name}", context=context)
        self.executor = executor or SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.full_name = "/" + node_name
        self.verdict_s = verdict_s
        self.publishers = {topic: self.node.create_publisher(get_message(TOPIC_TYPES[topic]), topic, qos)
                           for topic in topics}
        self.dropped = 0
        self.reasons: Counter = Counter()
        self.last_report = None
        self.values: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 100)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name != self.full_name:
                continue
            self.last_report = time.monotonic()
            values = {item.key: item.value for item in status.values}
            self.values = values
            dropped = int(values.get("dropped", 0))
            if dropped > self.dropped and status.message.startswith("dropped"):  # the report of a new drop
                self.reasons[reason_class(status.message)] += dropped - self.dropped
            self.dropped = max(self.dropped, dropped)

    def spin_until(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def wait_ready(self, timeout_s: float, alive=lambda: True) -> bool:
        """The node subscribes to every topic and reports on /diagnostics."""
        return self.spin_until(lambda: not alive() or (
            self.last_report is not None and all(p.get_subscription_count() > 0 for p in self.publishers.values())),
            timeout_s) and alive()

    def preload_avatar(self, path: Path, timeout_s: float) -> bool:
        """Publish the avatar file on `avatar` and wait until the node reports it as current, so
        that hostile frames meet a loaded avatar (a hostile avatar is dropped and leaves it)."""
        from cha_ros.avatar_store import read_avatar_file
        from cha_ros.conversions import avatar_to_msg

        avatar = read_avatar_file(path)
        self.publishers["avatar"].publish(avatar_to_msg(avatar))
        return self.spin_until(lambda: self.values.get("avatar_id") == avatar.avatar_id, timeout_s)

    def send(self, topic: str, msg) -> bool:
        """Publish and wait for the node's verdict; True when it dropped the message."""
        before = self.dropped
        self.publishers[topic].publish(msg)
        return self.spin_until(lambda: self.dropped > before, self.verdict_s)

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()


def drive(fuzzer: Fuzzer, label: str, count: int, seed: int, on_message=None) -> int:
    """Send `count` hostile messages (hypothesis, fixed seed) through fuzzer; returns how many went.
    on_message(index) runs after each one (liveness checks, progress)."""
    from hypothesis import HealthCheck, Phase, Verbosity, given, settings
    from hypothesis import seed as fixed_seed

    sent = [0]

    @fixed_seed(seed)
    @settings(max_examples=count, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), verbosity=Verbosity.quiet)
    @given(node_messages(label))
    def one(pair):
        if sent[0] >= count:
            return
        fuzzer.send(*pair)
        sent[0] += 1
        if on_message:
            on_message(sent[0])

    while sent[0] < count:  # hypothesis may end a run early; a new seed continues it
        one()
        seed += 1
        one = fixed_seed(seed)(one)
    return sent[0]


def start_node(spec: launcher.ProcessSpec, env: dict, log: Path) -> subprocess.Popen:
    with open(log, "a") as stream:
        return subprocess.Popen(spec.argv, env=env, cwd=REPO_ROOT, stdout=stream, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def fuzz_node(label: str, entry: dict, count: int, seed: int, work_dir: Path, context, env: dict) -> NodeReport:
    from tqdm import tqdm

    name = entry["name"]
    report = NodeReport(label)
    spec = node_spec(entry, work_dir)
    log = work_dir / f"{label.replace(' ', '_')}.log"
    process = start_node(spec, env, log)
    fuzzer = Fuzzer(context, name, NODE_TOPICS[label])
    started = time.monotonic()
    try:
        if not fuzzer.wait_ready(START_TIMEOUT_S, alive=lambda: process.poll() is None):
            raise RuntimeError(f"{label} did not come up within {START_TIMEOUT_S:.0f} s (log: {log})")
        if label in PRELOAD_AVATAR and not fuzzer.preload_avatar(PRELOAD_AVATAR[label], START_TIMEOUT_S):
            raise RuntimeError(f"{label} did not take {PRELOAD_AVATAR[label]} (log: {log})")
        report.rss_before_mb = rss_mb(process.pid)
        progress = tqdm(total=count, desc=label, unit="msg", leave=False, mininterval=5.0)
        hanging = [False]

        def check(index: int) -> None:
            nonlocal process
            progress.update(1)
            if process.poll() is not None:
                report.crashes += 1
                report.crash_logs.append(f"exit {process.returncode} after message {index}: "
                                         + " | ".join(log.read_text().splitlines()[-5:]))
                process = start_node(spec, env, log)
                fuzzer.wait_ready(START_TIMEOUT_S, alive=lambda: process.poll() is None)
                return
            silent = time.monotonic() - (fuzzer.last_report or 0.0) > HANG_S
            if silent and not hanging[0]:
                report.hangs += 1
            hanging[0] = silent

        report.sent = drive(fuzzer, label, count, seed, check)
        progress.close()
        fuzzer.last_report = None
        if not fuzzer.spin_until(lambda: fuzzer.last_report is not None, HANG_S) and process.poll() is None:
            report.hangs += 1
        if process.poll() is not None:
            report.crashes += 1
            report.crash_logs.append(f"exit {process.returncode} after the campaign")
        report.rss_after_mb = rss_mb(process.pid)
        report.dropped = fuzzer.dropped
        report.reasons = fuzzer.reasons
    finally:
        report.seconds = time.monotonic() - started
        fuzzer.close()
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    return report


def table(reports: list[NodeReport]) -> str:
    lines = [f"{'node':<18} {'sent':>7} {'dropped':>8} {'accepted':>8} {'crashes':>7} {'hangs':>5} "
             f"{'RSS before MB':>13} {'after MB':>8} {'s':>6}"]
    for r in reports:
        lines.append(f"{r.label:<18} {r.sent:>7} {r.dropped:>8} {r.sent - r.dropped:>8} {r.crashes:>7} {r.hangs:>5} "
                     f"{r.rss_before_mb:>13.0f} {r.rss_after_mb:>8.0f} {r.seconds:>6.0f}")
    lines.append("\nmost frequent drop reasons (of those seen on /diagnostics):")
    for r in reports:
        for reason, number in r.reasons.most_common(4):
            lines.append(f"  {r.label:<18} {number:>6}  {reason}")
    for r in reports:
        for crash in r.crash_logs:
            lines.append(f"CRASH {r.label}: {crash}")
    return "\n".join(lines)


def plot(reports: list[NodeReport], path: Path) -> None:
    with saved_figure(path, 1, 2, figsize=(12, 4), dpi=120) as (figure, axes):
        labels = [r.label for r in reports]
        axes[0].bar(labels, [r.dropped for r in reports], label="dropped with a reason")
        axes[0].bar(labels, [r.sent - r.dropped for r in reports], bottom=[r.dropped for r in reports], label="accepted")
        axes[0].set(ylabel="messages", title="hostile messages per node")
        axes[0].legend()
        axes[1].bar(labels, [r.rss_after_mb - r.rss_before_mb for r in reports])
        axes[1].set(ylabel="MB", title="RSS after - before the campaign")
        for axis in axes:
            axis.tick_params(axis="x", rotation=45)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench fuzz", description=__doc__.split("\n")[0])
    parser.add_argument("--messages", type=int, default=10_000, help="hostile messages per node")
    parser.add_argument("--seed", type=int, default=14, help="hypothesis seed (fixed: reruns send the same messages)")
    parser.add_argument("--nodes", nargs="*", help="only these node labels (default: all)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench/fuzz")
    args = parser.parse_args(argv)
    import rclpy
    from rclpy.context import Context

    targets = graph_targets()
    labels = args.nodes or list(targets)
    unknown = set(labels) - set(targets)
    if unknown:
        parser.error(f"unknown nodes {sorted(unknown)}; nodes are {list(targets)}")
    args.out.mkdir(parents=True, exist_ok=True)
    env = launcher.graph_environment()
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 120))
    os.environ.update({key: env[key] for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                                 "FASTRTPS_DEFAULT_PROFILES_FILE")})
    context = Context()
    rclpy.init(context=context)
    reports = []
    work_dir = Path(tempfile.mkdtemp(prefix="cha_fuzz_"))
    try:
        for label in labels:
            reports.append(fuzz_node(label, targets[label], args.messages, args.seed, work_dir, context, env))
            print(table(reports[-1:]).splitlines()[1], flush=True)
    finally:
        rclpy.try_shutdown(context=context)
        for log in work_dir.glob("*.log"):
            shutil.copy(log, args.out / log.name)
        shutil.rmtree(work_dir, ignore_errors=True)
    cores = os.cpu_count()
    print(f"\n`cha bench fuzz --messages {args.messages} --seed {args.seed}` on {time.strftime('%Y-%m-%d')}, "
          f"{cores} CPU cores; every node its own process")
    print(table(reports))
    plot(reports, args.out / "fuzz.png")
    print(f"\nplot: {args.out / 'fuzz.png'}; node logs: {args.out}/*.log")
    return 0 if all(r.crashes == 0 and r.hangs == 0 for r in reports) else 1
