"""Table I metrics on hand-made cases with known answers."""
import numpy as np
import pytest
import torch
import trimesh

from cha_core.garments import MATERIAL_PRESETS
from cha_core.metrics import (chamfer_distance, collision_rate_gaps, collision_rate_hood, frame_energy,
                              max_penetration_depth, principal_stretch, strain_percentiles)
from cha_core.physics import ClothParameters, ClothTopology
from cha_core.physics.scenes import grid_cloth

BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
BOX_VERTICES, BOX_FACES = np.asarray(BOX.vertices), np.asarray(BOX.faces)


def test_chamfer_of_identical_shifted_and_uneven_sets():
    points = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    assert chamfer_distance(points, points) == 0.0
    assert chamfer_distance(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.3]])) == pytest.approx(0.3)
    near = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    reference = np.array([[0.0, 0, 0]])
    assert chamfer_distance(near, reference) == pytest.approx(0.5 * (0.5 + 0.0))
    with pytest.raises(ValueError, match="points contains NaN"):
        chamfer_distance(np.full((2, 3), np.nan), reference)


def test_collision_rates_gaps_and_hood_definitions_differ_as_stated():
    points = np.array([[0.0, 0.0, 0.3],       # 0.2 m inside the box (face at z = 0.5)
                       [0.0, 0.0, 0.4995],    # 0.5 mm inside
                       [0.0, 0.0, 0.5005],    # 0.5 mm outside: inside HOOD's 1 mm band
                       [0.0, 0.0, 0.8]])      # 0.3 m outside
    assert collision_rate_gaps(points, BOX_VERTICES, BOX_FACES) == pytest.approx(50.0)
    assert collision_rate_hood(points, BOX_VERTICES, BOX_FACES) == pytest.approx(75.0)
    assert collision_rate_hood(points, BOX_VERTICES, BOX_FACES, threshold=0.5) == pytest.approx(100.0)
    assert max_penetration_depth(points, BOX_VERTICES, BOX_FACES) == pytest.approx(0.2)
    assert max_penetration_depth(points[2:], BOX_VERTICES, BOX_FACES) == 0.0


def test_frame_energy_is_the_stated_sum():
    vertices, faces = grid_cloth(4, 0.2, height=1.0)
    topology = ClothTopology.from_mesh(vertices, faces)
    material = MATERIAL_PRESETS["cotton"]
    params = ClothParameters.from_materials(material)
    x = torch.as_tensor(vertices)[None]
    mass = material.density * 0.04
    assert float(frame_energy(x, x, x, topology, params, 1 / 30)) == pytest.approx(mass * 9.81 * 1.0)
    moved = x + torch.tensor([0.0, -0.01, 0.0], dtype=torch.float64)
    expected = 0.5 * 900 * mass * 1e-4 + mass * 9.81 * 0.99
    assert float(frame_energy(moved, x, x, topology, params, 1 / 30)) == pytest.approx(expected)
    stretched = x * torch.tensor([1.1, 1.0, 1.0], dtype=torch.float64)
    g = 0.5 * (1.1 ** 2 - 1)
    strain = 0.04 * material.thickness * (material.lame_mu + 0.5 * material.lame_lambda) * g * g
    assert float(frame_energy(stretched, stretched, stretched, topology, params, 1 / 30)) == pytest.approx(
        strain + mass * 9.81, rel=1e-9)


def test_strain_percentiles_of_rest_and_uniform_stretch():
    vertices, faces = grid_cloth(5, 0.3)
    topology = ClothTopology.from_mesh(vertices, faces)
    assert max(abs(v) for v in strain_percentiles(vertices, topology).values()) < 1e-12
    stretched = vertices * np.array([1.1, 1.0, 1.0])
    assert all(v == pytest.approx(0.1) for v in strain_percentiles(stretched, topology).values())
    half = vertices.copy()
    half[:, 0] = np.where(vertices[:, 0] > 0, vertices[:, 0] * 1.2, vertices[:, 0])
    stretch = principal_stretch(half, topology)
    assert stretch.max() == pytest.approx(0.2, abs=1e-9) and stretch.min() == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="shape"):
        strain_percentiles(vertices[:3], topology)
