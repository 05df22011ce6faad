"""StVK membrane energy (Eq. 16), in named steps: deformation gradient -> Green strain ->
energy density × rest area × thickness."""
from __future__ import annotations

import torch

from cha_core.physics.checks import check_positions

from cha_core.physics.parameters import ClothParameters
from cha_core.physics.topology import ClothTopology


def deformation_gradient(corners: torch.Tensor, dm_inverse: torch.Tensor) -> torch.Tensor:
    """F = [x₁ − x₀, x₂ − x₀] Dm⁻¹: (..., 3, 2) from triangle corners (..., 3, 3) and (..., 2, 2)."""
    edges = torch.stack([corners[..., 1, :] - corners[..., 0, :],
                         corners[..., 2, :] - corners[..., 0, :]], dim=-1)
    return edges @ dm_inverse


def green_strain(gradient: torch.Tensor) -> torch.Tensor:
    """G = ½ (Fᵀ F − I): (..., 2, 2) from F (..., 3, 2)."""
    identity = torch.eye(2, dtype=gradient.dtype, device=gradient.device)
    return 0.5 * (gradient.transpose(-1, -2) @ gradient - identity)


def stvk_energy_density(strain: torch.Tensor, lame_mu: torch.Tensor, lame_lambda: torch.Tensor
                        ) -> torch.Tensor:
    """ψ = μ ‖G‖²_F + ½ λ tr(G)² (Pa): (...,) from G (..., 2, 2); μ, λ broadcast against (...,)."""
    trace = strain[..., 0, 0] + strain[..., 1, 1]
    return lame_mu * (strain * strain).sum((-1, -2)) + 0.5 * lame_lambda * trace * trace


def triangle_strain_energy(corners: torch.Tensor, dm_inverse: torch.Tensor, rest_area: torch.Tensor,
                           lame_mu: torch.Tensor, lame_lambda: torch.Tensor, thickness: torch.Tensor
                           ) -> torch.Tensor:
    """Per-triangle membrane energy A ψ h (J): corners (..., 3, 3), dm_inverse (..., 2, 2),
    rest_area (...,); material broadcast against (...,)."""
    strain = green_strain(deformation_gradient(corners, dm_inverse))
    return rest_area * thickness * stvk_energy_density(strain, lame_mu, lame_lambda)


def strain_energy(x: torch.Tensor, topology: ClothTopology, params: ClothParameters) -> torch.Tensor:
    """Membrane energy Σ_f A_f h ψ(G_f) per batch element: x (B, V, 3) m -> (B,) J."""
    check_positions("x", x, topology.vertex_count)
    per_face = triangle_strain_energy(x[:, topology.faces], topology.dm_inverse, topology.rest_area,
                                      params.lame_mu[:, None], params.lame_lambda[:, None],
                                      params.thickness[:, None])
    return per_face.sum(-1)
