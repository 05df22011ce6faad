"""Inference speed of the dynamics network: ms per frame for T-shirt + pants together.

`outfit_motion(total_vertices)` builds one data-engine subject wearing pants and a T-shirt, skins
both through a clip, and resamples the two garments to `total_vertices` vertices together (the
network sees points only, so resampling is exact for timing): fewer vertices by farthest-point
sampling, more by adding mesh-edge midpoints (skinned positions interpolate linearly along an
edge). `time_dynamics` then steps both garments through the clip with one shared prepared body
per frame, as the dynamics node does (`ClothDynamics.step_garments`: one garment after the other,
or with garment_threads > 1 both at once on their own threads), and reports the wall time split
into body preparation, then per garment feature building, the network and the end-of-step
projection. With garments on several threads those parts overlap, and their sums exceed the
wall time.

    from cha_bench.dynamics.timing import outfit_motion, time_dynamics
    motion = outfit_motion(8000)
    print(time_dynamics(ClothDynamics(), motion, threads=2))
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from cha_bench.common import Column, format_table
from cha_core.dynamics.graph import farthest_point_sampling
from cha_core.garments import MATERIAL_PRESETS

OUTFIT = ("pants", "tshirt")
SPEED_VERTEX_COUNTS = (2000, 4000, 8000, 16000)


@dataclass
class OutfitMotion:
    """Garments of one body through a clip: per garment rest (V_g, 3) and skinned positions (T, V_g, 3);
    body_vertices (T, N, 3), body_faces (M, 3), dt s."""

    names: tuple[str, ...]
    rest: list[np.ndarray]
    skinned: list[np.ndarray]
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float

    @property
    def vertex_count(self) -> int:
        return sum(len(rest) for rest in self.rest)


@dataclass(frozen=True)
class SpeedReport:
    """Mean ms per frame (all garments together) over the timed frames, and its split."""

    vertices: int
    threads: int
    garment_threads: int
    frames: int
    ms_per_frame: float
    ms_p90: float
    body_ms: float
    features_ms: float
    network_ms: float
    projection_ms: float


def _edge_midpoints(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges of triangles (F, 3)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0)


def _resample(rest: np.ndarray, skinned: np.ndarray, faces: np.ndarray, count: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """(rest (count, 3), skinned (T, count, 3)) with `count` points of a garment mesh."""
    if count <= len(rest):
        keep = np.sort(farthest_point_sampling(rest, count))
        return rest[keep], skinned[:, keep]
    edges = _edge_midpoints(faces)
    extra = edges[np.sort(farthest_point_sampling(0.5 * (rest[edges[:, 0]] + rest[edges[:, 1]]),
                                                  count - len(rest)))]
    if len(extra) < count - len(rest):
        raise ValueError(f"cannot upsample a {len(rest)}-vertex garment to {count} vertices")
    rest_extra = 0.5 * (rest[extra[:, 0]] + rest[extra[:, 1]])
    skinned_extra = 0.5 * (skinned[:, extra[:, 0]] + skinned[:, extra[:, 1]])
    return np.concatenate([rest, rest_extra]), np.concatenate([skinned, skinned_extra], axis=1)


def outfit_motion(total_vertices: int, clip: str = "cmu_131_01", frames: int = 40, seed: int = 1000
                  ) -> OutfitMotion:
    """Pants + T-shirt of subject `seed` through `frames` frames of `clip`, resampled to
    total_vertices together (shared in proportion to the garments' native vertex counts)."""
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.motion.library import load_clip
    from cha_core.data import make_subject
    from cha_core.data.subjects import tpose_joints
    from cha_core.drive.poser import AvatarPoser

    if total_vertices < 2 * len(OUTFIT) or frames < 3:
        raise ValueError(f"need total_vertices >= {2 * len(OUTFIT)} and frames >= 3")
    subject = make_subject(seed, f"dynamics-timing-{seed}", outfit=OUTFIT, anny=AnnyBody())
    motion = load_clip(clip, target_rest_joints=tpose_joints(subject.avatar))
    poser = AvatarPoser(subject.avatar)
    posed = [poser.pose(motion.params(frame)) for frame in range(min(frames, motion.frame_count))]
    meshes = [garment.mesh for garment in subject.avatar.garments]
    native = np.array([len(mesh.vertices) for mesh in meshes], np.float64)
    counts = np.floor(total_vertices * native / native.sum()).astype(int)
    counts[-1] = total_vertices - counts[:-1].sum()
    rest, skinned = [], []
    for index, (mesh, count) in enumerate(zip(meshes, counts)):
        garment_frames = np.stack([garments[index] for _, garments in posed]).astype(np.float64)
        resampled = _resample(mesh.vertices.astype(np.float64), garment_frames, mesh.faces, int(count))
        rest.append(resampled[0])
        skinned.append(resampled[1])
    return OutfitMotion(OUTFIT, rest, skinned, np.stack([body for body, _ in posed]).astype(np.float64),
                        subject.avatar.body.faces.astype(np.int64), 1.0 / float(motion.fps))


def time_dynamics(dynamics, motion: OutfitMotion, threads: int = 1, warmup: int = 3) -> SpeedReport:
    """Step every garment of `motion` through its frames with `dynamics` (a ClothDynamics) on
    `threads` torch threads; the first `warmup` frames are not timed. KNN rebuilds fall on the
    timed frames at their configured interval, so the mean includes them."""
    if len(motion.body_vertices) < warmup + 2:
        raise ValueError(f"need more than {warmup + 1} frames")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads))
    try:
        material = MATERIAL_PRESETS["cotton"]
        states = [dynamics.start(rest, material, skinned[1], motion.body_vertices[1], motion.body_faces, motion.dt,
                                 previous_positions=skinned[0])
                  for rest, skinned in zip(motion.rest, motion.skinned)]
        totals, split = [], []
        for frame in range(2, len(motion.body_vertices)):
            started = time.perf_counter()
            body = dynamics.prepare_body(motion.body_vertices[frame], motion.body_faces)
            body_seconds = time.perf_counter() - started
            dynamics.step_garments(states, body, [skinned[frame] for skinned in motion.skinned])
            total = time.perf_counter() - started
            if frame - 2 >= warmup:
                totals.append(total)
                split.append([body_seconds] + [sum(state.last_timing[part] for state in states)
                                               for part in ("features", "network", "projection")])
    finally:
        torch.set_num_threads(previous_threads)
    totals_ms, split_ms = 1000.0 * np.array(totals), 1000.0 * np.mean(split, axis=0)
    return SpeedReport(motion.vertex_count, threads, dynamics.garment_threads, len(totals), float(totals_ms.mean()),
                       float(np.percentile(totals_ms, 90)), *(float(value) for value in split_ms))


