"""Per-garment constants computed once from the rest mesh: rest edge matrices, hinges, areas.

Degenerate rest geometry is guarded rather than rejected:
- a rest triangle whose area is below DEGENERATE_AREA_M2 (zero-area or needle triangles) gets
  Dm⁻¹ = 0 and rest area 0, so it adds no membrane energy (its vertices keep the mass of their
  other faces and the mass floor);
- a hinge whose two rest faces have total area below DEGENERATE_AREA_M2, or whose rest edge has
  zero length, gets bending weight 0;
- edges shared by more than two faces (non-manifold) give one hinge per pair of those faces.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import torch

from cha_core.physics.checks import check_finite

DEGENERATE_AREA_M2 = 1e-12
MASS_FLOOR_KG = 1e-6
"""Every vertex weighs at least this much, so zero density (or a vertex on degenerate faces
only) keeps the inertia term positive definite and the solver finite."""


@dataclass(frozen=True)
class ClothTopology:
    """Rest-state constants of one garment mesh (torch, float64 unless converted with `to`).

    Shapes: V vertices, F faces, H hinges.
        rest_vertices (V, 3); faces (F, 3) int64;
        rest_area (F,) m² (0 for degenerate rest triangles);
        dm_inverse (F, 2, 2): inverse of the rest edge matrix in each triangle's own 2-D frame
            (0 for degenerate rest triangles);
        hinges (H, 4) int64: edge vertices a, b, then the opposite vertex of each face;
        rest_angle (H,) rad: signed dihedral angle of the rest mesh (atan2, in (-π, π]);
        hinge_weight (H,): 3‖e‖² / (A₁ + A₂), dimensionless (0 for degenerate hinges);
        vertex_area (V,) m²: a third of the rest area of every face around the vertex.
    """

    rest_vertices: torch.Tensor
    faces: torch.Tensor
    rest_area: torch.Tensor
    dm_inverse: torch.Tensor
    hinges: torch.Tensor
    rest_angle: torch.Tensor
    hinge_weight: torch.Tensor
    vertex_area: torch.Tensor

    @property
    def vertex_count(self) -> int:
        return int(self.rest_vertices.shape[0])

    @classmethod
    def from_mesh(cls, rest_vertices: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor
                  ) -> "ClothTopology":
        """Build from rest vertices (V, 3) metres and faces (F, 3) vertex indices."""
        vertices = torch.as_tensor(np.asarray(rest_vertices, np.float64) if not isinstance(
            rest_vertices, torch.Tensor) else rest_vertices.detach().double())
        faces_np = np.asarray(faces.cpu().numpy() if isinstance(faces, torch.Tensor) else faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"rest_vertices must have shape (V, 3), got {tuple(vertices.shape)}")
        check_finite("rest_vertices", vertices)
        if faces_np.ndim != 2 or faces_np.shape[1] != 3 or len(faces_np) == 0:
            raise ValueError(f"faces must have shape (F, 3) with F > 0, got {faces_np.shape}")
        if faces_np.min() < 0 or faces_np.max() >= len(vertices):
            raise ValueError(f"faces index outside [0, {len(vertices)})")
        faces_t = torch.as_tensor(faces_np.astype(np.int64))
        rest_area, dm_inverse = _rest_frames(vertices, faces_t)
        hinges = torch.as_tensor(_hinges(faces_np), dtype=torch.int64).reshape(-1, 4)
        rest_angle = dihedral_angle(vertices[None], hinges)[0]
        hinge_weight = _hinge_weights(vertices, faces_np, hinges, rest_area)
        vertex_area = torch.zeros(len(vertices), dtype=torch.float64)
        for corner in range(3):
            vertex_area.index_add_(0, faces_t[:, corner], rest_area / 3.0)
        return cls(vertices, faces_t, rest_area, dm_inverse, hinges, rest_angle, hinge_weight, vertex_area)

    def to(self, dtype: torch.dtype) -> "ClothTopology":
        """A copy with the floating tensors in `dtype` (indices stay int64)."""
        return ClothTopology(self.rest_vertices.to(dtype), self.faces, self.rest_area.to(dtype),
                             self.dm_inverse.to(dtype), self.hinges, self.rest_angle.to(dtype),
                             self.hinge_weight.to(dtype), self.vertex_area.to(dtype))

    def vertex_masses(self, density: torch.Tensor) -> torch.Tensor:
        """(B, V) kg: density (B,) kg/m² × vertex area, floored at MASS_FLOOR_KG."""
        density = torch.as_tensor(density, dtype=self.vertex_area.dtype).reshape(-1, 1)
        return (density * self.vertex_area[None]).clamp(min=MASS_FLOOR_KG)


def _rest_frames(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    corners = vertices[faces]
    edge1, edge2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    cross = torch.linalg.cross(edge1, edge2)
    double_area = torch.linalg.norm(cross, dim=1)
    length1 = torch.linalg.norm(edge1, dim=1)
    degenerate = (0.5 * double_area < DEGENERATE_AREA_M2) | (length1 < 1e-12)
    safe_length1 = torch.where(degenerate, torch.ones_like(length1), length1)
    axis_u = edge1 / safe_length1[:, None]
    normal = cross / torch.where(degenerate, torch.ones_like(double_area), double_area)[:, None]
    axis_w = torch.linalg.cross(normal, axis_u)
    edge_matrix = torch.stack([torch.stack([length1, (edge2 * axis_u).sum(1)], 1),
                               torch.stack([torch.zeros_like(length1), (edge2 * axis_w).sum(1)], 1)], 1)
    safe_matrix = torch.where(degenerate[:, None, None], torch.eye(2, dtype=vertices.dtype), edge_matrix)
    dm_inverse = torch.where(degenerate[:, None, None], torch.zeros_like(edge_matrix),
                             torch.linalg.inv(safe_matrix))
    rest_area = torch.where(degenerate, torch.zeros_like(double_area), 0.5 * double_area)
    return rest_area, dm_inverse


def _hinges(faces: np.ndarray) -> np.ndarray:
    """(H, 4) rows (a, b, c, d): faces i, j share edge (a, b); c, d are their third vertices."""
    edge_faces: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for face in faces:
        for corner in range(3):
            a, b, c = int(face[corner]), int(face[(corner + 1) % 3]), int(face[(corner + 2) % 3])
            edge_faces.setdefault((min(a, b), max(a, b)), []).append((a, b, c))
    rows = []
    for sharing in edge_faces.values():
        for (a, b, c), (_, _, d) in combinations(sharing, 2):
            if len({a, b, c, d}) == 4:
                rows.append((a, b, c, d))
    return np.asarray(rows, np.int64)


def _hinge_weights(vertices: torch.Tensor, faces: np.ndarray, hinges: torch.Tensor,
                   rest_area: torch.Tensor) -> torch.Tensor:
    if len(hinges) == 0:
        return torch.zeros(0, dtype=vertices.dtype)
    face_of = {}
    for index, face in enumerate(faces):
        face_of.setdefault(frozenset(int(v) for v in face), index)
    rows = hinges.numpy()
    first = torch.as_tensor([face_of[frozenset((a, b, c))] for a, b, c, _ in rows])
    second = torch.as_tensor([face_of[frozenset((a, b, d))] for a, b, _, d in rows])
    area_sum = rest_area[first] + rest_area[second]
    edge_length_sq = ((vertices[hinges[:, 0]] - vertices[hinges[:, 1]]) ** 2).sum(1)
    degenerate = (area_sum < DEGENERATE_AREA_M2) | (rest_area[first] == 0) | (rest_area[second] == 0)
    safe_area = torch.where(degenerate, torch.ones_like(area_sum), area_sum)
    return torch.where(degenerate, torch.zeros_like(area_sum), 3.0 * edge_length_sq / safe_area)


def dihedral_angle(positions: torch.Tensor, hinges: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angle (B, H) rad of hinges (H, 4) in positions (B, V, 3).

    θ = atan2((n₁ × n₂)·e, (n₁·n₂)‖e‖) with n₁ = e × (x_c − x_a), n₂ = (x_d − x_a) × e, e = x_b − x_a;
    0 for a flat hinge, ±π fully folded. Both arguments of atan2 scale alike, so no normal is
    normalised; a degenerate hinge (either face of zero area, or zero edge) gives 0 with zero
    gradient (the double-where keeps NaN out of the backward pass).
    """
    corners = positions[:, hinges]
    xa, xb, xc, xd = corners.unbind(2)
    return hinge_angle(xa, xb, xc, xd)


def hinge_angle(xa: torch.Tensor, xb: torch.Tensor, xc: torch.Tensor, xd: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angle (...,) of hinges given corner positions (..., 3) (see dihedral_angle)."""
    edge = xb - xa
    normal1 = torch.linalg.cross(edge, xc - xa)
    normal2 = torch.linalg.cross(xd - xa, edge)
    edge_length = torch.sqrt((edge * edge).sum(-1) + 1e-30)
    sine = (torch.linalg.cross(normal1, normal2) * edge).sum(-1)
    cosine = (normal1 * normal2).sum(-1) * edge_length
    scale = (normal1 * normal1).sum(-1) * (normal2 * normal2).sum(-1) * edge_length ** 2
    degenerate = scale <= 1e-40
    sine = torch.where(degenerate, torch.zeros_like(sine), sine)
    cosine = torch.where(degenerate, torch.ones_like(cosine), cosine)
    return torch.atan2(sine, cosine)
