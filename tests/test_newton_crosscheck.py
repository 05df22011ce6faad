"""newton cross-check: the reference runs, agrees with our solver on a drape, the sweep produces rows."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cha_core.avatar.materials import MATERIAL_PRESETS
from cha_core.metrics import signed_distances
from cha_core.physics import SolverConfig
from cha_bench.physics.newton_reference import flattened_panels, newton_material
from cha_bench.physics.sweep import drape_scene, run_sweep, simulate_newton, simulate_ours

newton = pytest.importorskip("newton", reason="newton is not installed (pip install newton==1.8.0)")
from cha_bench.physics.newton_reference import NewtonConfig  # noqa: E402


def test_material_mapping_matches_stvk_small_strain_stiffness():
    cotton = MATERIAL_PRESETS["cotton"]
    mapped = newton_material(cotton)
    h = cotton.thickness
    assert mapped.style3d_stretch[0] == pytest.approx((2 * 23_600.0 + 44_400.0) * h)
    assert mapped.style3d_stretch[2] == pytest.approx(23_600.0 * h)
    assert (mapped.vbd_mu, mapped.vbd_lambda) == pytest.approx((23_600.0 * h, 44_400.0 * h))


def test_flattened_panels_keep_rest_edge_lengths():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(5, 3))
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    panel, indices = flattened_panels(vertices, faces)
    for face, corners in zip(faces, indices):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            assert np.linalg.norm(panel[corners[a]] - panel[corners[b]]) == pytest.approx(
                np.linalg.norm(vertices[face[a]] - vertices[face[b]]))
        edge1, edge2 = panel[corners[1]] - panel[corners[0]], panel[corners[2]] - panel[corners[0]]
        assert edge1[0] * edge2[1] - edge1[1] * edge2[0] > 0


@pytest.fixture(scope="module")
def drape():
    return drape_scene(cells=10, size=0.4, frames=12)


@pytest.fixture(scope="module")
def ours_drape(drape):
    return simulate_ours(drape, SolverConfig(tolerance=5e-2, max_iterations=30, dtype=torch.float32))[0]


@pytest.mark.parametrize(("config", "mean_tolerance", "max_tolerance"), [
    # measured: style3d 2x10 last-frame mean 31 mm, max over frames 160 mm (the cloth's corners:
    # 10 PD iterations per substep are far from converged, and its 2 substeps take Euler steps
    # of Δt/2 where ours takes Δt); VBD 1x200 (the same Δt as ours, iterated to near convergence)
    # mean 16 mm, max 26 mm, the rest being the contact and bending models
    (NewtonConfig(solver="style3d", substeps=2, iterations=10), 0.04, 0.2),
    (NewtonConfig(solver="vbd", substeps=1, iterations=200), 0.02, 0.04)], ids=["style3d-2x10", "vbd-1x200"])
def test_newton_drape_is_finite_without_tunnelling_and_agrees_with_ours(drape, ours_drape, config, mean_tolerance,
                                                                        max_tolerance):
    positions, _ = simulate_newton(drape, config)
    assert positions.shape == (drape.frame_count, drape.vertex_count, 3)
    assert np.isfinite(positions).all()
    # the cloth fell onto the sphere, its centre vertex rests on the top (y = radius + contact
    # radius) and no vertex went deeper than 5 mm into it (measured: style3d 0, VBD 3.8 mm)
    centre = drape.vertex_count // 2
    assert positions[-1, :, 1].mean() < drape.initial_positions[:, 1].mean() - 0.03
    assert 0.145 < positions[-1, centre, 1] < 0.16
    for frame in range(drape.frame_count):
        assert signed_distances(positions[frame], drape.body_vertices[frame], drape.body_faces).min() > -5e-3
    distance = np.linalg.norm(positions - ours_drape, axis=2)
    assert distance[-1].mean() < mean_tolerance
    assert distance.max() < max_tolerance
    if config.substeps == 1:
        # free fall before contact: the same backward-Euler step as ours, to 1 mm
        assert distance[1].max() < 1e-3


def test_sweep_produces_scored_rows():
    scene = drape_scene(cells=6, size=0.3, frames=4)
    rows = run_sweep(scene, [SolverConfig(tolerance=3e-1, max_iterations=10)],
                     [NewtonConfig(solver="style3d", substeps=1, iterations=5)],
                     reference=SolverConfig(tolerance=5e-2, max_iterations=50))
    assert [row.solver for row in rows] == ["ours", "ours", "newton-style3d"]
    assert rows[0].chamfer_mm == 0.0 and rows[0].max_distance_mm == 0.0
    for row in rows:
        assert row.vertices == 49
        assert np.isfinite([row.chamfer_mm, row.collision_rate, row.energy_j, row.ms_per_frame]).all()
        assert row.ms_per_frame > 0 and len(row.per_frame_chamfer_mm) == 3
    assert rows[0].converged_fraction == 1.0 and np.isnan(rows[2].converged_fraction)
    assert rows[2].chamfer_mm > 0.0