SPEED_COLUMNS = [Column("vertices", "vertices", "d", 8), Column("threads", "threads", "d", 7),
                 Column("garment threads", "garment_threads", "d", 15), Column("ms/frame", "ms_per_frame", ".1f", 9),
                 Column("p90", "ms_p90", ".1f", 7),
                 Column("fps", lambda report: 1000.0 / report.ms_per_frame, ".1f", 6),
                 Column("body", "body_ms", ".1f", 6), Column("features", "features_ms", ".1f", 8),
                 Column("network", "network_ms", ".1f", 8), Column("projection", "projection_ms", ".1f", 10)]


def format_speed(reports: list[SpeedReport]) -> str:
    return format_table(SPEED_COLUMNS, reports)


def main(argv: list[str] | None = None) -> int:
    """python -m cha_bench.dynamics.timing [--checkpoint PATH] [--vertices 2000,4000,...] [--threads 1,2]
    [--garment-threads 1,2]"""
    import argparse

    from cha_core.dynamics.inference import DEFAULT_CHECKPOINT, ClothDynamics

    parser = argparse.ArgumentParser(prog="python -m cha_bench.dynamics.timing", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    parser.add_argument("--vertices", default=",".join(map(str, SPEED_VERTEX_COUNTS)),
                        help="total garment vertices (T-shirt + pants), comma-separated")
    parser.add_argument("--threads", default="1,2", help="torch threads to time, comma-separated")
    parser.add_argument("--garment-threads", default="1,2",
                        help="garments stepped at once (ClothDynamics garment_threads), comma-separated")
    parser.add_argument("--frames", type=int, default=30, help="frames of the clip (3 warm-up frames untimed)")
    args = parser.parse_args(argv)
    variants = [ClothDynamics(args.checkpoint, garment_threads=int(value)) for value in args.garment_threads.split(",")]
    reports = []
    for count in (int(value) for value in args.vertices.split(",")):
        motion = outfit_motion(count, frames=args.frames)
        reports.extend(time_dynamics(dynamics, motion, threads=int(threads))
                       for dynamics in variants for threads in args.threads.split(","))
    print(format_speed(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
