"""ε_e: the physical energy of a simulated or predicted frame."""
from __future__ import annotations

import torch

from cha_core.physics.bending import bending_energy
from cha_core.physics.gravity import STANDARD_GRAVITY, gravity_energy
from cha_core.physics.inertia import inertia_energy
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.strain import strain_energy
from cha_core.physics.topology import ClothTopology


def frame_energy(x_next: torch.Tensor, x_current: torch.Tensor, x_previous: torch.Tensor,
                 topology: ClothTopology, params: ClothParameters, dt: float,
                 gravity: tuple[float, float, float] = STANDARD_GRAVITY) -> torch.Tensor:
    """ε_e of frame t+1, in joules, per batch element:

        ε_e = ½ Δt⁻² Σᵢ mᵢ ‖x_{t+1,i} − (2x_{t,i} − x_{t−1,i})‖²      (inertia, Eq. 15)
            + Σ_f A_f h (μ ‖G_f‖²_F + ½ λ tr(G_f)²)                   (StVK strain, Eq. 16)
            + ½ k Σ_e w_e (θ_e − θ̄_e)²,  w_e = 3‖ē_e‖² / (Ā₁ + Ā₂)    (bending, Eq. 10)
            − Σᵢ mᵢ g·x_{t+1,i}                                        (gravity, Eq. 11)

    with masses mᵢ = max(density × vertex area, MASS_FLOOR_KG). Gravity is measured from the
    frame's origin, so compare ε_e between methods on the same frame, not across avatars.
    Collision energy is not part of ε_e (ε_c reports contact). Shapes: positions (B, V, 3) m
    (topology and params are converted to the positions' dtype). Returns (B,).
    """
    topology, params = topology.to(x_next.dtype), params.to(x_next.dtype)
    masses = topology.vertex_masses(params.density)
    return (inertia_energy(x_next, x_current, x_previous, masses, dt)
            + strain_energy(x_next, topology, params) + bending_energy(x_next, topology, params)
            + gravity_energy(x_next, masses, gravity))
