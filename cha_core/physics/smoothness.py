"""Normal smoothness (Eq. 13): neighbouring faces should have similar normals."""
from __future__ import annotations

import torch

from cha_core.physics.checks import check_positions

from cha_core.physics.topology import ClothTopology


def safe_unit(vectors: torch.Tensor, eps: float = 1e-20) -> torch.Tensor:
    """v / ‖v‖ with a guarded norm: a zero vector stays (nearly) zero with a finite gradient."""
    return vectors / torch.sqrt((vectors * vectors).sum(-1, keepdim=True) + eps)


def normal_smoothness_energy(x: torch.Tensor, topology: ClothTopology, weight: float = 1.0) -> torch.Tensor:
    """E = w Σ_e ‖n̂₁ − n̂₂‖² over the hinges (faces sharing an edge), n̂ the unit face normals
    oriented as in dihedral_angle (so a flat hinge gives 0, a fully folded one 4).
    x (B, V, 3) -> (B,) (dimensionless × w)."""
    check_positions("x", x, topology.vertex_count)
    if topology.hinges.shape[0] == 0:
        return x.new_zeros(x.shape[0])
    xa, xb, xc, xd = x[:, topology.hinges].unbind(2)
    edge = xb - xa
    normal1 = safe_unit(torch.linalg.cross(edge, xc - xa))
    normal2 = safe_unit(torch.linalg.cross(xd - xa, edge))
    difference = normal1 - normal2
    return weight * (difference * difference).sum((-1, -2))
