"""The incremental potential of one implicit Euler step (inertia + strain + bending + gravity +
body collision + lagged Coulomb friction + separation from other garments, each switchable with
EnergyTerms) and its per-element Hessian blocks for Newton (analytic StVK, exact or PSD-projected;
Gauss–Newton bending; exact collision; PSD-projected friction)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cha_core.physics.bending import bending_energy
from cha_core.physics.collision import BodyContact, collision_energy, hinge_force
from cha_core.physics.coulomb import (DEFAULT_FRICTION_VELOCITY, LaggedFriction, coulomb_friction_energy,
                                      coulomb_friction_hessians, lagged_friction)
from cha_core.physics.gravity import STANDARD_GRAVITY, gravity_energy
from cha_core.physics.inertia import inertia_energy
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.separation import LayerTerm
from cha_core.physics.strain import deformation_gradient, strain_energy
from cha_core.physics.terms import EnergyTerms
from cha_core.physics.topology import ClothTopology, hinge_angle


@dataclass
class StepProblem:
    """Everything fixed during one frame's minimisation (B = 1 inside the solver, shapes (1, V, 3)).

    x_current, x_previous: the last two garment states; contact_points, contact_normals: body
    contacts per vertex; masses (1, V); dt s; margin m; stiffness J/m³; friction_coefficient μ
    and friction_velocity ε_v m/s of the Coulomb friction (cha_core.physics.coulomb), friction
    its lag at the current contact linearisation (None: no friction); body_motion (N, 3) m: the
    body vertices' displacement over the step (None: a still body)."""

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
    terms: EnergyTerms = EnergyTerms()
    layers: tuple[LayerTerm, ...] = field(default_factory=tuple)
    friction_coefficient: float = 0.0
    friction_velocity: float = DEFAULT_FRICTION_VELOCITY
    friction: LaggedFriction | None = None
    body_motion: np.ndarray | None = None

    @property
    def has_friction(self) -> bool:
        """Whether friction acts: its switch and collision (whose normal force it scales) on, μ > 0."""
        return self.terms.friction and self.terms.collision and self.friction_coefficient > 0

    def lag_friction(self, contact: BodyContact, at: torch.Tensor, body_faces: np.ndarray,
                     planes: tuple[torch.Tensor, torch.Tensor] | None = None) -> LaggedFriction:
        """The friction lag at positions `at` (1, V, 3): λ the collision hinge's normal force on the
        tangent planes (points, normals (1, V, 3); default the contact's own) with vertices found
        inside counted at the surface (λ ≤ 3kε²: a penetration's penalty is no equilibrium force),
        T from those planes' normals, Δb the motion of the contact's body points."""
        dtype = self.x_current.dtype
        points, normals = planes or (torch.as_tensor(contact.point, dtype=dtype)[None],
                                     torch.as_tensor(contact.normal, dtype=dtype)[None])
        distance = ((at.detach().to(dtype) - points) * normals).sum(-1).clamp(min=0.0)
        force = hinge_force(distance, self.collision_margin, self.collision_stiffness)
        motion = (np.zeros_like(contact.point) if self.body_motion is None
                  else contact.displacement(self.body_motion, body_faces))
        return lagged_friction(force, normals, torch.as_tensor(motion, dtype=dtype)[None],
                               self.friction_coefficient, self.friction_velocity, self.dt)

    def relinearise(self, contact: BodyContact, at: torch.Tensor, body_faces: np.ndarray) -> None:
        """Take the tangent planes of body contacts found at `at` (1, V, 3), the solution of the
        minimisation on the current planes; with friction, first lag it at `at` on the current
        planes, whose normal forces there are the ones that solution is in equilibrium with."""
        if self.has_friction:
            self.friction = self.lag_friction(contact, at, body_faces, (self.contact_points, self.contact_normals))
        dtype = self.x_current.dtype
        self.contact_points = torch.as_tensor(contact.point, dtype=dtype)[None]
        self.contact_normals = torch.as_tensor(contact.normal, dtype=dtype)[None]


