"""Lagged Coulomb friction (cha_core.physics.coulomb) and the reference solver with it: the
mollifier's values, finite-difference gradients, PSD Hessian blocks equal to autograd's,
degenerate inputs, and hand-computed regimes: a cloth held on an incline with tan θ < μ that
slides without friction, kinetic deceleration μ g on a flat plane, and a moving body dragging
the cloth along."""
import math

import numpy as np
import pytest
import torch

from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics import ClothSolver, ClothState, ClothTopology, SolverConfig
from cha_core.physics.coulomb import (LaggedFriction, coulomb_friction_energy, coulomb_friction_hessians,
                                      lagged_friction, mollified_length, tangent_basis)
from cha_core.physics.scenes import grid_cloth
from cha_core.physics.terms import EnergyTerms

pytestmark = pytest.mark.usefixtures("one_torch_thread")

G = 9.81
DT = 1.0 / 30.0
STIFFNESS = 1e6
MARGIN = 2e-3


def friction_at(slips: torch.Tensor, weight: float = 0.6, threshold: float = 1e-3
                ) -> tuple[LaggedFriction, torch.Tensor]:
    """A lag on V vertices with normals +z (basis = x, y axes up to sign) and x_current = 0, and
    the positions whose slips are the given (V, 2) planar vectors."""
    count = slips.shape[0]
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, count, 3)
    friction = LaggedFriction(torch.full((1, count), weight, dtype=torch.float64), tangent_basis(normals),
                              torch.zeros(1, count, 3, dtype=torch.float64), threshold)
    x = torch.einsum("bvik,vk->bvi", friction.basis, slips)
    return friction, x


def test_mollifier_values_and_energy_by_hand():
    eps = 1e-3
    y = torch.tensor([0.0, 0.5e-3, 1e-3, 2e-3], dtype=torch.float64)
    assert mollified_length(y, eps).tolist() == pytest.approx([eps / 3, 13 * eps / 24, eps, 2e-3], rel=1e-12)
    friction, x = friction_at(torch.tensor([[0.0, 0.5e-3], [2e-3, 0.0], [0.0, 0.0]], dtype=torch.float64))
    expected = 0.6 * (13e-3 / 24 + 2e-3 + 1e-3 / 3)
    assert float(coulomb_friction_energy(x, torch.zeros_like(x), friction)[0]) == pytest.approx(expected, rel=1e-9)
    basis = friction.basis[0]
    assert torch.allclose(basis.transpose(-1, -2) @ basis, torch.eye(2, dtype=torch.float64).expand(3, 2, 2))
    assert torch.allclose(torch.einsum("vik,i->vk", basis, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)),
                          torch.zeros(3, 2, dtype=torch.float64))


def test_gradient_matches_finite_differences_and_hessian_is_autograds_and_psd():
    generator = torch.Generator().manual_seed(0)
    slips = torch.cat([0.8e-3 * torch.randn(4, 2, generator=generator, dtype=torch.float64),
                       5e-3 * torch.randn(4, 2, generator=generator, dtype=torch.float64)])
    normals = torch.nn.functional.normalize(torch.randn(1, 8, 3, generator=generator, dtype=torch.float64), dim=-1)
    friction = lagged_friction(torch.rand(1, 8, generator=generator, dtype=torch.float64), normals,
                               1e-3 * torch.randn(1, 8, 3, generator=generator, dtype=torch.float64), 0.3, 0.03, DT)
    x_current = torch.randn(1, 8, 3, generator=generator, dtype=torch.float64)
    x = x_current + friction.body_displacement + torch.einsum("bvik,vk->bvi", friction.basis, slips)
    probe = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: coulomb_friction_energy(y, x_current, friction), (probe,),
                                    eps=1e-8, atol=1e-7, rtol=1e-5)
    blocks = coulomb_friction_hessians(x, x_current, friction)
    full = torch.autograd.functional.hessian(lambda y: coulomb_friction_energy(y[None], x_current, friction)[0],
                                             x[0]).reshape(24, 24)
    exact = torch.stack([full[3 * v:3 * v + 3, 3 * v:3 * v + 3] for v in range(8)])
    assert torch.allclose(blocks, exact, rtol=1e-8, atol=1e-10)
    assert float(torch.linalg.eigvalsh(blocks).min()) >= -1e-12 * float(blocks.abs().max())


