"""Latency of the node graph, measured from a recorded session.

The recorder (log_clock: system) writes each message's wall-clock receive time. Messages
of one frame share header.stamp (the capture stamp). The wall time at which an image was
published is its stamp plus a session offset: 0 for live (restamped) input, and for a bag
replay the smallest (receive time - stamp) over the pass's images, i.e. the replay's start offset
with the fastest image delivery taken as instantaneous. A bag played more than once (loop,
`passes`) repeats its stamps: a new pass starts where an image stamp goes back in time, and
messages are matched by (pass, stamp), and only passes that produced avatar frames count (a
pass in which the avatar was still being built animates nothing). Then for each frame

    hps          = arrival(/body_params)  - published(/camera/image_raw)
    dynamics     = arrival(/avatar_frame) - arrival(/body_params)
    end_to_end   = arrival(/avatar_frame) - published(/camera/image_raw)

Each includes the transport to the recorder of the stage's output (~1 ms for these small
messages). Stamps are read straight from the CDR bytes (every message on the chain starts
with a std_msgs/Header).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cha_ros.bag import BagReader
from cha_ros.image_codec import COMPRESSED_SUFFIX

CHAIN = ("/camera/image_raw", "/body_params", "/avatar_frame")


def header_stamp_ns(data: bytes) -> int:
    """header.stamp of a CDR message whose first field is a std_msgs/Header."""
    seconds, nanoseconds = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return seconds * 1_000_000_000 + nanoseconds


@dataclass
class LatencyReport:
    """Per-stage latencies (ms) of one session and the frame counts."""

    stages: dict[str, np.ndarray] = field(default_factory=dict)
    processing: dict[str, np.ndarray] = field(default_factory=dict)
    images: int = 0
    frames: int = 0

    @property
    def dropped(self) -> int:
        return self.images - self.frames

    def rows(self) -> list[tuple[str, int, float, float, float]]:
        """(name, count, mean, p95, max) for each measured stage."""
        rows = []
        for prefix, table in (("", self.stages), ("processing: ", self.processing)):
            for name, values in table.items():
                if len(values):
                    rows.append((prefix + name, len(values), float(np.mean(values)),
                                 float(np.percentile(values, 95)), float(np.max(values))))
        return rows

    def table(self) -> str:
        lines = [f"{'stage':<28} {'n':>5} {'mean ms':>9} {'p95 ms':>9} {'max ms':>9}"]
        lines += [f"{name:<28} {count:>5} {mean:>9.2f} {p95:>9.2f} {peak:>9.2f}"
                  for name, count, mean, p95, peak in self.rows()]
        lines.append(f"frames: {self.images} images in, {self.frames} avatar frames out, "
                     f"{self.dropped} dropped ({100.0 * self.dropped / max(self.images, 1):.1f} %)")
        return "\n".join(lines)


def analyse_session(bag: str | Path, live_stamps: bool = False) -> LatencyReport:
    """Latency report of a session recorded with log_clock: system."""
    from rclpy.serialization import deserialize_message
    from cha_msgs.msg import AvatarFrame

    arrivals: dict[str, dict[tuple[int, int], int]] = {topic: {} for topic in CHAIN}
    processing: dict[str, list[float]] = {}
    reader = BagReader(bag)
    current_pass, last_image_stamp = 0, None
    compressed_images = CHAIN[0] + COMPRESSED_SUFFIX  # the recorder's default: images as JPEG
    for topic, _, log_time_ns, data in reader.messages([*CHAIN, compressed_images]):
        topic = CHAIN[0] if topic == compressed_images else topic
        stamp = header_stamp_ns(data)
        if topic == CHAIN[0]:
            if last_image_stamp is not None and stamp < last_image_stamp:
                current_pass += 1
            last_image_stamp = stamp
        arrivals[topic].setdefault((current_pass, stamp), log_time_ns)
        if topic == "/avatar_frame":
            frame = deserialize_message(bytes(data), AvatarFrame)
            for name, ms in zip(frame.stage_names, frame.stage_ms):
                processing.setdefault(name, []).append(float(ms))
    images, params, frames = (arrivals[topic] for topic in CHAIN)
    animated = {pass_index for pass_index, _ in frames}
    images = {key: arrival for key, arrival in images.items() if key[0] in animated}
    offsets: dict[int, int] = {}
    for (pass_index, stamp), arrival in images.items():
        offsets[pass_index] = min(offsets.get(pass_index, arrival - stamp), arrival - stamp)
    published = {key: key[1] + (0 if live_stamps else offsets[key[0]]) for key in images}

    def differences(later: dict, earlier: dict) -> np.ndarray:
        common = sorted(set(later) & set(earlier))
        return np.array([(later[s] - earlier[s]) * 1e-6 for s in common])

    report = LatencyReport(images=len(images), frames=len(set(frames) & set(images)))
    report.stages = {"hps": differences(params, published), "dynamics": differences(frames, params),
                     "end_to_end": differences(frames, published)}
    report.processing = {name: np.array(values) for name, values in processing.items()}
    return report
