"""Static cloth recovery (Eq. 9–13): wrinkles removed, the garment kept outside the body, noisy
meshes cleaned and kept finite, bad inputs rejected."""
from dataclasses import replace

import numpy as np
import pytest

from cha_core.avatar.model import GarmentData, MeshData
from cha_bench.recovery import bunch_wrinkles
from cha_core.recovery.edge_collapse import EdgeCollapseConfig
from cha_core.recovery.rest_state import RecoveryConfig, clean_mesh, recover_garment, recover_rest_state
from cha_core.garments import MATERIAL_PRESETS
from cha_core.metrics import max_penetration_depth
from cha_core.physics.scenes import capsule_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BODY = capsule_body(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.6, 0.0]), 0.1, sections=24)


def open_tube(radius: float = 0.115, bottom: float = 0.1, top: float = 0.45, around: int = 28, rows: int = 22):
    """Open cylinder about the y axis, faces wound outwards: vertices (around·rows, 3), faces."""
    angle = np.linspace(0, 2 * np.pi, around, endpoint=False)
    height = np.linspace(bottom, top, rows)
    grid_angle, grid_height = np.meshgrid(angle, height, indexing="ij")
    vertices = np.stack([radius * np.cos(grid_angle.ravel()), grid_height.ravel(),
                         radius * np.sin(grid_angle.ravel())], 1)
    index = np.arange(around * rows).reshape(around, rows)
    a, b = index[:, :-1].ravel(), np.roll(index, -1, axis=0)[:, :-1].ravel()
    c, d = np.roll(index, -1, axis=0)[:, 1:].ravel(), index[:, 1:].ravel()
    faces = np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, c], 1)])
    return vertices, faces


def test_wrinkled_tube_recovers_its_rest_state_outside_the_body():
    vertices, faces = open_tube()
    rim = vertices[:, 1] > 0.449
    wrinkled = bunch_wrinkles(vertices, faces, amplitude=0.006, wavelength=0.06)
    assert max_penetration_depth(wrinkled, *BODY) == 0.0
    config = RecoveryConfig(clean=False)
    rest = recover_rest_state(vertices, faces, *BODY, config, pinned=rim)
    recovered = recover_rest_state(wrinkled, faces, *BODY, config, pinned=rim)
    assert rest.converged and recovered.converged
    excess_before = recovered.wrinkle_energy_before - rest.wrinkle_energy_after
    excess_after = recovered.wrinkle_energy_after - rest.wrinkle_energy_after
    assert excess_before > 0 and excess_after < 0.2 * excess_before
    assert recovered.min_signed_distance_after > 0 and max_penetration_depth(recovered.vertices, *BODY) == 0.0
    to_rest = np.linalg.norm(recovered.vertices - rest.vertices, axis=1).mean()
    assert to_rest < 0.5 * np.linalg.norm(wrinkled - vertices, axis=1).mean()
    assert np.array_equal(recovered.vertices[rim], wrinkled[rim])  # pinned vertices stay


def test_vertices_starting_inside_the_body_are_pushed_out():
    vertices, faces = open_tube(radius=0.104)
    wrinkled = bunch_wrinkles(vertices, faces, amplitude=0.008, wavelength=0.06)
    assert max_penetration_depth(wrinkled, *BODY) > 0.003
    # frictionless: these folds are excess length along the tube, which must slide out of them
    # (static friction holds folds that rest on the body, see the recovery module docstring)
    result = recover_rest_state(wrinkled, faces, *BODY, RecoveryConfig(friction_stiffness=0.0),
                                pinned=vertices[:, 1] > 0.449)
    assert result.min_signed_distance_before < 0 < result.min_signed_distance_after
    assert result.wrinkle_energy_after < 0.5 * result.wrinkle_energy_before


def test_noisy_mesh_is_cleaned_and_stays_finite():
    vertices, faces = open_tube()
    count = len(vertices)
    noisy = np.concatenate([vertices, vertices[:3] + 1e-9, [[0.3, 0.2, 0.0], [0.31, 0.2, 0.0], [0.32, 0.2, 0.0]]])
    noisy_faces = np.concatenate([faces, faces[:10],                       # duplicate faces
                                  [[0, 1, 1]],                             # repeated vertex
                                  [[count, count + 1, 2]],                 # near-coincident (needle) corners
                                  [[count + 3, count + 4, count + 5]],     # zero-area, own component
                                  [[0, 1, 200], [0, 1, 300]]])             # fins: non-manifold edge 0-1
    cleaned_vertices, cleaned_faces = clean_mesh(noisy, noisy_faces)
    from cha_core.garments.geometry import edges_with_counts

    _, counts = edges_with_counts(cleaned_faces)
    assert counts.max() <= 2 and len(cleaned_faces) <= len(faces) + 2
    tri = cleaned_vertices[cleaned_faces]
    assert np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).min() > 1e-10
    result = recover_rest_state(noisy, noisy_faces, *BODY, RecoveryConfig(max_iterations=15),
                                pinned=noisy[:, 1] > 0.449)
    assert np.isfinite(result.vertices).all() and np.isfinite(result.wrinkle_energy_after)
    assert result.source_vertex.max() < len(noisy)
    assert result.min_signed_distance_after > 0


