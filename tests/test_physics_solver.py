"""Reference implicit solver: exact free fall, convergence to the stated tolerance, Newton and
L-BFGS agreement, contact with a sphere, previous-frame correspondence, body stages for a fast
limb, and a T-shirt from cha_core.garments settling on the anny body."""
import os

import numpy as np
import pytest
import torch

from cha_core.garments import MATERIAL_PRESETS
from cha_core.metrics import collision_rate_gaps, frame_energy, max_penetration_depth
from cha_core.physics import ClothParameters, ClothSolver, ClothState, ClothTopology, SolverConfig
from cha_core.physics.scenes import capsule_body, grid_cloth, sphere_body
from cha_core.physics.solver import _factorise, _GarmentSystem, positive_definite_factor

FAR_BODY = sphere_body(0.05, centre=(0.0, 10.0, 0.0), subdivisions=1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_free_fall_matches_the_discrete_trajectory_exactly():
    vertices, faces = grid_cloth(4, 0.2, height=1.0)
    solver = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"],
                         SolverConfig(tolerance=1e-6))
    state, dt = ClothState.at_rest(vertices), 1 / 30
    for step in range(1, 6):
        state, stats = solver.step(state, *FAR_BODY, dt)
        assert stats.converged and stats.residual <= 1e-6
        drop = 9.81 * dt ** 2 * step * (step + 1) / 2
        assert np.allclose(state.x_current[:, 1].numpy(), 1.0 - drop, atol=1e-9)
        assert np.allclose(state.x_current[:, [0, 2]].numpy(), vertices[:, [0, 2]], atol=1e-9)


def drape(config: SolverConfig, frames: int = 6, cells: int = 8):
    vertices, faces = grid_cloth(cells, 0.36, height=0.155)
    body = sphere_body(0.15)
    topology = ClothTopology.from_mesh(vertices, faces)
    solver = ClothSolver(topology, MATERIAL_PRESETS["cotton"], config)
    state, history = ClothState.at_rest(vertices), []
    for _ in range(frames):
        state, stats = solver.step(state, *body, 1 / 30)
        history.append(stats)
    return state, history, body, topology


def test_drape_on_sphere_converges_without_penetration():
    state, history, body, _ = drape(SolverConfig(tolerance=1e-2))
    assert all(stats.converged and stats.residual <= 1e-2 for stats in history)
    assert all(stats.iterations >= 1 and stats.ms > 0 and np.isfinite(stats.energy) for stats in history)
    assert max_penetration_depth(state.x_current.numpy(), *body) == 0.0
    assert min(stats.min_signed_distance for stats in history) > 1e-3
    sagging = state.x_current[:, 1].numpy()
    assert sagging.min() < 0.155 - 0.02


def test_newton_and_lbfgs_agree_on_the_minimiser():
    newton, newton_stats, _, _ = drape(SolverConfig(tolerance=1e-6), frames=3, cells=6)
    lbfgs, stats, _, _ = drape(SolverConfig(method="lbfgs", tolerance=1e-2, max_iterations=1500), frames=3, cells=6)
    assert all(s.converged for s in newton_stats + stats)
    assert float((newton.x_current - lbfgs.x_current).abs().max()) < 5e-5


def test_tighter_tolerance_moves_the_answer_less_than_the_looser_one():
    loose, loose_stats, _, _ = drape(SolverConfig(tolerance=1.0), frames=2)
    tight, tight_stats, _, _ = drape(SolverConfig(tolerance=1e-4), frames=2)
    reference, _, _, _ = drape(SolverConfig(tolerance=1e-8, max_iterations=200), frames=2)
    assert sum(s.iterations for s in loose_stats) <= sum(s.iterations for s in tight_stats)
    assert (float((tight.x_current - reference.x_current).abs().max())
            <= float((loose.x_current - reference.x_current).abs().max()) + 1e-12)


def test_previous_frame_correspondence_keeps_faces_and_matches_nearest():
    nearest, _, body, _ = drape(SolverConfig(), frames=4)
    previous, stats, _, _ = drape(SolverConfig(correspondence="previous"), frames=4)
    assert previous.contact_faces is not None and previous.contact_faces.shape == (81,)
    assert float((nearest.x_current - previous.x_current).abs().max()) < 2e-3
    assert max_penetration_depth(previous.x_current.numpy(), *body) == 0.0


