"""Cheap garment updates that replace a solve: collision projection of skinned positions."""
from __future__ import annotations

import numpy as np

from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.collision import body_contacts


def project_out_of_body(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                        margin: float, surface: SurfaceQuery | None = None) -> tuple[np.ndarray, int]:
    """Push points inside the body or closer than `margin` (m) to its surface out to
    closest body point + margin × outward normal (cha_core.physics.body_contacts). The normal
    is the interpolated vertex normal, so the new distance is the margin to within its tilt
    against the face (a few percent on smooth bodies); it is always outside.

    Shapes: points (P, 3), body_vertices (N, 3) m, body_faces (M, 3) outward winding.
    Returns the projected points (P, 3) float64 and how many moved.
    """
    if not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    points = np.asarray(points, np.float64)
    contact = body_contacts(points, body_vertices, body_faces, surface=surface)
    close = contact.signed_distance < margin
    projected = points.copy()
    projected[close] = contact.point[close] + margin * contact.normal[close]
    return projected, int(close.sum())


def cheap_path_deviation(simulated: np.ndarray, carried: np.ndarray, body_vertices: np.ndarray,
                         body_faces: np.ndarray, margin: float, surface: SurfaceQuery | None = None) -> float:
    """How far a simulated step left the cheap path from the same state: the largest vertex
    distance (m) between `simulated` (V, 3) and `carried` (V, 3: the previous state moved by the
    skinning delta) projected out of the body (project_out_of_body with `margin`)."""
    cheap, _ = project_out_of_body(carried, body_vertices, body_faces, margin, surface)
    return float(np.linalg.norm(np.asarray(simulated, np.float64) - cheap, axis=1).max())
