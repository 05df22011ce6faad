"""What the planner looks at: garment fit and layer overlap (once per avatar, canonical pose),
body motion and camera visibility (every frame)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cha_core.avatar.model import Avatar, GarmentData
from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.checks import check_finite
from cha_core.render.camera import Camera

from cha_core.effects.config import EffectsConfig


@dataclass(frozen=True)
class GarmentFit:
    """Distance (m) of a garment's rest vertices to the canonical body: median, 95th percentile, max."""

    name: str
    median_m: float
    p95_m: float
    max_m: float


@dataclass(frozen=True)
class LayerOverlap:
    """Where `outer` lies over `inner` in the canonical pose.

    vertex_fraction: share of outer vertices with the inner surface between them and the body,
    closer than overlap_distance_m; extent_m: vertical (y) extent of those vertices, m;
    min_gap_m: smallest distance from an overlapping outer vertex to the inner surface, m."""

    outer: str
    inner: str
    vertex_fraction: float
    extent_m: float
    min_gap_m: float

    @property
    def overlaps(self) -> bool:
        return self.vertex_fraction > 0.0


@dataclass(frozen=True)
class LayerGap:
    """How far `outer` is from `inner` in the current (posed) state.

    closest_m: smallest distance to the inner surface over the outer vertices that are nearer to
    it than to the body (inf when there are none), m; reach_m: how much the two garments can
    close in the coming frame, m (twice the frame time × the fastest of the two garments and
    the body)."""

    outer: str
    inner: str
    closest_m: float
    reach_m: float


@dataclass(frozen=True)
class AvatarAnalysis:
    """Static analysis of one avatar: fits by garment name, overlaps of every ordered
    (outer, inner) pair, and the simulation order (inner layers first)."""

    fits: dict[str, GarmentFit]
    overlaps: list[LayerOverlap]
    order: list[str]

    def overlap(self, outer: str, inner: str) -> LayerOverlap | None:
        return next((o for o in self.overlaps if o.outer == outer and o.inner == inner), None)


def garment_fit(garment: GarmentData, body: SurfaceQuery) -> GarmentFit:
    distance = np.abs(body.signed_distance(garment.mesh.vertices.astype(np.float64)))
    return GarmentFit(garment.name, float(np.median(distance)), float(np.percentile(distance, 95)),
                      float(distance.max()))


def layer_overlap(outer: GarmentData, inner: GarmentData, body: SurfaceQuery, overlap_distance_m: float
                  ) -> LayerOverlap:
    """Overlap of `outer` over `inner` (canonical pose, y up)."""
    points = outer.mesh.vertices.astype(np.float64)
    to_body = np.abs(body.signed_distance(points))
    inner_query = SurfaceQuery(inner.mesh.vertices.astype(np.float64), inner.mesh.faces)
    to_inner = np.abs(inner_query.signed_distance(points))
    over = (to_inner < overlap_distance_m) & (to_inner < to_body)
    if not over.any():
        return LayerOverlap(outer.name, inner.name, 0.0, 0.0, float(to_inner.min()))
    heights = points[over, 1]
    return LayerOverlap(outer.name, inner.name, float(over.mean()), float(heights.max() - heights.min()),
                        float(to_inner[over].min()))


def layer_gap(outer: str, outer_points: np.ndarray, inner: str, inner_points: np.ndarray, inner_faces: np.ndarray,
              body: SurfaceQuery, reach_m: float) -> LayerGap:
    """LayerGap of outer_points (V, 3) over the inner garment (inner_points (W, 3), inner_faces) at
    the body `body`, with the given reach (m). The vertices counted are those the joint solver
    would keep outside the inner garment (cha_core.physics.layered) if they were close enough."""
    if not reach_m >= 0:
        raise ValueError(f"reach_m must be >= 0, got {reach_m}")
    points = np.asarray(outer_points, np.float64)
    to_inner = np.abs(SurfaceQuery(np.asarray(inner_points, np.float64), inner_faces).signed_distance(points))
    nearer_inner = to_inner < np.abs(body.signed_distance(points))
    closest = float(to_inner[nearer_inner].min()) if nearer_inner.any() else float("inf")
    return LayerGap(outer, inner, closest, float(reach_m))