def test_bad_config_and_inputs_are_rejected():
    vertices, faces = grid_cloth(2, 0.1)
    topology = ClothTopology.from_mesh(vertices, faces)
    with pytest.raises(ValueError, match="method"):
        ClothSolver(topology, MATERIAL_PRESETS["cotton"], SolverConfig(method="euler"))
    with pytest.raises(ValueError, match="B = 1"):
        ClothSolver(topology, ClothParameters.from_materials([MATERIAL_PRESETS["cotton"]] * 2))
    solver = ClothSolver(topology, MATERIAL_PRESETS["cotton"])
    with pytest.raises(ValueError, match="shape"):
        solver.step(ClothState.at_rest(vertices[:4]), *FAR_BODY, 0.1)


def sleeve_on_limb(around: int = 24, rings: int = 9, radius: float = 0.04, length: float = 0.16
                   ) -> tuple[np.ndarray, np.ndarray]:
    """An open cloth tube along z (a sleeve): vertices (around·rings, 3), faces wound outward."""
    angles = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    vertices = np.array([[radius * np.cos(a), radius * np.sin(a), z]
                         for z in np.linspace(-0.5 * length, 0.5 * length, rings) for a in angles])
    ring = np.arange(around)
    first = (np.arange(rings - 1)[:, None] * around + ring).ravel()
    second = (np.arange(rings - 1)[:, None] * around + (ring + 1) % around).ravel()
    faces = np.concatenate([np.stack([first, second, second + around], 1),
                            np.stack([first, second + around, first + around], 1)])
    return vertices, faces


def arm(x: float, radius: float = 0.03):
    return capsule_body(np.array([x, 0.0, -0.2]), np.array([x, 0.0, 0.2]), radius)


def sleeve_after_a_fast_swing(max_body_stages: int, swing: float = 0.06):
    """A sleeve (radius 4 cm) at rest on an arm (radius 3 cm), then the arm moves `swing` m
    sideways in one 1/30 s frame (1.8 m/s for 6 cm): the sleeve state and the second step's stats."""
    vertices, faces = sleeve_on_limb()
    solver = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"],
                         SolverConfig(tolerance=1e-2, max_iterations=200, max_body_stages=max_body_stages))
    state, _ = solver.step(ClothState.at_rest(vertices), *arm(0.0), 1 / 30)
    return solver.step(state, *arm(swing), 1 / 30)


def test_a_fast_arm_stays_inside_its_sleeve():
    """Without body stages the sleeve's front wall starts inside the moved arm, 2 cm behind its
    axis: its closest points lie on the arm's back and the wall is pushed out backwards, through
    the arm (the arm leaves the sleeve; the same tunnelling left 16 mm penetrations in the T-shirt
    bench). With stages (≤ 2 cm of body travel each) the sleeve is carried along."""
    swing, margin = 0.06, SolverConfig().collision_margin
    single, single_stats = sleeve_after_a_fast_swing(max_body_stages=1)
    assert single_stats.body_stages == 1 and single_stats.converged
    assert float(single.x_current[:, 0].max()) < swing - 0.02     # the arm's axis is outside the sleeve
    staged, stats = sleeve_after_a_fast_swing(max_body_stages=16)
    assert stats.body_stages == 3 and stats.converged
    x = staged.x_current.numpy()
    assert x[:, 0].min() < swing - 0.03 and x[:, 0].max() > swing + 0.03   # the sleeve is around the arm
    assert max_penetration_depth(x, *arm(swing)) == 0.0
    assert 0.0 < stats.min_signed_distance < 2.5 * margin    # outside, and pressed on by the arm
    assert np.allclose(staged.body_vertices, arm(swing)[0])


def test_a_slow_body_takes_one_stage_and_the_same_path():
    vertices, faces = grid_cloth(6, 0.3, height=0.155)
    topology = ClothTopology.from_mesh(vertices, faces)
    results = []
    for stages in (1, 16):
        solver = ClothSolver(topology, MATERIAL_PRESETS["cotton"], SolverConfig(max_body_stages=stages))
        state = ClothState.at_rest(vertices)
        for lift in (0.0, 0.01, 0.019):     # the sphere rises 1 cm, then 0.9 cm a frame
            state, stats = solver.step(state, *sphere_body(0.15, centre=(0.0, lift, 0.0)), 1 / 30)
            assert stats.body_stages == 1
        results.append(state.x_current)
    assert torch.equal(*results)


