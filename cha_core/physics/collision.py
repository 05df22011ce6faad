"""Body collision (Eq. 12): a cubic hinge on the signed distance to the body surface.

Contacts are found on the CPU (numpy/scipy): for each garment vertex the closest point on the
body mesh (KD-tree candidates + exact point-triangle distance, cha_core.garments.geometry), its
interpolated vertex normal and the signed distance (negative inside). The energy then uses the
distance to the tangent plane at that point, d(x) = (x − p)·n, which is differentiable in x and
equals the signed distance at the query position. With `previous_faces` the face assignment of
the previous frame is kept (previous-frame correspondence): only the closest point on that same
face of the moved body is recomputed, which avoids snapping to the wrong side of thin parts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cha_core.garments.geometry import SurfaceQuery, closest_point_on_triangles, vertex_normals
from cha_core.physics.checks import check_finite, check_positions

DEFAULT_COLLISION_MARGIN_M = 2e-3
DEFAULT_COLLISION_STIFFNESS = 1e6
"""J/m³: at 1 mm inside the margin a vertex feels 3 N, ~10⁴ times the weight of a typical cloth vertex."""


@dataclass(frozen=True)
class BodyContact:
    """Closest body point per garment vertex (numpy, float64). Shapes for P garment vertices:
    face (P,) body face index, barycentric (P, 3), point (P, 3) m, normal (P, 3) unit outward,
    signed_distance (P,) m (negative inside the body)."""

    face: np.ndarray
    barycentric: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    signed_distance: np.ndarray

    def displacement(self, body_motion: np.ndarray, body_faces: np.ndarray) -> np.ndarray:
        """(P, 3) m: how far the body point under each vertex (same face, same barycentrics) moves
        when the body vertices move by body_motion (N, 3) m; body_faces (M, 3)."""
        corners = np.asarray(body_motion, np.float64)[np.asarray(body_faces, np.int64)[self.face]]
        return np.einsum("pk,pkj->pj", self.barycentric, corners)


def body_contacts(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                  previous_faces: np.ndarray | None = None, surface: SurfaceQuery | None = None
                  ) -> BodyContact:
    """Closest points on the body for points (P, 3); body_vertices (N, 3), body_faces (M, 3).

    previous_faces (P,): keep these face assignments (previous-frame correspondence) instead
    of searching; surface: a prepared SurfaceQuery of the same body to reuse.
    """
    points = np.asarray(points, np.float64)
    body_vertices = np.asarray(body_vertices, np.float64)
    body_faces = np.asarray(body_faces, np.int64)
    check_finite("garment positions", points)
    check_finite("body_vertices", body_vertices)
    if previous_faces is None:
        surface = surface or SurfaceQuery(body_vertices, body_faces)
        _, point, face, bary = surface.nearest(points)
    else:
        face = np.asarray(previous_faces, np.int64)
        if face.shape != (len(points),):
            raise ValueError(f"previous_faces must have shape ({len(points)},), got {face.shape}")
        tri = body_vertices[body_faces[face]]
        point, bary = closest_point_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
    corner_normals = vertex_normals(body_vertices, body_faces)[body_faces[face]]
    normal = np.einsum("pk,pkj->pj", bary, corner_normals)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    offset = points - point
    distance = np.linalg.norm(offset, axis=1)
    signed = np.where(np.einsum("ij,ij->i", offset, normal) < 0, -distance, distance)
    return BodyContact(face, bary, point, normal, signed)


def hinge_penalty(distance: torch.Tensor, margin: float, stiffness: float | torch.Tensor) -> torch.Tensor:
    """k max(ε − d, 0)³ elementwise (J): zero beyond the margin ε, C² at it."""
    depth = torch.clamp(margin - distance, min=0.0)
    return stiffness * depth * depth * depth


def hinge_force(distance: torch.Tensor, margin: float, stiffness: float | torch.Tensor) -> torch.Tensor:
    """3k max(ε − d, 0)² elementwise (N): the magnitude −∂/∂d of hinge_penalty, the normal force."""
    depth = torch.clamp(margin - distance, min=0.0)
    return 3.0 * stiffness * depth * depth


def collision_energy(x: torch.Tensor, contact_points: torch.Tensor, contact_normals: torch.Tensor,
                     margin: float = DEFAULT_COLLISION_MARGIN_M,
                     stiffness: float | torch.Tensor = DEFAULT_COLLISION_STIFFNESS) -> torch.Tensor:
    """E = k Σᵢ max(ε − (xᵢ − pᵢ)·nᵢ, 0)³ per batch element.

    Shapes: x, contact_points, contact_normals (B, V, 3) (points m, unit normals); margin ε m;
    stiffness k J/m³ (scalar or (B, 1)). Returns (B,) J.
    """
    check_positions("x", x, x.shape[1])
    check_finite("contact_points", contact_points)
    check_finite("contact_normals", contact_normals)
    distance = ((x - contact_points) * contact_normals).sum(-1)
    return hinge_penalty(distance, margin, stiffness).sum(-1)
