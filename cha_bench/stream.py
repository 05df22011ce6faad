"""`cha bench stream`: the compact avatar stream per coding choice, and across two hosts (--hosts).

Frames: bags/demo_avatar.npz animated by the dynamics node's algorithm (GarmentAnimator, solver
network+global by default) on bags/demo's recorded body parameters (168 frames at 30 Hz: a turn on
the spot, then walking). Per coding choice (cha_core.stream.StreamConfig): bytes per frame (mean
over all frames, keyframes included; keyframe and predicted frames apart), Mbit/s at 30 fps,
garment and body error against the full frame (per vertex, mean / max mm), encode and decode ms
per frame (the sender's and the receiver's CPU cost; one process, this machine). The first row
is the full AvatarFrame message for reference. Writes out/bench/stream/stream_codecs.png.

--hosts runs cha_bench.stream_hosts: sender and receiver graphs in two network namespaces with an
impaired link (root only).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cha_bench.common import REPO_ROOT
from cha_core.stream import StreamConfig, StreamDecoder, StreamEncoder
from cha_bench.stream_frames import DemoFrames, FPS, demo_frames_cached

CHOICES: dict[str, dict] = {
    "default": {},
    "no basis (residual only)": {"basis_ratio": 0.0},
    "basis 0.05": {"basis_ratio": 0.05},
    "no dead zone": {"dead_zone_m": 0.0},
    "residual 4 mm, dead zone 4": {"residual_step_m": 4e-3, "dead_zone_m": 4e-3},
    "coefficients 1 mm": {"coefficient_step_m": 1e-3},
    "velocity prediction 0.5": {"velocity": 0.5},
    "keyframe every 2 s": {"keyframe_interval": 60},
    "keyframes only": {"predict": False},
    "lzma": {"compressor": "lzma", "level": 6},
    "zlib": {"compressor": "zlib", "level": 9},
    "zstd level 3": {"level": 3},
}
"""Coding choices measured: StreamConfig fields that differ from the default."""


@dataclass
class CodingResult:
    name: str
    bytes_per_frame: np.ndarray
    keyframes: np.ndarray
    garment_error_mm: np.ndarray
    body_error_mm: np.ndarray
    encode_ms: np.ndarray
    decode_ms: np.ndarray

    @property
    def mbit_per_s(self) -> float:
        return float(self.bytes_per_frame.mean() * 8 * FPS / 1e6)

    def row(self) -> str:
        keyed = self.bytes_per_frame[self.keyframes]
        predicted = self.bytes_per_frame[~self.keyframes]
        return (f"{self.name:<28} {self.bytes_per_frame.mean():>8.0f} {keyed.mean() if keyed.size else 0:>8.0f} "
                f"{predicted.mean() if predicted.size else 0:>8.0f} {self.mbit_per_s:>7.3f} "
                f"{self.garment_error_mm.mean():>6.2f} {self.garment_error_mm.max():>6.2f} "
                f"{self.body_error_mm.mean():>6.3f} {self.body_error_mm.max():>6.3f} "
                f"{self.encode_ms.mean():>7.1f} {self.decode_ms.mean():>7.1f}")


TABLE_HEADER = (f"{'coding':<28} {'B/frame':>8} {'key B':>8} {'pred B':>8} {'Mbit/s':>7} "
                f"{'g mean':>6} {'g max':>6} {'b mean':>6} {'b max':>6} {'enc ms':>7} {'dec ms':>7}")


def measure(frames: DemoFrames, name: str, config: StreamConfig) -> CodingResult:
    """Code every frame with config and decode it; errors per vertex against the full frame (mm)."""
    encoder, decoder = StreamEncoder(frames.avatar, config), StreamDecoder(frames.avatar)
    sizes, keyframes, garment_errors, body_errors, encode_ms, decode_ms = [], [], [], [], [], []
    for params, body, garments in zip(frames.params, frames.bodies, frames.garments):
        started = time.perf_counter()
        encoded = encoder.encode(params, garments)
        encoded_at = time.perf_counter()
        decoded = decoder.decode(encoded.payload)
        decode_ms.append(1e3 * (time.perf_counter() - encoded_at))
        encode_ms.append(1e3 * (encoded_at - started))
        sizes.append(len(encoded.payload))
        keyframes.append(encoded.keyframe)
        garment_errors.append(np.linalg.norm(np.concatenate(decoded.garments) - np.concatenate(garments), axis=1))
        body_errors.append(np.linalg.norm(decoded.body - body, axis=1))
    return CodingResult(name, np.array(sizes, np.float64), np.array(keyframes), 1e3 * np.concatenate(garment_errors),
                        1e3 * np.concatenate(body_errors), np.array(encode_ms), np.array(decode_ms))


def full_frame_result(frames: DemoFrames) -> CodingResult:
    """The reference row: the serialized cha_msgs/AvatarFrame (float32 vertices, exact)."""
    from rclpy.serialization import serialize_message

    from cha_ros.conversions import avatar_frame_to_msg, ns_to_stamp

    sizes, encode_ms = [], []
    for index, (body, garments, stamp) in enumerate(zip(frames.bodies, frames.garments, frames.stamps_ns)):
        started = time.perf_counter()
        raw = serialize_message(avatar_frame_to_msg(frames.avatar, index, body, garments, [], [], ns_to_stamp(stamp)))
        encode_ms.append(1e3 * (time.perf_counter() - started))
        sizes.append(len(raw))
    count = len(sizes)
    return CodingResult("full AvatarFrame (float32)", np.array(sizes, np.float64), np.ones(count, bool),
                        np.zeros(1), np.zeros(1), np.array(encode_ms), np.zeros(count))


def plot(results: list[CodingResult], path: Path) -> None:
    from cha_core.plotting import pyplot

    plt = pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    coded = [result for result in results if result.name != "full AvatarFrame (float32)"]
    figure, axes = plt.subplots(1, 2, figsize=(14, 5))
    for result in coded:
        axes[0].scatter(result.mbit_per_s, result.garment_error_mm.mean(), label=result.name)
        axes[0].annotate(result.name, (result.mbit_per_s, result.garment_error_mm.mean()), fontsize=7)
    axes[0].axvline(0.5, color="grey", linestyle="--", linewidth=0.8)
    axes[0].axhline(2.0, color="grey", linestyle="--", linewidth=0.8)
    axes[0].set(xlabel="Mbit/s at 30 fps", ylabel="mean garment error, mm",
                title="coding choices (goal: left of 0.5 Mbit/s, below 2 mm)")
    default = coded[0]
    axes[1].plot(default.bytes_per_frame, linewidth=0.8, label="bytes per frame")
    axes[1].scatter(np.flatnonzero(default.keyframes), default.bytes_per_frame[default.keyframes], color="red",
                    s=10, label="keyframes")
    axes[1].set(xlabel="frame", ylabel="bytes", title=f"{default.name}: payload per frame")
    axes[1].legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench stream", description=__doc__.split("\n")[0])
    parser.add_argument("--solver", default="network+global", help="garment solver animating the demo")
    parser.add_argument("--recompute", action="store_true",
                        help="animate the demo again instead of reading OUT/demo_frames_SOLVER.npz")
    parser.add_argument("--choices", help="comma-separated coding choices (default: all of CHOICES)")
    parser.add_argument("--hosts", action="store_true",
                        help="also run sender and receiver in two network namespaces (root; cha_bench.stream_hosts)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench/stream")
    args, rest = parser.parse_known_args(argv)
    if args.hosts:
        from cha_bench import stream_hosts

        return stream_hosts.main(rest + ["--out", str(args.out)])
    if rest:
        parser.error(f"unrecognized arguments: {rest}")
    names = list(CHOICES) if not args.choices else [name.strip() for name in args.choices.split(",")]
    unknown = [name for name in names if name not in CHOICES]
    if unknown:
        parser.error(f"unknown coding choices {unknown}; choices: {list(CHOICES)}")
    frames = demo_frames_cached(args.solver, args.out, args.recompute)
    results = [full_frame_result(frames)]
    for name in tqdm(names, desc="coding choices"):
        results.append(measure(frames, name, StreamConfig(**CHOICES[name])))
    print(f"\n{len(frames.params)} frames of bags/demo, bags/demo_avatar.npz ({sum(len(g) for g in frames.garments[0])} "
          f"garment + {len(frames.bodies[0])} body vertices), solver {args.solver}; errors per vertex vs the full "
          f"frame (mm; g = garments, b = body); keyframe every {StreamConfig().keyframe_interval} frames unless stated")
    print(TABLE_HEADER)
    print("-" * len(TABLE_HEADER))
    for result in results:
        print(result.row())
    plot(results, args.out / "stream_codecs.png")
    print(f"\nplot: {args.out / 'stream_codecs.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