def incremental_potential(x: torch.Tensor, problem: StepProblem) -> torch.Tensor:
    """E(x) = inertia + strain + bending + gravity + collision + friction + separation (the terms
    switched on in problem.terms; friction where the problem has a lag), (B,) J for x (B, V, 3)."""
    terms = problem.terms
    energy = x.new_zeros(x.shape[0])
    if terms.inertia:
        energy = energy + inertia_energy(x, problem.x_current, problem.x_previous, problem.masses, problem.dt)
    if terms.strain:
        energy = energy + strain_energy(x, problem.topology, problem.params)
    if terms.bending:
        energy = energy + bending_energy(x, problem.topology, problem.params)
    if terms.gravity:
        energy = energy + gravity_energy(x, problem.masses, problem.gravity)
    if terms.collision:
        energy = energy + collision_energy(x, problem.contact_points, problem.contact_normals,
                                           problem.collision_margin, problem.collision_stiffness)
    if terms.friction and problem.friction is not None:
        energy = energy + coulomb_friction_energy(x, problem.x_current, problem.friction)
    if terms.separation:
        for layer in problem.layers:
            energy = energy + layer.energy(x)
    return energy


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
                      lame_mu: torch.Tensor, lame_lambda: torch.Tensor, thickness: torch.Tensor,
                      project: bool = True) -> torch.Tensor:
    """StVK Hessian blocks (N, 9, 9) over the corners' coordinates (vertex-major).

    H = A h Dᵀ [∂P/∂F] D with D = ∂vec(F)/∂vec(x); with `project` the 6×6 ∂P/∂F has its negative
    eigenvalues clamped to 0 (PSD blocks), without it H is the exact Hessian (indefinite for
    compressed triangles).
    corners (N, 3, 3), dm_inverse (N, 2, 2), rest_area (N,); material scalars (0-d tensors).
    """
    gradient = deformation_gradient(corners, dm_inverse)
    stiffness = stvk_stress_derivative(gradient, lame_mu, lame_lambda)
    stiffness = project_to_psd(stiffness) if project else 0.5 * (stiffness + stiffness.transpose(-1, -2))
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


def element_hessians(x: torch.Tensor, problem: StepProblem, faces: torch.Tensor, hinges: torch.Tensor,
                     project_membrane: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Hessian blocks at x (1, V, 3) of the given (active) faces and hinges.

    Returns membrane (F', 9, 9) (PSD-projected, or exact without project_membrane), bending
    (H', 12, 12, Gauss–Newton, PSD) and per-vertex body blocks (V, 3, 3: exact collision plus the
    PSD-projected friction where the problem has a lag); a term switched off in
    problem.terms gives zero blocks. The inertia Hessian (diagonal M/Δt²), gravity (zero) and
    the layer terms are added by the caller.
    """
    topology, params, terms = problem.topology, problem.params, problem.terms
    positions = x[0].detach()
    dtype = positions.dtype
    if terms.strain:
        membrane = membrane_hessians(positions[topology.faces[faces]], topology.dm_inverse[faces],
                                     topology.rest_area[faces], params.lame_mu[0], params.lame_lambda[0],
                                     params.thickness[0], project_membrane)
    else:
        membrane = torch.zeros(len(faces), 9, 9, dtype=dtype)
    if terms.bending:
        bending = bending_gauss_newton(positions[topology.hinges[hinges]], topology.rest_angle[hinges],
                                       topology.hinge_weight[hinges], params.bending_stiffness[0])
    else:
        bending = torch.zeros(len(hinges), 12, 12, dtype=dtype)
    normals = problem.contact_normals[0]
    distance = ((positions - problem.contact_points[0]) * normals).sum(-1)
    depth = torch.clamp(problem.collision_margin - distance, min=0.0) if terms.collision else torch.zeros_like(distance)
    collision = ((6.0 * problem.collision_stiffness * depth)[:, None, None]
                 * normals[:, :, None] * normals[:, None, :])
    if terms.friction and problem.friction is not None:
        collision = collision + coulomb_friction_hessians(x, problem.x_current, problem.friction)
    return membrane, bending, collision
