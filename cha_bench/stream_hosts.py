"""`cha bench stream --hosts`: the compact stream between two hosts on an impaired link.

Two network namespaces on this machine play the hosts (root only), joined by
cha_bench.impaired_link (user-space forwarding: this kernel has no netem) with a one-way delay
of --delay-ms and random loss; Fast DDS uses only UDPv4 on the link's addresses with the other
host as initial peer (no shared memory, no multicast: a profile XML per host under --out).

- sending host (ROS namespace /tx): avatar_store (bags/demo_avatar.npz), stream_sender, and a feeder
  that publishes the demo's animated frames (cha_bench.stream.demo_frames: the network+global
  garments, precomputed) and their body_params at 30 Hz, stamped with the wall clock, looping;
- receiving host (/rx): avatar_store (the same saved avatar: the receiver already has it), stream_receiver
  and a probe that logs each rebuilt frame's arrival and the receiver's /diagnostics states.

Once the first frame arrives the link runs --phases (loss per phase), then a --cut-s cut, then
a recovery phase. Per phase: frames the feeder sent and those not rebuilt (lost), stream frames
the sender coded (it skips frames while it falls behind: newest-only input) and the gaps among them
(coded but not rebuilt: lost on the link or waiting for a keyframe), latency p50/p95 (arrival − capture stamp; both
hosts share this machine's clock) and on top of the link delay; after the cut: time from the link's
return to the first rebuilt frame captured after it (resynchronisation). Writes hosts.png.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cha_bench.common import REPO_ROOT

ADDRESSES = ("10.203.0.1", "10.203.0.2")
TX = ["-r", "__ns:=/tx", "-r", "avatar_stream:=/avatar_stream"]
RX = ["-r", "__ns:=/rx", "-r", "avatar_stream:=/avatar_stream"]
"""Each host's nodes in its own ROS namespace: only /avatar_stream (and /diagnostics) cross the link."""
PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>link_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>{own}</address></interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="link_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <initialPeersList>
            <locator><udpv4><address>{own}</address></udpv4></locator>
            <locator><udpv4><address>{peer}</address></udpv4></locator>
          </initialPeersList>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
        <userTransports><transport_id>link_udp</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
    <data_writer profile_name="link_writer" is_default_profile="true">
      <times><heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod></times>
    </data_writer>
  </profiles>
