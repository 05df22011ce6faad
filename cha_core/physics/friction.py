"""Contact friction for the learned dynamics' loss: viscous (regularised Coulomb) sliding resistance.

    E_fric = ½ Σ_v k_v ‖(I − n_v n_vᵀ)(Δx_v − Δb_v)‖²,   k_v = m_v κ c_v

Δx_v = x_{t+1,v} − x_{t,v} is the vertex's motion over the frame, Δb_v that of the body point under
it, n_v the body normal there and c_v ∈ {0, 1} whether the vertex touches the body. Only the
tangential slip relative to the body is resisted; lifting off or pressing in is left to the collision
term. Under a steady tangential force per kilogram f the slip settles at f / κ per frame, so κ
(1/s²) sets how firmly a resting garment holds: κ = 10⁴ lets full gravity slide a garment by
1 mm per frame. Without this term the body is frictionless and gravity and the body's turns slide
the garments over it (they drift down and lag).

A quadratic stands in for Coulomb's |slip|-proportional friction because it has no kink at zero
slip, which keeps the training gradients smooth; the recovery stage (cha_core/recovery/rest_state.py)
uses the same form against the rest state.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cha_core.physics.checks import check_positions


@dataclass(frozen=True)
class FrictionContact:
    """Per-vertex contact of one frame: body_displacement (B, V, 3) m of the body point under each
    vertex over the frame, normals (B, V, 3) unit body normals, stiffness (B, V) k_v = m_v κ c_v in
    kg/s² (zero where a vertex does not touch the body)."""

    body_displacement: torch.Tensor
    normals: torch.Tensor
    stiffness: torch.Tensor


def tangential_slip(x_next: torch.Tensor, x_current: torch.Tensor, contact: FrictionContact) -> torch.Tensor:
    """(B, V, 3) slip (I − n nᵀ)(Δx − Δb) of each vertex over the body, x (B, V, 3)."""
    relative = (x_next - x_current) - contact.body_displacement
    return relative - (relative * contact.normals).sum(-1, keepdim=True) * contact.normals


def friction_energy(x_next: torch.Tensor, x_current: torch.Tensor, contact: FrictionContact) -> torch.Tensor:
    """(B,) J: ½ Σ_v k_v ‖slip_v‖² (module docstring)."""
    check_positions("x_next", x_next, x_next.shape[1])
    if x_current.shape != x_next.shape or contact.stiffness.shape != x_next.shape[:2]:
        raise ValueError(f"x_current {tuple(x_current.shape)} and stiffness {tuple(contact.stiffness.shape)} "
                         f"must match x_next {tuple(x_next.shape)}")
    slip = tangential_slip(x_next, x_current, contact)
    return 0.5 * (contact.stiffness * (slip * slip).sum(-1)).sum(-1)