def test_degenerate_inputs_give_finite_outputs():
    friction, x = friction_at(torch.tensor([[0.0, 0.0], [1e3, -1e3], [3e-4, 0.0]], dtype=torch.float64))
    x_current = torch.zeros_like(x)
    probe = x.clone().requires_grad_(True)
    coulomb_friction_energy(probe, x_current, friction).sum().backward()
    blocks = coulomb_friction_hessians(x, x_current, friction)
    assert torch.isfinite(probe.grad).all() and torch.isfinite(blocks).all()
    assert float(probe.grad[0, 0].abs().max()) == 0.0                       # no force at zero slip
    tangential = friction.basis[0, 0] @ friction.basis[0, 0].T
    assert torch.allclose(blocks[0], 0.6 * 2.0 / 1e-3 * tangential)          # the static spring μλ 2/ε
    assert float(torch.linalg.norm(probe.grad[0, 1])) == pytest.approx(0.6, rel=1e-12)  # Coulomb's bound μλ
    unloaded = LaggedFriction(torch.zeros(1, 3, dtype=torch.float64), friction.basis, friction.body_displacement,
                              friction.threshold)
    assert float(coulomb_friction_energy(x, x_current, unloaded)[0]) == 0.0
    assert float(coulomb_friction_hessians(x, x_current, unloaded).abs().max()) == 0.0
    assert torch.isfinite(tangent_basis(torch.zeros(2, 3, dtype=torch.float64))).all()
    with pytest.raises(ValueError, match="threshold"):
        LaggedFriction(friction.weight, friction.basis, friction.body_displacement, 0.0)
    with pytest.raises(ValueError, match=">= 0"):
        LaggedFriction(-friction.weight, friction.basis, friction.body_displacement, 1e-3)
    with pytest.raises(ValueError, match="basis"):
        LaggedFriction(friction.weight, friction.basis[..., 0], friction.body_displacement, 1e-3)
    with pytest.raises(ValueError, match="friction_coefficient"):
        SolverConfig(friction_coefficient=-0.1).validate()


def rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cloth_resting_on_plane(angle: float, cells: int = 4, size: float = 0.1):
    """A cotton square resting on a 4 m plane tilted by `angle` about z (normal (−sin, cos, 0)),
    every vertex at the depth where the collision hinge carries its weight's normal part:
    the solver topology, the cloth positions (V, 3) and the plane (vertices, faces)."""
    vertices, faces = grid_cloth(cells, size)
    topology = ClothTopology.from_mesh(vertices, faces)
    masses = topology.vertex_masses(torch.tensor([MATERIAL_PRESETS["cotton"].density], dtype=torch.float64))[0]
    rotation = rotation_z(angle)
    normal = rotation @ np.array([0.0, 1.0, 0.0])
    depth = np.sqrt(masses.numpy() * G * math.cos(angle) / (3.0 * STIFFNESS))
    positions = vertices @ rotation.T + (MARGIN - depth)[:, None] * normal
    plane, plane_faces = grid_cloth(1, 4.0)
    return topology, positions, (plane @ rotation.T, plane_faces)


def solve(topology, state, bodies, faces, friction_coefficient: float):
    solver = ClothSolver(topology, MATERIAL_PRESETS["cotton"],
                         SolverConfig(tolerance=1e-4, friction_coefficient=friction_coefficient))
    states = []
    for body in bodies:
        state, stats = solver.step(state, body, faces, DT)
        assert stats.converged
        states.append(state)
    return states


def test_a_cloth_on_an_incline_below_the_friction_angle_holds_and_slides_without_friction():
    angle, frames = math.radians(15.0), 10        # tan 15° = 0.27 < μ = 0.3
    topology, start, (plane, faces) = cloth_resting_on_plane(angle)
    downhill = rotation_z(angle) @ np.array([-1.0, 0.0, 0.0])
    slide = {}
    for mu in (0.3, 0.0):
        final = solve(topology, ClothState.at_rest(start), [plane] * frames, faces, mu)[-1]
        slide[mu] = float(((final.x_current.numpy() - start) @ downhill).mean())
    # implicit Euler under the constant slope force g sin θ: Δt² g sin θ N (N + 1) / 2
    assert slide[0.0] == pytest.approx(G * math.sin(angle) * DT ** 2 * frames * (frames + 1) / 2, rel=1e-3)
    assert 0.0 <= slide[0.3] < 1e-3 * frames * DT    # held: creeps slower than ε_v = 1 mm/s (0.15 m without μ)


def test_a_sliding_cloth_decelerates_by_mu_g():
    topology, start, (plane, faces) = cloth_resting_on_plane(0.0)
    speed, mu, frames = 1.0, 0.3, 5
    state = ClothState(torch.as_tensor(start), torch.as_tensor(start - [speed * DT, 0.0, 0.0]))
    states = solve(topology, state, [plane] * frames, faces, mu)
    velocities = [float(s.velocity(DT)[:, 0].mean()) for s in states]
    assert np.diff([speed] + velocities) == pytest.approx([-mu * G * DT] * frames, rel=1e-3)
    frictionless = solve(topology, state, [plane], faces, 0.0)[0]
    assert float(frictionless.velocity(DT)[:, 0].mean()) == pytest.approx(speed, rel=1e-9)


def test_a_moving_body_drags_the_cloth_and_mu_zero_is_the_frictionless_solve():
    topology, start, (plane, faces) = cloth_resting_on_plane(0.0)
    push = np.array([0.5 * DT, 0.0, 0.0])          # the plane starts moving at 0.5 m/s along x
    state = ClothState(torch.as_tensor(start), torch.as_tensor(start), body_vertices=plane)
    dragged = solve(topology, state, [plane + push], faces, 0.3)[0]
    assert float(dragged.velocity(DT)[:, 0].mean()) == pytest.approx(0.3 * G * DT, rel=1e-3)
    still = solve(topology, state, [plane + push], faces, 0.0)[0]
    switched_off = ClothSolver(topology, MATERIAL_PRESETS["cotton"],
                               SolverConfig(tolerance=1e-4, terms=EnergyTerms(friction=False)))
    off, _ = switched_off.step(state, plane + push, faces, DT)
    assert abs(float(still.velocity(DT)[:, 0].mean())) < 1e-9
    assert torch.equal(off.x_current, still.x_current)