def compressed_sheet_problem(linear_solver: str, dt: float = 1 / 30):
    """A 7×7 sheet squeezed to 60 % in-plane (StVK's exact Hessian is indefinite there)."""
    vertices, faces = grid_cloth(6, 0.3, height=1.0)
    solver = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"],
                         SolverConfig(linear_solver=linear_solver))
    squeezed = vertices * np.array([0.6, 1.0, 0.6]) + np.random.default_rng(0).normal(0.0, 1e-3, vertices.shape)
    problem, start, _ = solver.prepare(ClothState.at_rest(squeezed), *FAR_BODY, dt)
    return solver, problem, start


def test_cholmod_and_superlu_agree_on_definiteness_and_the_newton_step(capfd):
    solver, problem, start = compressed_sheet_problem("cholmod")
    exact, projected = (solver.newton_matrix(start, problem, exact) for exact in (True, False))
    assert np.linalg.eigvalsh(exact.toarray()).min() < -100.0  # indefinite: both must refuse it
    assert positive_definite_factor(exact, "cholmod") is None
    assert positive_definite_factor(exact, "superlu") is None
    _, gradient = solver.energy_and_gradient(start, problem)
    rhs = gradient[0].double().reshape(-1).numpy()
    steps = [positive_definite_factor(projected, backend).solve(rhs) for backend in ("cholmod", "superlu")]
    assert np.linalg.norm(projected @ steps[0] - rhs) <= 1e-10 * np.linalg.norm(rhs)
    assert np.allclose(steps[0], steps[1], rtol=0.0, atol=1e-12 * np.abs(steps[1]).max())
    assert "CHOLMOD" not in capfd.readouterr().out  # the expected not-positive-definite warning is captured


def test_cholmod_and_superlu_solves_take_the_same_path():
    results = {}
    for backend in ("cholmod", "superlu"):
        state, history, _, _ = drape(SolverConfig(tolerance=1e-6, linear_solver=backend), frames=3, cells=6)
        results[backend] = state, [(s.iterations, s.factorisations, s.projected_factorisations) for s in history]
    (cholmod, cholmod_counts), (superlu, superlu_counts) = results["cholmod"], results["superlu"]
    assert cholmod_counts == superlu_counts
    assert sum(projected for _, _, projected in cholmod_counts) < sum(all_ for _, all_, _ in cholmod_counts)
    assert float((cholmod.x_current - superlu.x_current).abs().max()) < 1e-9


def test_an_indefinite_exact_matrix_falls_back_to_the_projected_one():
    solver, problem, start = compressed_sheet_problem("cholmod")
    system = _GarmentSystem(solver, problem)
    factor, exact = _factorise(system, start, True, "cholmod")
    assert not exact and system.factorisations == [2, 1]
    state, stats = solver.step(ClothState(start[0], start[0]), *FAR_BODY, 1 / 30)
    assert stats.converged and stats.projected_factorisations >= 1
    with pytest.raises(ValueError, match="linear_solver"):
        SolverConfig(linear_solver="cg").validate()


ANNY_CACHE = os.environ.setdefault("ANNY_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "anny"))


@pytest.mark.skipif(not os.path.isdir(ANNY_CACHE), reason="anny cache (.cache/anny) not built")
def test_tshirt_settles_on_the_anny_body():
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.garments import make_garment

    avatar = make_body_avatar(None, "physics-test")
    garment = make_garment("tshirt", avatar, material="cotton")
    body_vertices, body_faces = avatar.body.vertices.astype(np.float64), avatar.body.faces
    topology = ClothTopology.from_mesh(garment.mesh.vertices, garment.mesh.faces)
    solver = ClothSolver(topology, MATERIAL_PRESETS["cotton"], SolverConfig(tolerance=0.5))
    state = ClothState.at_rest(garment.mesh.vertices)
    params = ClothParameters.from_materials(MATERIAL_PRESETS["cotton"])
    potentials = []
    for _ in range(2):
        previous = state
        state, stats = solver.step(state, body_vertices, body_faces, 1 / 30)
        assert stats.converged
        energy = frame_energy(state.x_current[None], previous.x_current[None], previous.x_previous[None],
                              topology, params, 1 / 30)
        potentials.append(float(energy))
        assert collision_rate_gaps(state.x_current.numpy(), body_vertices, body_faces) < 0.1
    assert potentials[-1] < potentials[0]
    assert float(state.x_current[:, 1].mean()) < float(garment.mesh.vertices[:, 1].mean())
