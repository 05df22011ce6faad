"""Accuracy of the avatar a session built and animated, against the ground truth of the bag it
replayed (`/gt/avatar`: the subject in its canonical pose; `/gt/avatar_frame`: posed meshes).

- canonical: for each built garment, the distance of its rest-state vertices to the true
  garments' surfaces (all true garments merged: which true garment a built one matches is not
  assumed), mean and 90th percentile, mm;
- animated: for each animated frame with a ground-truth frame at the same stamp, the mean
  distance of all animated garment vertices to the true posed garments' surfaces, mm.

Both are one-sided (built → true): they say how far the built cloth is from real cloth, not
how much of the real cloth was built. `cha demo` prints this table for bags/demo.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cha_core.avatar import Avatar
from cha_core.garments.geometry import SurfaceQuery
from cha_ros.bag import BagReader
from cha_ros.conversions import avatar_frame_vertices, avatar_from_msg, stamp_to_ns


def garment_surface(avatar: Avatar, vertices: list[np.ndarray] | None = None) -> SurfaceQuery:
    """The avatar's garments merged into one surface, at their rest positions or at the given
    per-garment (N_g, 3) vertices (a posed frame's)."""
    garments = avatar.garments
    if not garments:
        raise ValueError(f"avatar {avatar.avatar_id!r} has no garments")
    vertices = [garment.mesh.vertices for garment in garments] if vertices is None else vertices
    offsets = np.cumsum([0] + [len(garment.mesh.vertices) for garment in garments[:-1]])
    return SurfaceQuery(np.concatenate(vertices).astype(np.float64),
                        np.concatenate([garment.mesh.faces + offset for garment, offset in zip(garments, offsets)]))


@dataclass
class AvatarAccuracy:
    """avatar_id of the built avatar; canonical_mm {garment: (mean, p90)}; animated_mm
    [(stamp ns, mean)] over the frames with ground truth, in stamp order."""

    avatar_id: str
    canonical_mm: dict[str, tuple[float, float]]
    animated_mm: list[tuple[int, float]]

    def table(self) -> str:
        lines = [f"avatar {self.avatar_id!r} against the bag's ground truth (built -> true garment surfaces)",
                 f"{'garment':<16} {'canonical mean mm':>18} {'p90 mm':>8}"]
        lines += [f"{name:<16} {mean:>18.1f} {p90:>8.1f}" for name, (mean, p90) in self.canonical_mm.items()]
        if self.animated_mm:
            values = np.array([value for _, value in self.animated_mm])
            lines.append(f"animated: {len(values)} frames with ground truth, mean distance first {values[0]:.1f} mm, "
                         f"median {np.median(values):.1f} mm, last {values[-1]:.1f} mm")
        else:
            lines.append("animated: no animated frame has a ground-truth frame at its stamp")
        return "\n".join(lines)


def avatar_accuracy(session: str | Path, bag: str | Path) -> AvatarAccuracy | None:
    """Accuracy of the last avatar on the session's /avatar; None when the session has no avatar
    or the bag no /gt/avatar."""
    built_msg = None
    frames: dict[int, object] = {}
    for topic, type_name, _, raw in BagReader(session).messages(["/avatar", "/avatar_frame"]):
        msg = BagReader.deserialize(type_name, raw)
        if topic == "/avatar":
            built_msg, frames = msg, {}
        elif built_msg is not None and (msg.avatar_id, msg.avatar_version) == (built_msg.avatar_id, built_msg.version):
            frames[stamp_to_ns(msg.header.stamp)] = msg
    truth_msg, true_frames = None, {}
    for topic, type_name, _, raw in BagReader(bag).messages(["/gt/avatar", "/gt/avatar_frame"]):
        msg = BagReader.deserialize(type_name, raw)
        if topic == "/gt/avatar":
            truth_msg = msg
        else:
            true_frames[stamp_to_ns(msg.header.stamp)] = msg
    if built_msg is None or truth_msg is None:
        return None
    built, truth = avatar_from_msg(built_msg), avatar_from_msg(truth_msg)
    true_rest = garment_surface(truth)
    canonical = {}
    for garment in built.garments:
        distance = 1e3 * np.abs(true_rest.nearest(garment.mesh.vertices.astype(np.float64))[0])
        canonical[garment.name] = (float(distance.mean()), float(np.quantile(distance, 0.9)))
    animated = []
    for stamp in sorted(set(frames) & set(true_frames)):
        _, garments = avatar_frame_vertices(frames[stamp])
        _, true_garments = avatar_frame_vertices(true_frames[stamp])
        surface = garment_surface(truth, true_garments)
        distance = np.abs(surface.nearest(np.concatenate(garments).astype(np.float64))[0])
        animated.append((stamp, float(1e3 * distance.mean())))
    return AvatarAccuracy(built.avatar_id, canonical, animated)