def layer_gaps(analysis: AvatarAnalysis, positions: dict[str, np.ndarray], faces: dict[str, np.ndarray],
               body: SurfaceQuery, speeds: dict[str, float], body_speed: float, dt: float
               ) -> dict[tuple[str, str], LayerGap]:
    """LayerGap of every layered pair apart in the canonical pose (the pairs the planner judges
    by their posed gap) at the garments' positions {name: (V, 3)} (faces {name: (F, 3)}) against
    the body `body`; the reach is 2 dt × the largest of the two garments' max vertex speeds
    (speeds {name: m/s}; a missing one counts as body_speed) and the body's max speed (m/s)."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    return {(o.outer, o.inner): layer_gap(o.outer, positions[o.outer], o.inner, positions[o.inner], faces[o.inner],
                                          body, 2.0 * dt * max(speeds.get(o.outer, body_speed),
                                                               speeds.get(o.inner, body_speed), body_speed))
            for o in analysis.overlaps if not o.overlaps}


def analyze_garments(body_vertices: np.ndarray, body_faces: np.ndarray, garments: list[GarmentData],
                     config: EffectsConfig | None = None) -> AvatarAnalysis:
    """Fit of every garment and overlap of every layered pair, in the canonical pose.

    body_vertices (N, 3) m and body_faces (M, 3) (outward winding) of the canonical body.
    The outer garment of a pair has the higher `layer`; on equal layers the looser one
    (larger median distance to the body). Garment names must be unique.
    """
    config = config or EffectsConfig()
    names = [garment.name for garment in garments]
    if len(set(names)) != len(names):
        raise ValueError(f"garment names must be unique, got {names}")
    body_vertices = np.asarray(body_vertices, np.float64)
    check_finite("body_vertices", body_vertices)
    body = SurfaceQuery(body_vertices, np.asarray(body_faces, np.int64))
    fits = {garment.name: garment_fit(garment, body) for garment in garments}
    rank = {g.name: (g.layer, fits[g.name].median_m) for g in garments}
    ordered = sorted(garments, key=lambda g: rank[g.name])
    overlaps = [layer_overlap(outer, inner, body, config.overlap_distance_m)
                for index, outer in enumerate(ordered) for inner in ordered[:index]]
    return AvatarAnalysis(fits, overlaps, [g.name for g in ordered])


def analyze_avatar(avatar: Avatar, config: EffectsConfig | None = None) -> AvatarAnalysis:
    """analyze_garments() of a validated avatar's canonical body and garments."""
    avatar.validate()
    return analyze_garments(avatar.body.vertices, avatar.body.faces, avatar.garments, config)


@dataclass(frozen=True)
class BodyMotion:
    """Body vertex speeds (m/s) between the last two frames and the largest acceleration (m/s²)
    over the last three (NaN with only two frames)."""

    max_speed: float
    mean_speed: float
    max_acceleration: float


def body_motion(frames: list[np.ndarray], dt: float) -> BodyMotion | None:
    """Motion of the body from its last frames (oldest first), each (N, 3) m; None with fewer than two."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    if len(frames) < 2:
        return None
    recent = [np.asarray(frame, np.float64) for frame in frames[-3:]]
    for index, frame in enumerate(recent):
        check_finite(f"body frame {index}", frame)
        if frame.shape != recent[-1].shape:
            raise ValueError(f"body frames differ in shape: {frame.shape} vs {recent[-1].shape}")
    speed = np.linalg.norm(recent[-1] - recent[-2], axis=1) / dt
    acceleration = float("nan")
    if len(recent) == 3:
        acceleration = float(np.linalg.norm(recent[2] - 2.0 * recent[1] + recent[0], axis=1).max() / dt ** 2)
    return BodyMotion(float(speed.max()), float(speed.mean()), acceleration)


def max_vertex_speed(x_current: np.ndarray, x_previous: np.ndarray, dt: float) -> float:
    """Largest vertex speed (m/s) between two states (V, 3)."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    return float(np.linalg.norm(np.asarray(x_current, np.float64) - np.asarray(x_previous, np.float64),
                                axis=1).max() / dt)


def view_fraction(camera: Camera, points: np.ndarray, margin_px: float) -> float:
    """Share of points (N, 3) in front of the camera (near < z < far) that project inside the
    image grown by margin_px on every side (0: the garment is out of view; occlusion is ignored)."""
    points = np.asarray(points, np.float64)
    check_finite("garment points", points)
    pixels, depth = camera.project(points)
    in_depth = (depth > camera.near) & (depth < camera.far)
    with np.errstate(invalid="ignore"):
        inside = (in_depth & (pixels[:, 0] >= -margin_px) & (pixels[:, 0] <= camera.width - 1 + margin_px)
                  & (pixels[:, 1] >= -margin_px) & (pixels[:, 1] <= camera.height - 1 + margin_px))
    return float(inside.mean()) if len(points) else 0.0
