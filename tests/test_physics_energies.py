"""Cloth energies: known values on hand-made configurations, finite-difference gradients
(torch.autograd.gradcheck, float64), analytic Hessian blocks, guarded topology, input checks."""
import math

import numpy as np
import pytest
import torch

from cha_core.garments import MATERIAL_PRESETS, Material
from cha_core.physics import (MASS_FLOOR_KG, ClothParameters, ClothTopology, bending_energy,
                              body_contacts, collision_energy, deformation_gradient, dihedral_angle,
                              gravity_energy, green_strain, inertia_energy, inner_correspondence,
                              normal_smoothness_energy, separation_energy, strain_energy,
                              stvk_energy_density, wrapped_angle_difference)
from cha_core.physics.potential import bending_gauss_newton, membrane_hessians
from cha_core.physics.scenes import grid_cloth, sphere_body
from cha_core.physics.strain import triangle_strain_energy


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def hinge_mesh(angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Two unit right triangles sharing the edge (0,0,0)-(1,0,0); the second face is rotated by
    `angle` about that edge (0 flat)."""
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.0, 1.0],
                         [0.5, -math.sin(angle), -math.cos(angle)]])
    return vertices, np.array([[0, 1, 2], [1, 0, 3]])


def cotton(batch: int = 1) -> ClothParameters:
    return ClothParameters.from_materials([MATERIAL_PRESETS["cotton"]] * batch)


def test_strain_is_zero_at_rest_and_matches_uniaxial_stretch():
    vertices, faces = grid_cloth(4, 0.2)
    topology = ClothTopology.from_mesh(vertices, faces)
    params = cotton()
    rest = torch.as_tensor(vertices)[None]
    assert float(strain_energy(rest, topology, params)) == pytest.approx(0.0, abs=1e-18)
    stretch = 1.1
    stretched = rest * torch.tensor([stretch, 1.0, 1.0], dtype=torch.float64)
    g = 0.5 * (stretch ** 2 - 1.0)
    material = MATERIAL_PRESETS["cotton"]
    expected = 0.2 * 0.2 * material.thickness * (material.lame_mu + 0.5 * material.lame_lambda) * g * g
    assert float(strain_energy(stretched, topology, params)) == pytest.approx(expected, rel=1e-10)
    gradient = deformation_gradient(stretched[0][topology.faces], topology.dm_inverse)
    strain = green_strain(gradient)
    assert float(strain[:, 0, 0].abs().max() + strain[:, 1, 1].abs().max()) > 0
    assert float(stvk_energy_density(strain, 1.0, 0.0).max()) == pytest.approx(g * g, rel=1e-10)


def test_dihedral_angle_values_and_bending_energy():
    for angle in (0.0, 0.5, math.pi / 2, 3.0):
        vertices, faces = hinge_mesh(angle)
        topology = ClothTopology.from_mesh(vertices, faces)
        assert topology.hinges.shape == (1, 4)
        assert abs(float(topology.rest_angle[0])) == pytest.approx(angle, abs=1e-12)
    flat, faces = hinge_mesh(0.0)
    topology = ClothTopology.from_mesh(flat, faces)
    folded = torch.as_tensor(hinge_mesh(0.7)[0])[None]
    params = cotton()
    weight = 3.0 * 1.0 / (0.5 + 0.5)
    expected = 0.5 * MATERIAL_PRESETS["cotton"].bending_stiffness * weight * 0.7 ** 2
    assert float(topology.hinge_weight[0]) == pytest.approx(weight)
    assert float(bending_energy(folded, topology, params)) == pytest.approx(expected, rel=1e-10)


def test_wrapped_difference_keeps_folded_rest_angle_continuous():
    rest = torch.tensor([math.pi - 0.01], dtype=torch.float64)
    current = torch.tensor([-math.pi + 0.01], dtype=torch.float64)
    assert float(wrapped_angle_difference(current, rest)) == pytest.approx(0.02, abs=1e-9)


def test_gravity_and_inertia_values():
    vertices, faces = grid_cloth(3, 0.3)
    topology = ClothTopology.from_mesh(vertices, faces)
    density = torch.tensor([0.2], dtype=torch.float64)
    masses = topology.vertex_masses(density)
    assert float(masses.sum()) == pytest.approx(0.2 * 0.09, rel=1e-12)
    x = torch.as_tensor(vertices)[None]
    lifted = x + torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    assert float(gravity_energy(lifted, masses) - gravity_energy(x, masses)) == pytest.approx(0.2 * 0.09 * 9.81)
    assert float(inertia_energy(x, x, x, masses, 0.1)) == 0.0
    shifted = x + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    assert float(inertia_energy(shifted, x, x, masses, 0.1)) == pytest.approx(0.5 / 0.01 * 0.018 * 1e-4)
    with pytest.raises(ValueError, match="dt"):
        inertia_energy(x, x, x, masses, 0.0)


def test_zero_density_masses_stay_at_the_floor():
    vertices, faces = grid_cloth(3, 0.3)
    topology = ClothTopology.from_mesh(vertices, faces)
    masses = topology.vertex_masses(torch.tensor([0.0]))
    assert torch.all(masses == MASS_FLOOR_KG)


def test_degenerate_rest_triangles_are_guarded():
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 1], [0, 0, 1]])
    faces = np.array([[0, 1, 2], [0, 3, 4], [0, 1, 3]])
    topology = ClothTopology.from_mesh(vertices, faces)
    assert torch.all(topology.rest_area[:2] == 0) and float(topology.rest_area[2]) == pytest.approx(0.5)
    assert torch.all(topology.dm_inverse[:2] == 0)
    assert torch.isfinite(topology.dm_inverse).all() and torch.isfinite(topology.hinge_weight).all()
    noise = 0.01 * torch.randn(1, 5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = (torch.as_tensor(vertices)[None] + noise).requires_grad_(True)
    energy = strain_energy(x, topology, cotton()) + bending_energy(x, topology, cotton())
    energy.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_batched_materials_give_per_batch_energies():
    vertices, faces = grid_cloth(4, 0.2)
    topology = ClothTopology.from_mesh(vertices, faces)
    params = ClothParameters.from_materials([MATERIAL_PRESETS["silk"], MATERIAL_PRESETS["denim"]])
    stretched = (torch.as_tensor(vertices) * torch.tensor([1.05, 1.0, 1.0], dtype=torch.float64))[None].repeat(2, 1, 1)
    energy = strain_energy(stretched, topology, params)
    assert energy.shape == (2,)
    ratio = (55_000 + 42_500) / (16_500 + 2_500)
    assert float(energy[1] / energy[0]) == pytest.approx(ratio, rel=1e-10)


def perturbed_grid(seed: int = 0) -> tuple[ClothTopology, torch.Tensor]:
    vertices, faces = grid_cloth(3, 0.1)
    generator = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(vertices)[None] + 0.01 * torch.randn(1, len(vertices), 3, generator=generator,
                                                             dtype=torch.float64)
    return ClothTopology.from_mesh(vertices, faces), x


def test_gradients_match_finite_differences():
    topology, x = perturbed_grid()
    params = cotton()
    masses = topology.vertex_masses(params.density)
    x_current = x.detach() + 0.002
    x_previous = x.detach() - 0.001
    contact_points = x.detach() - torch.tensor([0.0, 0.001, 0.0], dtype=torch.float64)
    normals = torch.nn.functional.normalize(torch.randn(x.shape, dtype=torch.float64), dim=-1)
    energies = {
        "inertia": lambda y: inertia_energy(y, x_current, x_previous, masses, 1 / 30),
        "strain": lambda y: strain_energy(y, topology, params),
        "bending": lambda y: bending_energy(y, topology, params),
        "gravity": lambda y: gravity_energy(y, masses),
        "collision": lambda y: collision_energy(y, contact_points, normals, 2e-3, 1e6),
        "smoothness": lambda y: normal_smoothness_energy(y, topology),
    }
    for name, energy in energies.items():
        probe = x.detach().clone().requires_grad_(True)
        assert torch.autograd.gradcheck(energy, (probe,), eps=1e-7, atol=1e-6, rtol=1e-4), name


def test_separation_energy_value_and_gradients():
    inner_vertices, inner_faces = grid_cloth(2, 0.2)
    outer = torch.tensor([[[0.03, 0.0005, 0.02], [-0.04, 0.01, 0.0]]], dtype=torch.float64)
    face, bary = (torch.as_tensor(a) for a in inner_correspondence(outer[0].numpy(), inner_vertices, inner_faces))
    inner = torch.as_tensor(inner_vertices)[None]
    faces = torch.as_tensor(inner_faces)
    energy = separation_energy(outer, inner, faces, face, bary, margin=2e-3, stiffness=1e6)
    assert float(energy) == pytest.approx(1e6 * 0.0015 ** 3, rel=1e-9)
    outer_probe = outer.clone().requires_grad_(True)
    noise = 0.001 * torch.randn(inner.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    inner_probe = (inner + noise).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda o, i: separation_energy(o, i, faces, face, bary, 2e-3, 1e6),
                                    (outer_probe, inner_probe), eps=1e-7, atol=1e-6)


def test_membrane_hessian_matches_autograd_and_bending_blocks_are_psd():
    topology, x = perturbed_grid(1)
    params = cotton()
    corners = (x[0] * 1.2)[topology.faces]
    blocks = membrane_hessians(corners, topology.dm_inverse, topology.rest_area, params.lame_mu[0],
                               params.lame_lambda[0], params.thickness[0])
    for face in range(3):
        reference = torch.autograd.functional.hessian(
            lambda q: triangle_strain_energy(q.reshape(3, 3), topology.dm_inverse[face], topology.rest_area[face],
                                             params.lame_mu[0], params.lame_lambda[0], params.thickness[0]),
            corners[face].reshape(-1))
        assert torch.allclose(blocks[face], reference, rtol=1e-8, atol=1e-8 * float(reference.abs().max()))
    compressed = membrane_hessians((x[0] * 0.8)[topology.faces], topology.dm_inverse, topology.rest_area,
                                   params.lame_mu[0], params.lame_lambda[0], params.thickness[0])
    assert float(torch.linalg.eigvalsh(compressed).min()) > -1e-9 * float(compressed.abs().max())
    bending = bending_gauss_newton(x[0][topology.hinges], topology.rest_angle, topology.hinge_weight,
                                   params.bending_stiffness[0])
    assert float(torch.linalg.eigvalsh(bending).min()) > -1e-12


def test_dihedral_gradient_is_finite_at_flat_folded_and_degenerate_hinges():
    for angle in (0.0, math.pi, math.pi - 1e-9):
        vertices, faces = hinge_mesh(angle)
        x = torch.as_tensor(vertices)[None].requires_grad_(True)
        dihedral_angle(x, torch.tensor([[0, 1, 2, 3]])).sum().backward()
        assert torch.isfinite(x.grad).all()
    collapsed = torch.zeros(1, 4, 3, dtype=torch.float64, requires_grad=True)
    angle = dihedral_angle(collapsed, torch.tensor([[0, 1, 2, 3]]))
    angle.sum().backward()
    assert float(angle.detach()) == 0.0 and torch.all(collapsed.grad == 0)


def test_body_contacts_sign_and_previous_correspondence():
    body_vertices, body_faces = sphere_body(0.15, subdivisions=4)
    points = np.array([[0.0, 0.2, 0.0], [0.0, -0.1, 0.0], [0.1, 0.0, 0.0]])
    contact = body_contacts(points, body_vertices, body_faces)
    assert contact.signed_distance[0] == pytest.approx(0.05, abs=1e-3)
    assert contact.signed_distance[1] == pytest.approx(-0.05, abs=1e-3)
    assert contact.signed_distance[2] == pytest.approx(-0.05, abs=1e-3)
    assert np.allclose(np.linalg.norm(contact.normal, axis=1), 1.0)
    moved = body_vertices + np.array([0.0, 0.01, 0.0])
    kept = body_contacts(points, moved, body_faces, previous_faces=contact.face)
    assert np.array_equal(kept.face, contact.face)
    assert kept.signed_distance[0] == pytest.approx(0.04, abs=1e-3)


def test_collision_energy_is_zero_beyond_margin_and_cubic_inside():
    x = torch.tensor([[[0.0, 0.003, 0.0], [0.0, 0.001, 0.0]]], dtype=torch.float64)
    points = torch.zeros_like(x)
    normals = torch.tensor([[[0.0, 1.0, 0.0]] * 2], dtype=torch.float64)
    assert float(collision_energy(x, points, normals, 2e-3, 1e6)) == pytest.approx(1e6 * 1e-9)


def test_non_finite_inputs_are_rejected_by_name():
    vertices, faces = grid_cloth(2, 0.1)
    topology = ClothTopology.from_mesh(vertices, faces)
    bad = torch.as_tensor(vertices)[None].clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN or inf"):
        strain_energy(bad, topology, cotton())
    with pytest.raises(ValueError, match="x_previous"):
        good = torch.as_tensor(vertices)[None]
        inertia_energy(good, good, bad, topology.vertex_masses(torch.tensor([0.2])), 0.1)
    with pytest.raises(ValueError, match="rest_vertices"):
        ClothTopology.from_mesh(bad[0].numpy(), faces)
    with pytest.raises(ValueError, match="lame_mu"):
        ClothParameters.from_materials(Material("bad", 0.2, float("inf"), 1.0, 1e-6))
    with pytest.raises(ValueError, match="shape"):
        strain_energy(torch.zeros(1, 2, 3, dtype=torch.float64), topology, cotton())
