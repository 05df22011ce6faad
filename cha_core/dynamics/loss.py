"""Self-supervised physics loss (CHA Eq. 14): the incremental potential of the predicted x_{t+1}.

L(x_{t+1}) = inertia + StVK strain + bending + gravity + body collision, straight from
cha_core.physics (incremental_potential of a StepProblem), divided by the garment's total mass
(J/kg) so losses of light and heavy fabrics are on one scale. Its minimiser is the implicit
Euler step that cha_core.physics.ClothSolver computes, so a network minimising it learns that
integrator without ground-truth simulations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cha_core.garments import Material
from cha_core.physics import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS, ClothParameters,
                              ClothTopology, StepProblem, body_contacts, incremental_potential)


@dataclass(frozen=True)
class GarmentPhysics:
    """Physics constants of one garment with one material (float32): topology, params, masses (1, V)."""

    topology: ClothTopology
    params: ClothParameters
    masses: torch.Tensor

    @classmethod
    def build(cls, topology: ClothTopology, material: Material) -> "GarmentPhysics":
        topology = topology.to(torch.float32)
        params = ClothParameters.from_materials(material, torch.float32)
        return cls(topology, params, topology.vertex_masses(params.density))


def step_problem(physics: GarmentPhysics, x_current: torch.Tensor, x_previous: torch.Tensor,
                 body_next: np.ndarray, body_faces: np.ndarray, dt: float,
                 collision_margin: float = DEFAULT_COLLISION_MARGIN_M,
                 collision_stiffness: float = DEFAULT_COLLISION_STIFFNESS) -> StepProblem:
    """The frame's StepProblem: garment (V, 3) at t and t − 1, body (N, 3) at t + 1; contacts are
    the closest body points of x_t (as in the reference solver's first contact round)."""
    contact = body_contacts(x_current.detach().double().numpy(), body_next, body_faces)
    return StepProblem(physics.topology, physics.params, x_current[None].float(), x_previous[None].float(),
                       physics.masses, torch.as_tensor(contact.point, dtype=torch.float32)[None],
                       torch.as_tensor(contact.normal, dtype=torch.float32)[None], float(dt),
                       collision_margin, collision_stiffness)


def physics_loss(x_next: torch.Tensor, problem: StepProblem) -> torch.Tensor:
    """Incremental potential per kilogram (0-d tensor, J/kg) of x_next (V, 3)."""
    return incremental_potential(x_next[None], problem)[0] / problem.masses.sum()
