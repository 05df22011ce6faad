"""Latency of the node graph, measured from a recorded session.

The recorder (log_clock: system) writes each message's wall-clock receive time. Messages
of one frame share header.stamp (the capture stamp). The wall time at which an image was
published is its stamp plus a session offset: 0 for live (restamped) input, and for a bag
replay the smallest (receive time - stamp) over the pass's images, i.e. the replay's start offset
with the fastest image delivery taken as instantaneous. A bag played more than once (loop,
`passes`) repeats its stamps: a new pass starts where an image stamp goes back in time, and
messages are matched by (pass, stamp), and only passes that produced avatar frames count (a
pass in which the avatar was still being built animates nothing). Live input has no passes
(its stamps never repeat): every image counts, those before the avatar too. Then for each frame

    hps          = arrival(/body_params)  - published(/camera/image_raw)
    dynamics     = arrival(/avatar_frame) - arrival(/body_params)
    end_to_end   = arrival(/avatar_frame) - published(/camera/image_raw)

Each includes the transport to the recorder of the stage's output (~1 ms for these small
messages). An image's avatar frame was animated by the network when its stage_names hold
"network", else bridged (the skinning bridge, a restart, a body-only preview frame); an image
without one was dropped. A frame's quality tier is its `tier: NAME` effect, if it has one. Stamps are read straight from the CDR bytes (every message on the chain starts
with a std_msgs/Header).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cha_ros.bag import BagReader
from cha_ros.conversions import header_stamp_ns
from cha_ros.image_codec import COMPRESSED_SUFFIX

CHAIN = ("/camera/image_raw", "/body_params", "/avatar_frame")
AVATAR_TOPIC = "/avatar"
NETWORK_STAGE = "network"
TIER_EFFECT = re.compile(r"^tier:\s*(\S+)")


def frame_tier(effects) -> str | None:
    """The quality tier named by an AvatarFrame's `tier: NAME` effect, None without one."""
    for effect in effects:
        match = TIER_EFFECT.match(effect)
        if match:
            return match.group(1)
    return None


@dataclass
class FrameTimeline:
    """The avatar frames matched to an image, in arrival order: arrival after the first image (s),
    end-to-end latency (ms), whether the cloth network animated the garments, and the tier."""

    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    end_to_end_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    network: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    tiers: list[str | None] = field(default_factory=list)


@dataclass
class LatencyReport:
    """Per-stage latencies (ms) of one session and the frame counts.

    Of the `images` in, `frames` got an avatar frame: `network` of them with garments from the
    cloth network (stage_names holds "network"), the others `bridged` (skinning bridge, restart,
    body-only preview frames); the rest were dropped. image_arrivals_ns: the recorder's receive
    times (wall clock) of the images; avatar_arrivals_s: those of /avatar messages, s after the
    first image (negative: before it, e.g. a saved avatar)."""

    stages: dict[str, np.ndarray] = field(default_factory=dict)
    processing: dict[str, np.ndarray] = field(default_factory=dict)
    images: int = 0
    frames: int = 0
    network: int = 0
    timeline: FrameTimeline = field(default_factory=FrameTimeline)
    image_arrivals_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    avatar_arrivals_s: list[float] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        return self.images - self.frames

    @property
    def bridged(self) -> int:
        return self.frames - self.network

    @property
    def duration_s(self) -> float:
        """From the first to the last image's arrival."""
        return float(self.image_arrivals_ns[-1] - self.image_arrivals_ns[0]) * 1e-9 if self.images > 1 else 0.0

    def output_rate(self, start_s: float, end_s: float, network_only: bool = False) -> float:
        """Avatar frames (network_only: animated by the network) per second arriving in [start_s, end_s)."""
        if not end_s > start_s:
            return float("nan")
        inside = (self.timeline.t_s >= start_s) & (self.timeline.t_s < end_s)
        if network_only:
            inside &= self.timeline.network
        return float(np.count_nonzero(inside)) / (end_s - start_s)

    def rows(self) -> list[tuple[str, int, float, float, float]]:
        """(name, count, mean, p95, max) for each measured stage."""
        rows = []
        for prefix, table in (("", self.stages), ("processing: ", self.processing)):
            for name, values in table.items():
                if len(values):
                    rows.append((prefix + name, len(values), float(np.mean(values)),
                                 float(np.percentile(values, 95)), float(np.max(values))))
        return rows

    def counts_line(self) -> str:
        def share(count: int) -> str:
            return f"{100.0 * count / max(self.images, 1):.1f} %"

        return (f"frames: {self.images} images in, {self.frames} avatar frames out: {self.network} animated by the "
                f"network ({share(self.network)}), {self.bridged} bridged ({share(self.bridged)}); "
                f"{self.dropped} dropped ({share(self.dropped)})")

    def table(self) -> str:
        lines = [f"{'stage':<28} {'n':>5} {'mean ms':>9} {'p95 ms':>9} {'max ms':>9}"]
        lines += [f"{name:<28} {count:>5} {mean:>9.2f} {p95:>9.2f} {peak:>9.2f}"
                  for name, count, mean, p95, peak in self.rows()]
        lines.append(self.counts_line())
        return "\n".join(lines)


