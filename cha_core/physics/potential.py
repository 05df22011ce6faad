"""The incremental potential of one implicit Euler step (inertia + strain + bending + gravity +
body collision) and its per-element PSD Hessian blocks for projected Newton (analytic StVK,
Gauss–Newton bending, exact collision)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cha_core.physics.bending import bending_energy
from cha_core.physics.collision import collision_energy
from cha_core.physics.gravity import STANDARD_GRAVITY, gravity_energy
from cha_core.physics.inertia import inertia_energy
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.strain import deformation_gradient, strain_energy
from cha_core.physics.topology import ClothTopology, hinge_angle


@dataclass
class StepProblem:
    """Everything fixed during one frame's minimisation (B = 1 inside the solver, shapes (1, V, 3)).

    x_current, x_previous: the last two garment states; contact_points, contact_normals: body
    contacts per vertex; masses (1, V); dt s; margin m; stiffness J/m³."""

    topology: ClothTopology
    params: ClothParameters
    x_current: torch.Tensor
    x_previous: torch.Tensor
    masses: torch.Tensor
    contact_points: torch.Tensor
    contact_normals: torch.Tensor
    dt: float
    collision_margin: float
    collision_stiffness: float
    gravity: tuple[float, float, float] = STANDARD_GRAVITY


def incremental_potential(x: torch.Tensor, problem: StepProblem) -> torch.Tensor:
    """E(x) = inertia + strain + bending + gravity + collision, (B,) J for x (B, V, 3)."""
    return (inertia_energy(x, problem.x_current, problem.x_previous, problem.masses, problem.dt)
            + strain_energy(x, problem.topology, problem.params)
            + bending_energy(x, problem.topology, problem.params)
            + gravity_energy(x, problem.masses, problem.gravity)
            + collision_energy(x, problem.contact_points, problem.contact_normals,
                               problem.collision_margin, problem.collision_stiffness))


def project_to_psd(blocks: torch.Tensor) -> torch.Tensor:
    """Clamp negative eigenvalues of symmetric blocks (N, k, k) to zero."""
    symmetric = 0.5 * (blocks + blocks.transpose(-1, -2))
    values, vectors = torch.linalg.eigh(symmetric)
    return (vectors * values.clamp(min=0.0)[..., None, :]) @ vectors.transpose(-1, -2)


def stvk_stress_derivative(gradient: torch.Tensor, lame_mu: torch.Tensor, lame_lambda: torch.Tensor
                           ) -> torch.Tensor:
    """∂P/∂F of StVK (P = F S, S = 2μG + λ tr(G) I) as (N, 6, 6) over vec(F), F (N, 3, 2) row-major.

    dP = dF S + F dS with dS = μ (dFᵀF + FᵀdF) + λ tr(FᵀdF) I, evaluated on the 6 unit dF.
    """
    dtype = gradient.dtype
    identity2 = torch.eye(2, dtype=dtype)
    strain = 0.5 * (gradient.transpose(-1, -2) @ gradient - identity2)
    trace = strain[:, 0, 0] + strain[:, 1, 1]
    stress = 2.0 * lame_mu * strain + (lame_lambda * trace)[:, None, None] * identity2
    basis = torch.eye(6, dtype=dtype).reshape(6, 3, 2)
    f_t_df = torch.einsum("nai,kaj->nkij", gradient, basis)
    d_stress = (lame_mu * (f_t_df + f_t_df.transpose(-1, -2))
                + lame_lambda * (f_t_df[..., 0, 0] + f_t_df[..., 1, 1])[..., None, None] * identity2)
    d_first = torch.einsum("kai,nij->nkaj", basis, stress) + torch.einsum("nai,nkij->nkaj", gradient, d_stress)
    return d_first.reshape(-1, 6, 6)


def membrane_hessians(corners: torch.Tensor, dm_inverse: torch.Tensor, rest_area: torch.Tensor,
                      lame_mu: torch.Tensor, lame_lambda: torch.Tensor, thickness: torch.Tensor) -> torch.Tensor:
    """PSD-projected StVK Hessian blocks (N, 9, 9) over the corners' coordinates (vertex-major).

    H = A h Dᵀ [∂P/∂F]₊ D with D = ∂vec(F)/∂vec(x); projecting the 6×6 ∂P/∂F keeps H PSD.
    corners (N, 3, 3), dm_inverse (N, 2, 2), rest_area (N,); material scalars (0-d tensors).
    """
    gradient = deformation_gradient(corners, dm_inverse)
    stiffness = project_to_psd(stvk_stress_derivative(gradient, lame_mu, lame_lambda))
    beta = torch.stack([-(dm_inverse[:, 0] + dm_inverse[:, 1]), dm_inverse[:, 0], dm_inverse[:, 1]], 1)
    identity3 = torch.eye(3, dtype=corners.dtype)
    jacobian = torch.einsum("ab,nic->nacib", identity3, beta).reshape(-1, 6, 9)
    scale = (rest_area * thickness)[:, None, None]
    return scale * (jacobian.transpose(-1, -2) @ stiffness @ jacobian)


def bending_gauss_newton(corners: torch.Tensor, rest_angle: torch.Tensor, weight: torch.Tensor,
                         bending_stiffness: torch.Tensor) -> torch.Tensor:
    """Gauss–Newton bending blocks k w ∇θ ∇θᵀ (N, 12, 12) (PSD by construction; the curvature
    term k w (θ − θ̄) ∇²θ is left out). corners (N, 4, 3) ordered as ClothTopology.hinges."""
    leaf = corners.detach().requires_grad_(True)
    with torch.enable_grad():
        angle = hinge_angle(leaf[:, 0], leaf[:, 1], leaf[:, 2], leaf[:, 3])
        (angle_gradient,) = torch.autograd.grad(angle.sum(), leaf)
    flat = angle_gradient.reshape(-1, 12)
    return (bending_stiffness * weight)[:, None, None] * flat[:, :, None] * flat[:, None, :]


def element_hessians(x: torch.Tensor, problem: StepProblem, faces: torch.Tensor, hinges: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PSD Hessian blocks at x (1, V, 3) of the given (active) faces and hinges.

    Returns membrane (F', 9, 9), bending (H', 12, 12) and collision (V, 3, 3) blocks; the
    inertia Hessian (diagonal M/Δt²) and gravity (zero) are added by the caller.
    """
    topology, params = problem.topology, problem.params
    positions = x[0].detach()
    membrane = membrane_hessians(positions[topology.faces[faces]], topology.dm_inverse[faces],
                                 topology.rest_area[faces], params.lame_mu[0], params.lame_lambda[0],
                                 params.thickness[0])
    bending = bending_gauss_newton(positions[topology.hinges[hinges]], topology.rest_angle[hinges],
                                   topology.hinge_weight[hinges], params.bending_stiffness[0])
    normals = problem.contact_normals[0]
    distance = ((positions - problem.contact_points[0]) * normals).sum(-1)
    depth = torch.clamp(problem.collision_margin - distance, min=0.0)
    collision = ((6.0 * problem.collision_stiffness * depth)[:, None, None]
                 * normals[:, :, None] * normals[:, None, :])
    return membrane, bending, collision
