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
