"""Bending energy from dihedral angles with rest angles (Eq. 10)."""
from __future__ import annotations

import math

import torch

from cha_core.physics.checks import check_positions
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.topology import ClothTopology, hinge_angle


def wrapped_angle_difference(angle: torch.Tensor, rest_angle: torch.Tensor) -> torch.Tensor:
    """θ − θ̄ wrapped into [−π, π), so a hinge folded past ±π stays close to a rest angle near π."""
    return torch.remainder(angle - rest_angle + math.pi, 2.0 * math.pi) - math.pi


def hinge_bending_energy(corners: torch.Tensor, rest_angle: torch.Tensor, weight: torch.Tensor,
                         bending_stiffness: torch.Tensor) -> torch.Tensor:
    """Per-hinge energy ½ k w (θ − θ̄)² (J): corners (..., 4, 3) ordered (a, b, c, d) as in
    ClothTopology.hinges; rest_angle, weight (...,); k (N m) broadcast against (...,)."""
    angle = hinge_angle(corners[..., 0, :], corners[..., 1, :], corners[..., 2, :], corners[..., 3, :])
    delta = wrapped_angle_difference(angle, rest_angle)
    return 0.5 * bending_stiffness * weight * delta * delta


def bending_energy(x: torch.Tensor, topology: ClothTopology, params: ClothParameters) -> torch.Tensor:
    """E = ½ k Σ_e w_e (θ_e − θ̄_e)², w_e = 3‖ē_e‖² / (Ā₁ + Ā₂) (discrete-shell weight on the
    rest edge and rest face areas). x (B, V, 3) m -> (B,) J."""
    check_positions("x", x, topology.vertex_count)
    if topology.hinges.shape[0] == 0:
        return x.new_zeros(x.shape[0])
    per_hinge = hinge_bending_energy(x[:, topology.hinges], topology.rest_angle, topology.hinge_weight,
                                     params.bending_stiffness[:, None])
    return per_hinge.sum(-1)
