"""Garment–garment separation (Eq. 20): an outer layer stays a margin outside the inner one.

Correspondences (inner face and barycentric per outer vertex) come from inner_correspondence
(CPU, once per frame); the energy is differentiable in both layers' positions.
"""
from __future__ import annotations

import numpy as np
import torch

from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.checks import check_finite, check_positions
from cha_core.physics.collision import hinge_penalty
from cha_core.physics.smoothness import safe_unit

DEFAULT_LAYER_MARGIN_M = 2e-3


def inner_correspondence(outer_points: np.ndarray, inner_vertices: np.ndarray, inner_faces: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Closest inner-garment face (P,) and barycentrics (P, 3) for outer points (P, 3)."""
    check_finite("outer garment positions", np.asarray(outer_points))
    check_finite("inner garment positions", np.asarray(inner_vertices))
    _, _, face, bary = SurfaceQuery(inner_vertices, inner_faces).nearest(outer_points)
    return face, bary


def separation_energy(outer_x: torch.Tensor, inner_x: torch.Tensor, inner_faces: torch.Tensor,
                      face: torch.Tensor, barycentric: torch.Tensor,
                      margin: float = DEFAULT_LAYER_MARGIN_M, stiffness: float = 1e6) -> torch.Tensor:
    """E = k Σᵢ max(ε − (oᵢ − pᵢ)·n̂ᵢ, 0)³, pᵢ the barycentric point on inner face fᵢ, n̂ᵢ that
    face's unit normal (inner faces wound outward).

    Shapes: outer_x (B, P, 3), inner_x (B, Q, 3), inner_faces (G, 3), face (P,) int64,
    barycentric (P, 3). Returns (B,) J.
    """
    check_positions("outer_x", outer_x, outer_x.shape[1])
    check_positions("inner_x", inner_x, inner_x.shape[1])
    corners = inner_x[:, inner_faces[face]]
    point = (barycentric.to(inner_x.dtype)[None, :, :, None] * corners).sum(2)
    normal = safe_unit(torch.linalg.cross(corners[:, :, 1] - corners[:, :, 0],
                                          corners[:, :, 2] - corners[:, :, 0]))
    distance = ((outer_x - point) * normal).sum(-1)
    return hinge_penalty(distance, margin, stiffness).sum(-1)
