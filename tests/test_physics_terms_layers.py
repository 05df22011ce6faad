"""Per-term switches of the incremental potential, the exact-if-definite Newton Hessian, and the
joint two-way multi-garment solve with garment-garment separation (Eq. 20)."""
import numpy as np
import pytest
import torch
import trimesh

from cha_core.garments import MATERIAL_PRESETS
from cha_core.garments.geometry import SurfaceQuery, compact
from cha_core.metrics import max_penetration_depth
from cha_core.physics import (ClothParameters, ClothSolver, ClothState, ClothTopology, SolverConfig, StepProblem,
                              gravity_energy, incremental_potential, strain_energy)
from cha_core.physics.layered import LayeredClothSolver, LayerPair, coupled_groups
from cha_core.physics.scenes import grid_cloth, sphere_body
from cha_core.physics.terms import TERM_NAMES, EnergyTerms

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SPHERE = sphere_body(0.15)


def test_each_switch_removes_exactly_its_term():
    vertices, faces = grid_cloth(4, 0.2, height=0.16)
    topology = ClothTopology.from_mesh(vertices, faces)
    params = ClothParameters.from_materials(MATERIAL_PRESETS["cotton"])
    masses = topology.vertex_masses(params.density)
    x0 = torch.as_tensor(vertices)[None]
    x = x0 + 0.01 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    points = torch.as_tensor(vertices * [1.0, 0.0, 1.0] + [0.0, 0.165, 0.0])[None]
    normals = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(points)

    def energy(terms):
        problem = StepProblem(topology, params, x0, x0, masses, points, normals, 1 / 30, 2e-3, 1e6, terms=terms)
        return float(incremental_potential(x, problem)[0])

    total = energy(EnergyTerms())
    parts = {name: total - energy(EnergyTerms(**{name: False})) for name in TERM_NAMES}
    assert abs(parts["strain"] - float(strain_energy(x, topology, params)[0])) < 1e-9 * abs(total)
    assert abs(parts["gravity"] - float(gravity_energy(x, masses)[0])) < 1e-12
    assert parts["separation"] == 0.0 and parts["friction"] == 0.0   # no layers, no friction lag in this problem
    assert all(parts[name] > 0 for name in ("inertia", "strain", "bending", "collision"))
    assert energy(EnergyTerms.only()) == 0.0
    assert EnergyTerms.only("gravity", "inertia").enabled() == ("inertia", "gravity")
    with pytest.raises(ValueError, match="unknown terms"):
        EnergyTerms.only("wind")
    with pytest.raises(ValueError, match="must be a bool"):
        SolverConfig(terms=EnergyTerms(inertia=1)).validate()


def test_without_inertia_the_step_is_the_static_equilibrium():
    vertices, faces = grid_cloth(6, 0.36, height=0.155)
    config = SolverConfig(tolerance=1e-3, terms=EnergyTerms(inertia=False))
    solver = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"], config)
    state, stats = solver.step(ClothState.at_rest(vertices), *SPHERE, 1 / 30)
    assert stats.converged and stats.residual <= 1e-3
    draped = state.x_current.numpy()
    assert draped[:, 1].min() < 0.155 - 0.02                  # it sags over the sphere in one step
    assert max_penetration_depth(draped, *SPHERE) == 0.0
    # without inertia the step does not depend on the velocity the cloth had
    moving = ClothState(torch.as_tensor(vertices), torch.as_tensor(vertices + [0.0, 0.02, 0.01]))
    same, same_stats = solver.step(moving, *SPHERE, 1 / 30)
    assert same_stats.converged
    assert float((same.x_current - state.x_current).abs().max()) < 1e-6
    inertial = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"],
                           SolverConfig(tolerance=1e-3))
    _, dynamic = inertial.step(ClothState.at_rest(vertices), *SPHERE, 1 / 30)
    assert dynamic.energy > stats.energy                    # the inertia term is part of the dynamic potential only


def test_exact_hessian_finds_the_projected_minimiser_in_fewer_iterations():
    vertices, faces = grid_cloth(8, 0.36, height=0.155)
    results = {}
    for hessian in ("exact_if_definite", "projected"):
        solver = ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS["cotton"],
                             SolverConfig(tolerance=1e-4, hessian=hessian, max_iterations=300))
        state, iterations = ClothState.at_rest(vertices), 0
        for _ in range(5):
            state, stats = solver.step(state, *SPHERE, 1 / 30)
            assert stats.converged
            iterations += stats.iterations
        results[hessian] = (state.x_current, iterations, stats)
    assert float((results["exact_if_definite"][0] - results["projected"][0]).abs().max()) < 1e-5
    assert results["exact_if_definite"][1] < results["projected"][1]
    assert results["projected"][2].projected_factorisations == results["projected"][2].factorisations
    with pytest.raises(ValueError, match="hessian"):
        SolverConfig(hessian="dense").validate()


def sheets(inner_material="cotton", outer_material="denim"):
    inner, faces = grid_cloth(8, 0.36, height=0.153)
    outer, _ = grid_cloth(8, 0.36, height=0.158)

    def solver(vertices, material):
        return ClothSolver(ClothTopology.from_mesh(vertices, faces), MATERIAL_PRESETS[material],
                           SolverConfig(tolerance=1e-2))

    return inner, outer, faces, {"inner": solver(inner, inner_material), "outer": solver(outer, outer_material)}