</dds>
"""


# --- the two bench nodes (run inside the namespaces) -----------------------------------------------

def feed(frames_dir: Path, log: Path, seconds: float, rate_hz: float = 30.0) -> int:
    """Publish the cached demo frames (body_params + avatar_frame) at rate_hz for `seconds`, looping;
    log 'sent INDEX STAMP_NS' per frame."""
    import rclpy
    from rclpy.node import Node

    from cha_bench.stream_frames import demo_frames_cached
    from cha_ros.conversions import avatar_frame_to_msg, body_params_to_msg, get_message, ns_to_stamp
    from cha_ros.stream_sender import STREAM_QOS

    frames = demo_frames_cached("network+global", frames_dir)
    rclpy.init()
    node = Node("stream_feeder")
    params_publisher = node.create_publisher(get_message("cha_msgs/BodyParams"), "/tx/body_params", STREAM_QOS)
    frame_publisher = node.create_publisher(get_message("cha_msgs/AvatarFrame"), "/tx/avatar_frame", STREAM_QOS)
    deadline = time.monotonic() + 30.0
    while frame_publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    with open(log, "w") as out:
        start, index = time.monotonic(), 0
        while time.monotonic() - start < seconds:
            stamp_ns = time.time_ns()
            stamp = ns_to_stamp(stamp_ns)
            source = index % len(frames.params)
            params_publisher.publish(body_params_to_msg(frames.params[source], stamp, "camera"))
            frame_publisher.publish(avatar_frame_to_msg(frames.avatar, index, frames.bodies[source],
                                                        frames.garments[source], [], [], stamp, "camera"))
            out.write(f"sent {index} {stamp_ns}\n")
            out.flush()
            index += 1
            time.sleep(max(0.0, start + index / rate_hz - time.monotonic()))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def probe(log: Path, seconds: float) -> int:
    """Log 'frame STAMP_NS ARRIVAL_NS INDEX' per rebuilt avatar_frame (newest-only: a slow probe
    misses some), 'state ARRIVAL_NS MESSAGE' per change of the stream_receiver's /diagnostics message
    and 'counts ARRIVAL_NS FRAMES LOST RESYNCS' (its own counters) per report, for `seconds`."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from cha_ros.conversions import get_message, stamp_to_ns
    from cha_ros.node_tools import NEWEST_ONLY

    rclpy.init()
    node = Node("stream_probe")
    last_state = [None]
    with open(log, "w") as out:

        def on_frame(msg) -> None:
            out.write(f"frame {stamp_to_ns(msg.header.stamp)} {time.time_ns()} {msg.frame_index}\n")
            out.flush()

        def on_diagnostics(msg) -> None:
            for status in msg.status:
                if not status.name.endswith("stream_receiver"):
                    continue
                values = {item.key: item.value for item in status.values}
                if "frames" in values:
                    out.write(f"counts {time.time_ns()} {values['frames']} {values['lost_frames']} "
                              f"{values['resyncs']}\n")
                if status.message != last_state[0]:
                    last_state[0] = status.message
                    out.write(f"state {time.time_ns()} {status.message}\n")
                out.flush()

        node.create_subscription(get_message("cha_msgs/AvatarFrame"), "/rx/avatar_frame", on_frame, NEWEST_ONLY)
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 50)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# --- the orchestration (root namespace) ---------------------------------------------------------

def _host_env(out: Path, own: str, peer: str, domain: int) -> dict[str, str]:
    profile = out / f"fastdds_{own}.xml"
    profile.write_text(PROFILE.format(own=own, peer=peer))
    # one BLAS thread: the codec's small dense products took 15-30x longer with OpenBLAS threads
    # spinning on two loaded cores
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", OPENBLAS_NUM_THREADS="1",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(profile), PYTHONPATH=str(REPO_ROOT), PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    return env


def _start(namespace: str, env: dict, argv: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", namespace, sys.executable, *argv], env=env, cwd=REPO_ROOT,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def _stop(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
    deadline = time.monotonic() + 5.0
    for process in processes:
        try:
            process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=5.0)


def _read(log: Path, kind: str) -> list[list[str]]:
    if not log.is_file():
        return []
    return [line.split(" ", 3)[1:] for line in log.read_text().splitlines() if line.startswith(kind + " ")]


