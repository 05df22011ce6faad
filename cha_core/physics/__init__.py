"""Cloth physics: energies (one module each), per-garment topology, the reference implicit solver.

Energies take positions (B, V, 3) in metres and return per-batch scalars (B,) in joules;
all are differentiable torch functions.
"""
from cha_core.physics.bending import bending_energy, hinge_bending_energy, wrapped_angle_difference
from cha_core.physics.checks import check_finite, check_positions
from cha_core.physics.collision import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS,
                                        BodyContact, body_contacts, collision_energy, hinge_penalty)
from cha_core.physics.coulomb import LaggedFriction, coulomb_friction_energy
from cha_core.physics.friction import FrictionContact, friction_energy, tangential_slip
from cha_core.physics.gravity import STANDARD_GRAVITY, gravity_energy
from cha_core.physics.inertia import inertia_energy, predicted_positions
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.potential import StepProblem, incremental_potential
from cha_core.physics.layered import LayeredClothSolver, LayeredStats, LayerPair
from cha_core.physics.separation import LayerTerm, inner_correspondence, separation_energy
from cha_core.physics.smoothness import normal_smoothness_energy
from cha_core.physics.solver import ClothSolver, ClothState, SolverConfig, StepStats
from cha_core.physics.terms import TERM_NAMES, EnergyTerms
from cha_core.physics.strain import (deformation_gradient, green_strain, strain_energy,
                                     stvk_energy_density, triangle_strain_energy)
from cha_core.physics.topology import MASS_FLOOR_KG, ClothTopology, dihedral_angle

__all__ = ["DEFAULT_COLLISION_MARGIN_M", "DEFAULT_COLLISION_STIFFNESS", "MASS_FLOOR_KG", "STANDARD_GRAVITY",
           "TERM_NAMES", "BodyContact", "ClothParameters", "ClothSolver", "ClothState", "ClothTopology",
           "EnergyTerms", "FrictionContact", "LaggedFriction", "LayerPair", "LayerTerm", "LayeredClothSolver",
           "LayeredStats", "SolverConfig", "StepProblem", "StepStats", "bending_energy", "body_contacts",
           "check_finite", "check_positions", "collision_energy", "coulomb_friction_energy", "deformation_gradient",
           "dihedral_angle", "friction_energy", "gravity_energy", "green_strain", "hinge_bending_energy",
           "hinge_penalty", "incremental_potential", "inertia_energy", "inner_correspondence",
           "normal_smoothness_energy", "predicted_positions", "separation_energy", "strain_energy",
           "stvk_energy_density", "tangential_slip", "triangle_strain_energy", "wrapped_angle_difference"]
