"""Gravitational potential (Eq. 11)."""
from __future__ import annotations

import torch

from cha_core.physics.checks import check_positions

STANDARD_GRAVITY = (0.0, -9.81, 0.0)
"""m/s² in the canonical frame (y up)."""


def gravity_energy(x: torch.Tensor, masses: torch.Tensor,
                   gravity: tuple[float, float, float] = STANDARD_GRAVITY) -> torch.Tensor:
    """E = −Σᵢ mᵢ g·xᵢ (J, zero at the origin): x (B, V, 3) m, masses (B, V) kg -> (B,)."""
    check_positions("x", x, x.shape[1])
    g = torch.as_tensor(gravity, dtype=x.dtype, device=x.device)
    return -(masses * (x @ g)).sum(-1)
