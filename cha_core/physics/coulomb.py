"""Lagged Coulomb friction against the body (IPC style, Li et al. 2020, §5) for the reference solver.

    D(x) = Σ_v μ λ_v f0(‖u_v‖),   u_v = T_vᵀ ((x_v − x_t,v) − Δb_v)   (2,) m

λ_v (N) is the body's normal force on vertex v and T_v (3, 2) an orthonormal basis of the body's
tangent plane under it, both lagged: fixed while a contact linearisation's minimisation runs and
updated when the contacts are relinearised (each contact round). Δb_v (m) is the displacement over
the step of the body point under the vertex, so u_v is the tangential slip relative to the body.
f0 is IPC's C¹ mollified |y| with the threshold ε = ε_v Δt (m, ε_v in m/s):

    f0(y) = −y³/(3ε²) + y²/ε + ε/3   (y < ε),     f0(y) = y   (y ≥ ε).

Its derivative f1 = f0' = 2y/ε − y²/ε² (y < ε), 1 (y ≥ ε) makes the friction force
−μ λ f1(y) T û: of magnitude μ λ (Coulomb's bound) while the vertex slides faster than ε_v,
proportional to the slip below (static friction as a stiff spring: a held vertex creeps at
< ε_v). With λ and T lagged D is a function of x alone, so Newton minimises it with the rest of the
incremental potential; its Hessian per vertex is μ λ T [f1'(y) ûûᵀ + f1(y)/y (I − ûûᵀ)] Tᵀ, whose
two coefficients IPC clamps at ≥ 0 (PSD projection; for this mollifier they are ≥ 0 already:
2/ε − 2y/ε² and 2/ε − y/ε² below ε, 0 and 1/y above). Units: x m, λ N, D J, Hessian N/m.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cha_core.physics.checks import check_finite, check_positions
from cha_core.physics.smoothness import safe_unit

SKIN_FRICTION_COEFFICIENT = 0.3
"""μ of cloth on skin (`cha bench friction`'s friction row)."""
DEFAULT_FRICTION_COEFFICIENT = 0.0
"""The solver's default μ: off until the friction-on reference converges within the benches'
Newton budget (measured: with μ = 0.3 at tol 1 m/s², 20 iterations per contact round, the
residual stays at 1e4-4e5 m/s²; docs/physics.md)."""
DEFAULT_FRICTION_VELOCITY = 1e-3
"""ε_v m/s: slower slip is held (static friction), faster slides (kinetic)."""
SLIP_FLOOR = 1e-6
"""‖u‖ is floored at SLIP_FLOOR·ε inside the square root, so zero slip has a finite gradient."""


@dataclass(frozen=True)
class LaggedFriction:
    """The lagged quantities of one contact linearisation (module docstring). Shapes for B batch
    elements of V vertices: weight (B, V) μ λ_v in N (0 where a vertex does not touch the body),
    basis (B, V, 3, 2) T_v, body_displacement (B, V, 3) Δb_v m; threshold ε = ε_v Δt in m."""

    weight: torch.Tensor
    basis: torch.Tensor
    body_displacement: torch.Tensor
    threshold: float

    def __post_init__(self) -> None:
        batch, count = self.weight.shape if self.weight.ndim == 2 else (None, None)
        if (batch is None or tuple(self.basis.shape) != (batch, count, 3, 2)
                or tuple(self.body_displacement.shape) != (batch, count, 3)):
            raise ValueError(f"need weight (B, V), basis (B, V, 3, 2), body_displacement (B, V, 3); got "
                             f"{tuple(self.weight.shape)}, {tuple(self.basis.shape)}, "
                             f"{tuple(self.body_displacement.shape)}")
        for name in ("weight", "basis", "body_displacement"):
            check_finite(name, getattr(self, name))
        if bool((self.weight < 0).any()):
            raise ValueError("friction weight μλ must be >= 0")
        if not self.threshold > 0:
            raise ValueError(f"friction threshold must be > 0, got {self.threshold}")

    def to(self, dtype: torch.dtype) -> "LaggedFriction":
        return LaggedFriction(self.weight.to(dtype), self.basis.to(dtype), self.body_displacement.to(dtype),
                              self.threshold)


def tangent_basis(normals: torch.Tensor) -> torch.Tensor:
    """Orthonormal tangent bases (..., 3, 2) of unit normals (..., 3): t1 ⟂ n built from the world
    axis least aligned with n, t2 = n × t1 (a zero normal gives a zero basis: no friction)."""
    axes = torch.eye(3, dtype=normals.dtype)[normals.abs().argmin(-1)]
    first = safe_unit(torch.linalg.cross(normals, axes))
    second = torch.linalg.cross(normals, first)
    return torch.stack([first, second], -1)


def lagged_friction(normal_force: torch.Tensor, normals: torch.Tensor, body_displacement: torch.Tensor,
                    coefficient: float, velocity_threshold: float, dt: float) -> LaggedFriction:
    """LaggedFriction from the normal force magnitudes λ (B, V) N (≥ 0), the contact normals
    (B, V, 3) and the body points' displacement (B, V, 3) m over the step; coefficient μ (≥ 0),
    velocity_threshold ε_v m/s (> 0), dt s (> 0)."""
    if not coefficient >= 0 or not velocity_threshold > 0 or not dt > 0:
        raise ValueError(f"need coefficient >= 0, velocity_threshold > 0 and dt > 0, got {coefficient}, "
                         f"{velocity_threshold}, {dt}")
    return LaggedFriction(coefficient * normal_force, tangent_basis(normals), body_displacement,
                          velocity_threshold * dt)


def lagged_slip(x: torch.Tensor, x_current: torch.Tensor, friction: LaggedFriction) -> torch.Tensor:
    """u (B, V, 2) m: the slip relative to the body in the lagged tangent bases, x (B, V, 3)."""
    check_positions("x", x, friction.weight.shape[1])
    if x_current.shape != x.shape:
        raise ValueError(f"x_current {tuple(x_current.shape)} must match x {tuple(x.shape)}")
    relative = (x - x_current) - friction.body_displacement
    return torch.einsum("bvi,bvik->bvk", relative, friction.basis)


def _slip_length(slip: torch.Tensor, threshold: float) -> torch.Tensor:
    floor = SLIP_FLOOR * threshold
    return torch.sqrt(torch.clamp((slip * slip).sum(-1), min=floor * floor))


def mollified_length(y: torch.Tensor, threshold: float) -> torch.Tensor:
    """f0(y) elementwise (m), y ≥ 0 (module docstring)."""
    smooth = -y * y * y / (3.0 * threshold * threshold) + y * y / threshold + threshold / 3.0
    return torch.where(y < threshold, smooth, y)


def coulomb_friction_energy(x: torch.Tensor, x_current: torch.Tensor, friction: LaggedFriction) -> torch.Tensor:
    """D (B,) J = Σ_v μ λ_v f0(‖u_v‖) for x, x_current (B, V, 3) m (module docstring)."""
    y = _slip_length(lagged_slip(x, x_current, friction), friction.threshold)
    return (friction.weight * mollified_length(y, friction.threshold)).sum(-1)


def coulomb_friction_hessians(x: torch.Tensor, x_current: torch.Tensor, friction: LaggedFriction) -> torch.Tensor:
    """PSD Hessian blocks (V, 3, 3) N/m of D at x (1, V, 3): μ λ T [a ûûᵀ + b (I − ûûᵀ)] Tᵀ with
    a = max(f1'(y), 0), b = max(f1(y)/y, 0) (module docstring); finite for zero and huge slip."""
    if x.shape[0] != 1:
        raise ValueError(f"Hessian blocks are per vertex of one garment: need x (1, V, 3), got {tuple(x.shape)}")
    threshold = friction.threshold
    slip = lagged_slip(x.detach(), x_current, friction)[0]
    y = _slip_length(slip, threshold)
    inside = y < threshold
    along = torch.where(inside, 2.0 / threshold - 2.0 * y / threshold ** 2, torch.zeros_like(y))
    across = torch.where(inside, 2.0 / threshold - y / threshold ** 2, 1.0 / y)
    direction = slip / y[:, None]
    outer = direction[:, :, None] * direction[:, None, :]
    identity = torch.eye(2, dtype=x.dtype)
    planar = (along.clamp(min=0.0)[:, None, None] * outer
              + across.clamp(min=0.0)[:, None, None] * (identity - outer))
    basis = friction.basis[0]
    return friction.weight[0][:, None, None] * (basis @ planar @ basis.transpose(-1, -2))