def test_recovered_garment_keeps_its_material_and_skin_and_is_remeshed():
    vertices, faces = open_tube()
    bones = np.stack([np.zeros(len(vertices), np.int64), np.arange(len(vertices))], 1)
    weights = np.tile(np.float32([0.25, 0.75]), (len(vertices), 1))
    garment = GarmentData("tube", "skirt", MeshData(vertices.astype(np.float32), faces, skin_bones=bones,
                                                   skin_weights=weights), material_preset="denim",
                          **{key: getattr(MATERIAL_PRESETS["denim"], key) for key in
                             ("density", "lame_mu", "lame_lambda", "bending_stiffness")})
    wrinkled = replace(garment, mesh=replace(garment.mesh, vertices=bunch_wrinkles(vertices, faces).astype(np.float32)))
    recovered, result = recover_garment(wrinkled, *BODY, remesh=EdgeCollapseConfig(target_vertex_count=300),
                                        pinned=vertices[:, 1] > 0.449)
    recovered.mesh.validate()
    assert len(recovered.mesh.vertices) == 300 and recovered.material_preset == "denim"
    assert recovered.bending_stiffness == MATERIAL_PRESETS["denim"].bending_stiffness
    # the wrinkle energy is measured with the garment's own (denim) bending stiffness
    cotton = recover_rest_state(wrinkled.mesh.vertices, faces, *BODY, RecoveryConfig(max_iterations=0))
    assert result.wrinkle_energy_before == pytest.approx(cotton.wrinkle_energy_before * 5e-4 / 3.96e-5)
    # each output vertex's skin row is its source vertex's (bone index = vertex index here)
    source = recovered.mesh.skin_bones[:, 1]
    assert np.abs(recovered.mesh.vertices - vertices[source]).max() < 0.1
    assert np.allclose(recovered.mesh.skin_weights, [0.25, 0.75])


def test_bad_inputs_are_rejected():
    vertices, faces = open_tube(around=8, rows=4)
    bad = vertices.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="garment vertices contains NaN"):
        recover_rest_state(bad, faces, *BODY)
    body_vertices = BODY[0].copy()
    body_vertices[0, 1] = np.inf
    with pytest.raises(ValueError, match="body vertices contains NaN or inf"):
        recover_rest_state(vertices, faces, body_vertices, BODY[1])
    with pytest.raises(ValueError, match="pinned"):
        recover_rest_state(vertices, faces, *BODY, pinned=np.zeros(3, bool))
    with pytest.raises(ValueError, match="index"):
        recover_rest_state(vertices, faces + len(vertices), *BODY)
    with pytest.raises(ValueError, match="max_step"):
        recover_rest_state(vertices, faces, *BODY, RecoveryConfig(max_step=0.0))
    with pytest.raises(ValueError, match="unknown material"):
        RecoveryConfig(material="steel").validate()


@pytest.mark.slow
def test_wrinkled_data_engine_tshirt_loses_its_wrinkle_energy():
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.recovery.edge_collapse import EdgeCollapseConfig, collapse_edges
    from cha_core.garments import make_garment
    from cha_core.garments.geometry import SurfaceQuery

    avatar = make_body_avatar(None, "recovery-test")
    body = avatar.body.vertices.astype(np.float64), avatar.body.faces
    shirt = make_garment("tshirt", avatar).mesh
    coarse = collapse_edges(shirt.vertices, shirt.faces, EdgeCollapseConfig(target_vertex_count=700))
    wrinkled = bunch_wrinkles(coarse.vertices, coarse.faces)
    config = RecoveryConfig(clean=False)
    rest = recover_rest_state(coarse.vertices, coarse.faces, *body, config)
    recovered = recover_rest_state(wrinkled, coarse.faces, *body, config)
    excess_before = recovered.wrinkle_energy_before - rest.wrinkle_energy_after
    assert excess_before > 0
    assert recovered.wrinkle_energy_after - rest.wrinkle_energy_after < 0.25 * excess_before
    assert recovered.min_signed_distance_after > 0
    # Static friction keeps the shirt where it rests: 5.4 mm (mean) from the template surface,
    # against 15.1 mm on a frictionless body, where gravity slides it down (45 mm from the template).
    template = SurfaceQuery(coarse.vertices.astype(np.float64), coarse.faces)
    assert np.abs(template.nearest(recovered.vertices)[0]).mean() < 0.008
    assert np.linalg.norm(rest.vertices - coarse.vertices, axis=1).mean() < 0.02
