"""Inertia term of the incremental potential (Eq. 15)."""
from __future__ import annotations

import torch

from cha_core.physics.checks import check_positions


def predicted_positions(x_current: torch.Tensor, x_previous: torch.Tensor) -> torch.Tensor:
    """Inertial prediction x̃ = 2 x_t − x_{t−1} (B, V, 3): where the cloth goes with no force."""
    return 2.0 * x_current - x_previous


def inertia_energy(x: torch.Tensor, x_current: torch.Tensor, x_previous: torch.Tensor,
                   masses: torch.Tensor, dt: float) -> torch.Tensor:
    """E = ½ Δt⁻² Σᵢ mᵢ ‖xᵢ − (2 x_t,ᵢ − x_{t−1},ᵢ)‖², per batch element.

    Shapes: x, x_current, x_previous (B, V, 3) m; masses (B, V) kg; dt s. Returns (B,) J.
    """
    check_positions("x", x, x.shape[1])
    check_positions("x_current", x_current, x.shape[1])
    check_positions("x_previous", x_previous, x.shape[1])
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    offset = x - predicted_positions(x_current, x_previous)
    return 0.5 / dt ** 2 * (masses * (offset * offset).sum(-1)).sum(-1)
