"""Self-supervised physics loss (CHA Eq. 14): the incremental potential of the predicted x_{t+1}.

L(x_{t+1}) = inertia + StVK strain + bending + gravity + body collision (+ contact friction),
the energies of cha_core.physics, divided by the garment's total mass (J/kg) so losses of light
and heavy fabrics are on one scale. Its minimiser is the implicit Euler step that
cha_core.physics.ClothSolver computes, so a network minimising it learns that integrator
without ground-truth simulations.

Two training-only changes keep the loss usable on real garments:
- contacts come from the network's own body proximity (nearest body vertex and its normal at
  the inertial prediction, features.py), not from an exact closest-point search: the same
  tangent-plane distance, ten times cheaper;
- the cubic collision hinge k·depth³ is continued linearly (C¹) beyond `collision_depth_clip`,
  so one vertex that an early, untrained network pushes centimetres into the body contributes a
  bounded gradient (3k·clip², still pushing out) instead of a spike that swamps every other term.

Friction (cha_core.physics.friction, HOOD trains with one too) is not part of the paper's Eq. 14;
without it the learned garments slide down and lag a turning body, as they would on a frictionless
body. `friction_contact` marks the vertices whose inertial prediction lies within
`friction_distance` of the body and resists their slip relative to the body point under them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from cha_core.dynamics.graph import BodyProximity
from cha_core.garments import Material
from cha_core.physics import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS, ClothParameters,
                              ClothTopology, FrictionContact, StepProblem, friction_energy, hinge_penalty,
                              incremental_potential)

DEFAULT_COLLISION_DEPTH_CLIP_M = 5e-3
DEFAULT_FRICTION_STIFFNESS = 1e4  # 1/s²: 11× the inertia term's 1/dt² at 30 fps; TrainConfig's default is 0
DEFAULT_FRICTION_DISTANCE_M = 5e-3
_FAR_BELOW_M = 1.0  # contact plane of vertices with no body near: this far below them, never active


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
                 body_vertices: np.ndarray, proximity: BodyProximity, dt: float,
                 collision_margin: float = DEFAULT_COLLISION_MARGIN_M,
                 collision_stiffness: float = DEFAULT_COLLISION_STIFFNESS) -> StepProblem:
    """The frame's StepProblem: garment (V, 3) at t and t − 1; contacts on the tangent planes of
    the nearest body vertices (body_vertices (N, 3) at t + 1) that `proximity` found."""
    near = proximity.near
    point = np.empty((len(near), 3))
    normal = np.zeros((len(near), 3))
    point[near] = body_vertices[proximity.nearest[near]]
    normal[near] = proximity.normal[near]
    normal[~near, 1] = 1.0
    point[~near] = x_current.detach().numpy()[~near] - _FAR_BELOW_M * normal[~near]
    return StepProblem(physics.topology, physics.params, x_current[None].float(), x_previous[None].float(),
                       physics.masses, torch.as_tensor(point, dtype=torch.float32)[None],
                       torch.as_tensor(normal, dtype=torch.float32)[None], float(dt),
                       collision_margin, collision_stiffness)


def friction_contact(physics: GarmentPhysics, proximity: BodyProximity, body_current: np.ndarray,
                     body_next: np.ndarray, stiffness: float = DEFAULT_FRICTION_STIFFNESS,
                     distance: float = DEFAULT_FRICTION_DISTANCE_M) -> FrictionContact:
    """The frame's friction contacts: garment vertices whose nearest body vertex (body_current,
    body_next (N, 3) at t and t + 1) lies within `distance` along its normal; stiffness κ 1/s²."""
    touching = proximity.near & (proximity.signed_distance < distance)
    displacement = np.zeros((len(touching), 3))
    nearest = proximity.nearest[touching]
    displacement[touching] = body_next[nearest] - body_current[nearest]
    weights = physics.masses * float(stiffness) * torch.as_tensor(touching, dtype=torch.float32)[None]
    return FrictionContact(torch.as_tensor(displacement, dtype=torch.float32)[None],
                           torch.as_tensor(proximity.normal, dtype=torch.float32)[None], weights)


def clipped_collision_energy(x: torch.Tensor, problem: StepProblem,
                             depth_clip: float = DEFAULT_COLLISION_DEPTH_CLIP_M) -> torch.Tensor:
    """(B,) J: k·depth³ up to depth_clip below the margin, then its tangent line (x (B, V, 3))."""
    distance = ((x - problem.contact_points) * problem.contact_normals).sum(-1)
    limit = problem.collision_margin - depth_clip
    stiffness = problem.collision_stiffness
    cubic = hinge_penalty(torch.clamp(distance, min=limit), problem.collision_margin, stiffness)
    beyond = torch.clamp(limit - distance, min=0.0)
    return (cubic + 3.0 * stiffness * depth_clip * depth_clip * beyond).sum(-1)


def physics_loss(x_next: torch.Tensor, problem: StepProblem,
                 depth_clip: float | None = DEFAULT_COLLISION_DEPTH_CLIP_M,
                 friction: FrictionContact | None = None) -> torch.Tensor:
    """Incremental potential per kilogram (0-d tensor, J/kg) of x_next (V, 3), plus the friction
    energy of `friction` where given; depth_clip None keeps the plain cubic collision hinge of
    cha_core.physics."""
    if depth_clip is None:
        energy = incremental_potential(x_next[None], problem)
    else:
        energy = (incremental_potential(x_next[None], replace(problem, collision_stiffness=0.0))
                  + clipped_collision_energy(x_next[None], problem, depth_clip))
    loss = energy[0] / problem.masses.sum()
    return loss if friction is None else loss + friction_loss(x_next, problem, friction)


def friction_loss(x_next: torch.Tensor, problem: StepProblem, friction: FrictionContact) -> torch.Tensor:
    """Friction energy per kilogram (0-d tensor, J/kg) of x_next (V, 3) against the frame's contacts."""
    return friction_energy(x_next[None], problem.x_current, friction)[0] / problem.masses.sum()