def analyse(sent_log: Path, probe_log: Path, phases: list[tuple[str, float, float]], delay_s: float,
            cut: tuple[float, float]) -> tuple[str, dict]:
    """The table: per phase (name, start, end wall time s) frames sent/lost and latency; the resync."""
    sent = {int(stamp): int(index) for index, stamp in _read(sent_log, "sent")}
    arrivals: dict[int, int] = {}
    sequences: dict[int, int] = {}
    for stamp, arrival, sequence in _read(probe_log, "frame"):
        arrivals.setdefault(int(stamp), int(arrival))
        sequences[int(stamp)] = int(sequence)
    lines = [f"{'phase':<22} {'sent':>5} {'lost':>5} {'lost %':>7} {'coded':>6} {'gaps':>5} {'lat p50':>8} "
             f"{'lat p95':>8} {'+link p50':>9} {'+link p95':>9}  (ms)"]
    lines.append("-" * len(lines[0]))
    summary = {}
    for name, start, end in phases:
        stamps = [stamp for stamp in sent if start <= stamp * 1e-9 < end]
        latency = np.array([1e-6 * (arrivals[stamp] - stamp) for stamp in stamps if stamp in arrivals])
        lost = len(stamps) - len(latency)
        p50, p95 = (np.percentile(latency, [50, 95]) if latency.size else (np.nan, np.nan))
        seen = sorted(sequences[stamp] for stamp in stamps if stamp in sequences)
        coded = seen[-1] - seen[0] + 1 if seen else 0  # stream frames the sender coded in the phase
        lines.append(f"{name:<22} {len(stamps):>5} {lost:>5} {100.0 * lost / max(len(stamps), 1):>6.1f}% "
                     f"{coded:>6} {coded - len(seen):>5} "
                     f"{p50:>8.1f} {p95:>8.1f} {p50 - 1e3 * delay_s:>9.1f} {p95 - 1e3 * delay_s:>9.1f}")
        summary[name] = (len(stamps), lost, p50, p95)
    cut_end_ns = int(cut[1] * 1e9)
    fresh = sorted(arrival for stamp, arrival in arrivals.items() if stamp >= cut_end_ns)
    any_after = sorted(arrival for arrival in arrivals.values() if arrival >= cut_end_ns)
    resync = (fresh[0] - cut_end_ns) * 1e-9 if fresh else float("nan")
    states = [(int(t), message) for t, message in ((row[0], " ".join(row[1:])) for row in _read(probe_log, "state"))]
    waiting = [t for t, message in states if "waiting for keyframe" in message and t >= cut[0] * 1e9]
    lines.append("")
    lines.append(f"cut {cut[1] - cut[0]:.1f} s: first frame of any age {((any_after[0] - cut_end_ns) * 1e-9) if any_after else float('nan'):.2f} s "
                 f"after the link returned; first frame captured after it rebuilt {resync:.2f} s after "
                 f"(resynchronisation); receiver reported 'waiting for keyframe' {len(waiting)} time(s) from the cut on")
    counts = _read(probe_log, "counts")
    if counts:
        _, frames, rest = counts[-1]
        lost, resyncs = rest.split()
        lines.append(f"receiver's own count over the run: {frames} frames rebuilt, {lost} stream frames lost "
                     f"(sequence gaps), {resyncs} resynchronisation(s)")
    summary["resync_s"] = resync
    return "\n".join(lines), dict(summary, arrivals=arrivals, sent=sent)


