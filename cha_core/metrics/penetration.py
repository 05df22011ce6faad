"""ε_c and penetration depth: garment vertices against the body surface.

Two collision-rate definitions are in use (ENVIRONMENT.md, "Metric definitions"): GAPS counts
vertices with signed distance < 0 (inside the body); HOOD counts vertices closer than 1 mm to
the body or inside it (signed distance < 1 mm). Both are provided, named; tables must say which.
Signed distances come from the closest point on the body mesh, negative inside (the sign from
the interpolated vertex normal at that point; the body must be wound outward).
"""
from __future__ import annotations

import numpy as np

from cha_core.physics.collision import body_contacts

HOOD_THRESHOLD_M = 1e-3


def signed_distances(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray) -> np.ndarray:
    """(P,) signed distance in metres of points (P, 3) to the body mesh (negative inside)."""
    return body_contacts(points, body_vertices, body_faces).signed_distance


def collision_rate_gaps(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray) -> float:
    """ε_c (GAPS): percentage of garment vertices inside the body (signed distance < 0)."""
    return float(100.0 * np.mean(signed_distances(points, body_vertices, body_faces) < 0.0))


def collision_rate_hood(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                        threshold: float = HOOD_THRESHOLD_M) -> float:
    """ε_c (HOOD): percentage of garment vertices with signed distance < threshold (1 mm)."""
    return float(100.0 * np.mean(signed_distances(points, body_vertices, body_faces) < threshold))


def max_penetration_depth(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray) -> float:
    """Deepest garment vertex inside the body, metres (0 when none is inside)."""
    return float(max(0.0, -signed_distances(points, body_vertices, body_faces).min()))