def test_joint_layers_stay_separated_and_the_outer_layer_presses_on_the_inner():
    inner, outer, faces, solvers = sheets()
    layered = LayeredClothSolver(solvers, [("outer", "inner")])
    alone = ClothSolver(ClothTopology.from_mesh(inner, faces), MATERIAL_PRESETS["cotton"], SolverConfig(tolerance=1e-2))
    states = {"inner": ClothState.at_rest(inner), "outer": ClothState.at_rest(outer)}
    single = ClothState.at_rest(inner)
    for _ in range(6):
        states, stats = layered.step(states, *SPHERE, 1 / 30)
        single, _ = alone.step(single, *SPHERE, 1 / 30)
        assert stats.converged and stats.residual <= 1e-2
        assert stats.kept_vertices[("outer", "inner")] > 0
        assert stats.min_layer_distance > 1e-3                 # outside the inner layer, near its 2 mm margin
        assert min(stats.min_signed_distance.values()) > 0.0
    # two-way: the denim on top pushes the cotton further down than the cotton falls alone
    assert float(states["inner"].x_current[:, 1].min()) < float(single.x_current[:, 1].min()) - 5e-3


def test_joint_solve_without_pairs_is_the_separate_solves():
    inner, outer, faces, solvers = sheets()
    layered = LayeredClothSolver(solvers, [])
    states = {"inner": ClothState.at_rest(inner), "outer": ClothState.at_rest(outer)}
    separate = {name: ClothSolver(ClothTopology.from_mesh(v, faces), MATERIAL_PRESETS[m], SolverConfig(tolerance=1e-2))
                for name, v, m in (("inner", inner, "cotton"), ("outer", outer, "denim"))}
    alone = {"inner": ClothState.at_rest(inner), "outer": ClothState.at_rest(outer)}
    for _ in range(2):
        states, stats = layered.step(states, *SPHERE, 1 / 30)
        alone = {name: separate[name].step(alone[name], *SPHERE, 1 / 30)[0] for name in alone}
        assert stats.converged and stats.kept_vertices == {}
    for name in alone:
        assert float((states[name].x_current - alone[name].x_current).abs().max()) < 2e-4


def test_a_pair_that_keeps_no_vertices_is_solved_exactly_like_separate_garments():
    inner, outer, faces, solvers = sheets()
    outer = outer + np.array([0.0, 0.05, 0.0])                 # 5 cm above: beyond the 3 cm overlap distance
    layered = LayeredClothSolver(solvers, [("outer", "inner")])
    separate = {name: ClothSolver(ClothTopology.from_mesh(v, faces), MATERIAL_PRESETS[m], SolverConfig(tolerance=1e-2))
                for name, v, m in (("inner", inner, "cotton"), ("outer", outer - [0.0, 0.05, 0.0], "denim"))}
    states = {"inner": ClothState.at_rest(inner), "outer": ClothState.at_rest(outer)}
    alone = dict(states)
    for _ in range(2):
        states, stats = layered.step(states, *SPHERE, 1 / 30)
        solved = {name: separate[name].step(alone[name], *SPHERE, 1 / 30) for name in alone}
        alone = {name: state for name, (state, _) in solved.items()}
        assert stats.kept_vertices == {("outer", "inner"): 0} and stats.converged
        assert stats.iterations == sum(step_stats.iterations for _, step_stats in solved.values())
    for name in alone:
        assert torch.equal(states[name].x_current, alone[name].x_current)
    groups = coupled_groups(["inner", "outer", "skirt"], [LayerPair("skirt", "inner")])
    assert groups == [("inner", "skirt"), ("outer",)]

def test_layer_pairs_are_validated():
    _, _, _, solvers = sheets()
    with pytest.raises(ValueError, match="two different garments"):
        LayeredClothSolver(solvers, [("outer", "skirt")])
    with pytest.raises(ValueError, match="cycle"):
        LayeredClothSolver(solvers, [("outer", "inner"), ("inner", "outer")])


def band(offset, y_range, subdivisions=2):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.15 + offset)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    centre_y = vertices[faces].mean(axis=1)[:, 1]
    return compact(vertices, faces[(centre_y > y_range[0]) & (centre_y < y_range[1])])


def test_shirt_over_pants_on_a_moving_body_stays_separated():
    pants = band(0.008, (-1.0, 0.03))
    shirt = band(0.012, (-0.05, 1.0))
    solvers = {name: ClothSolver(ClothTopology.from_mesh(*mesh), MATERIAL_PRESETS[material], SolverConfig(tolerance=1e-2))
               for name, mesh, material in (("pants", pants, "denim"), ("shirt", shirt, "cotton"))}
    layered = LayeredClothSolver(solvers, [("shirt", "pants")])
    states = {"pants": ClothState.at_rest(pants[0]), "shirt": ClothState.at_rest(shirt[0])}
    body_vertices, body_faces = sphere_body(0.15, subdivisions=3)
    distances, depths = [], []
    for frame in range(1, 6):
        body = body_vertices + [0.01 * frame, 0.0, 0.0]         # 0.3 m/s sideways
        states, stats = layered.step(states, body, body_faces, 1 / 30)
        assert stats.converged
        kept = layered.kept_vertices(layered.pairs[0], {n: s.x_current.numpy() for n, s in states.items()},
                                     SurfaceQuery(body, body_faces))
        inner = SurfaceQuery(states["pants"].x_current.numpy(), pants[1])
        distances.append(inner.signed_distance(states["shirt"].x_current.numpy()[kept]).min())
        depths.append(max(max_penetration_depth(s.x_current.numpy(), body, body_faces) for s in states.values()))
    assert min(distances) > 0.0
    assert depths == [0.0] * len(depths)