def plot(arrivals: dict[int, int], phases, cut, path: Path) -> None:
    from cha_core.plotting import pyplot

    plt = pyplot()
    figure, axis = plt.subplots(figsize=(12, 4.5))
    origin = phases[0][1]
    stamps = np.array(sorted(arrivals))
    axis.plot(stamps * 1e-9 - origin, [1e-6 * (arrivals[s] - s) for s in stamps], ".", markersize=2)
    for name, start, end in phases:
        axis.axvspan(start - origin, end - origin, alpha=0.08, color="grey" if "cut" not in name else "red")
        axis.text(start - origin, axis.get_ylim()[1] * 0.95, name, fontsize=7)
    axis.axvspan(cut[0] - origin, cut[1] - origin, alpha=0.25, color="red")
    axis.set(xlabel="capture time, s", ylabel="latency (arrival − capture), ms", yscale="log",
             title="compact stream across two namespaces (impaired link)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench stream --hosts", description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=["feeder", "probe"], help=argparse.SUPPRESS)
    parser.add_argument("--log", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    parser.add_argument("--delay-ms", type=float, default=50.0, help="one-way link delay, ms")
    parser.add_argument("--phases", default="1,5", help="loss per phase, %% (comma-separated)")
    parser.add_argument("--phase-s", type=float, default=10.0, help="duration of each loss phase, s")
    parser.add_argument("--cut-s", type=float, default=2.0, help="link cut after the phases, s")
    parser.add_argument("--recovery-s", type=float, default=8.0, help="phase after the cut (first loss), s")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench/stream")
    args = parser.parse_args(argv)
    if args.role == "feeder":
        return feed(args.out, args.log, args.seconds)
    if args.role == "probe":
        return probe(args.log, args.seconds)
    if os.geteuid() != 0 or not shutil.which("ip"):
        print("cha bench stream --hosts: needs root and iproute2 (ip netns); not run")
        return 2
    from cha_bench.impaired_link import ImpairedLink

    losses = [float(value) / 100.0 for value in args.phases.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    from cha_bench.stream_frames import demo_frames_cached

    demo_frames_cached("network+global", args.out)  # computed once here, not in the namespace
    tag = os.getpid() % 10000
    namespaces = (f"cha_tx{tag}", f"cha_rx{tag}")
    budget = 40.0 + len(losses) * args.phase_s + args.cut_s + args.recovery_s
    link = ImpairedLink(namespaces, ADDRESSES, delay_s=1e-3 * args.delay_ms, loss=losses[0], seed=tag)
    processes: list[subprocess.Popen] = []
    sent_log, probe_log = args.out / "hosts_sent.log", args.out / "hosts_probe.log"
    for log in (sent_log, probe_log):
        log.unlink(missing_ok=True)
    try:
        link.start()
        domain = 100 + tag % 100
        tx_env = _host_env(args.out, ADDRESSES[0], ADDRESSES[1], domain)
        rx_env = _host_env(args.out, ADDRESSES[1], ADDRESSES[0], domain)
        avatar = ["-p", f"load:={REPO_ROOT / 'bags/demo_avatar.npz'}"]
        processes += [
            _start(namespaces[1], rx_env, ["-m", "cha_ros.avatar_store", "--ros-args", *avatar, *RX],
                   args.out / "rx_avatar_store.log"),
            _start(namespaces[1], rx_env, ["-m", "cha_ros.stream_receiver", "--ros-args", *RX],
                   args.out / "rx_stream_receiver.log"),
            _start(namespaces[1], rx_env, ["-m", "cha_bench.stream_hosts", "--role", "probe", "--log", str(probe_log),
                                           "--seconds", str(budget)], args.out / "rx_probe.log"),
            _start(namespaces[0], tx_env, ["-m", "cha_ros.avatar_store", "--ros-args", *avatar, *TX],
                   args.out / "tx_avatar_store.log"),
            _start(namespaces[0], tx_env, ["-m", "cha_ros.stream_sender", "--ros-args", *TX], args.out / "tx_stream_sender.log"),
            _start(namespaces[0], tx_env, ["-m", "cha_bench.stream_hosts", "--role", "feeder", "--log", str(sent_log),
                                           "--seconds", str(budget), "--out", str(args.out)], args.out / "tx_feeder.log"),
        ]
        deadline = time.monotonic() + 40.0
        while not _read(probe_log, "frame") and time.monotonic() < deadline:
            time.sleep(0.2)
        if not _read(probe_log, "frame"):
            print(f"no frame reached the receiving host within 40 s; logs under {args.out}")
            return 1
        phases = []
        for loss in losses:
            link.set(loss=loss)
            start = time.time()
            time.sleep(args.phase_s)
            phases.append((f"loss {100 * loss:g}%", start, time.time()))
        link.set(cut=True)
        cut_start = time.time()
        time.sleep(args.cut_s)
        link.set(cut=False, loss=losses[0])
        cut = (cut_start, time.time())
        phases.append((f"cut {args.cut_s:g} s", *cut))
        time.sleep(args.recovery_s)
        phases.append((f"after cut, loss {100 * losses[0]:g}%", cut[1], time.time()))
        time.sleep(1.0)  # frames in flight
    finally:
        _stop(processes)
        link.close()
    table, summary = analyse(sent_log, probe_log, phases, 1e-3 * args.delay_ms, cut)
    print(f"\ntwo hosts (network namespaces {namespaces[0]} -> {namespaces[1]}), link {args.delay_ms:g} ms one-way, "
          f"user-space forwarding (no netem in this kernel), Fast DDS UDPv4 + initial peers; reliable stream, depth 10; "
          f"{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores")
    print(table)
    plot(summary["arrivals"], phases, cut, args.out / "hosts.png")
    print(f"\nplot: {args.out / 'hosts.png'}; node logs: {args.out}/tx_*.log, rx_*.log")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