def analyse_session(bag: str | Path, live_stamps: bool = False) -> LatencyReport:
    """Latency report of a session recorded with log_clock: system."""
    from rclpy.serialization import deserialize_message
    from cha_msgs.msg import AvatarFrame

    arrivals: dict[str, dict[tuple[int, int], int]] = {topic: {} for topic in CHAIN}
    frame_info: dict[tuple[int, int], tuple[bool, str | None]] = {}
    avatar_times_ns: list[int] = []
    processing: dict[str, list[float]] = {}
    reader = BagReader(bag)
    current_pass, last_image_stamp = 0, None
    compressed_images = CHAIN[0] + COMPRESSED_SUFFIX  # the recorder's default: images as JPEG
    for topic, _, log_time_ns, data in reader.messages([*CHAIN, compressed_images, AVATAR_TOPIC]):
        if topic == AVATAR_TOPIC:
            avatar_times_ns.append(log_time_ns)
            continue
        topic = CHAIN[0] if topic == compressed_images else topic
        stamp = header_stamp_ns(data)
        if topic == CHAIN[0]:
            if last_image_stamp is not None and stamp < last_image_stamp:
                current_pass += 1
            last_image_stamp = stamp
        key = (current_pass, stamp)
        if key in arrivals[topic]:
            continue
        arrivals[topic][key] = log_time_ns
        if topic == "/avatar_frame":
            frame = deserialize_message(bytes(data), AvatarFrame)
            frame_info[key] = (NETWORK_STAGE in frame.stage_names, frame_tier(frame.effects))
            for name, ms in zip(frame.stage_names, frame.stage_ms):
                processing.setdefault(name, []).append(float(ms))
    images, params, frames = (arrivals[topic] for topic in CHAIN)
    if not live_stamps:
        animated = {pass_index for pass_index, _ in frames}
        images = {key: arrival for key, arrival in images.items() if key[0] in animated}
    offsets: dict[int, int] = {}
    for (pass_index, stamp), arrival in images.items():
        offsets[pass_index] = min(offsets.get(pass_index, arrival - stamp), arrival - stamp)
    published = {key: key[1] + (0 if live_stamps else offsets[key[0]]) for key in images}

    def differences(later: dict, earlier: dict) -> np.ndarray:
        common = sorted(set(later) & set(earlier))
        return np.array([(later[s] - earlier[s]) * 1e-6 for s in common])

    matched = sorted(set(frames) & set(images), key=frames.get)
    image_arrivals = np.sort(np.fromiter(images.values(), np.int64, len(images)))
    start_ns = int(image_arrivals[0]) if len(image_arrivals) else 0
    report = LatencyReport(images=len(images), frames=len(matched),
                           network=sum(frame_info[key][0] for key in matched), image_arrivals_ns=image_arrivals,
                           avatar_arrivals_s=[(t - start_ns) * 1e-9 for t in avatar_times_ns])
    report.timeline = FrameTimeline(t_s=np.array([(frames[key] - start_ns) * 1e-9 for key in matched]),
                                    end_to_end_ms=np.array([(frames[key] - published[key]) * 1e-6 for key in matched]),
                                    network=np.array([frame_info[key][0] for key in matched], bool),
                                    tiers=[frame_info[key][1] for key in matched])
    report.stages = {"hps": differences(params, published), "dynamics": differences(frames, params),
                     "end_to_end": differences(frames, published)}
    report.processing = {name: np.array(values) for name, values in processing.items()}
    return report
