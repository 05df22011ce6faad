"""C = L × K edge collapse: manifold and watertight on a closed mesh, boundary loops kept on an
open one, target counts reached, flat regions thinned before curved ones, degenerate input."""
import numpy as np
import pytest
import trimesh

from cha_core.recovery.edge_collapse import EdgeCollapseConfig, collapse_edges, vertex_mean_curvature
from cha_core.garments.geometry import boundary_loops, edges_with_counts
from cha_core.physics.scenes import grid_cloth


def assert_manifold(vertices, faces):
    _, counts = edges_with_counts(faces)
    assert counts.max() <= 2
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)
    assert (np.roll(faces, 1, axis=1) != faces).all()  # no face repeats a vertex
    assert np.isfinite(vertices).all()


def test_closed_mesh_stays_watertight_and_manifold_at_the_target():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.2)
    result = collapse_edges(sphere.vertices, sphere.faces, EdgeCollapseConfig(target_vertex_count=600))
    assert len(result.vertices) == 600 and result.collapses == len(sphere.vertices) - 600
    assert_manifold(result.vertices, result.faces)
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2
    assert mesh.volume > 0.9 * sphere.volume
    radius = np.linalg.norm(result.vertices, axis=1)
    assert radius.max() <= 0.2 + 1e-9 and radius.min() > 0.199  # projected back onto the input surface


def test_open_mesh_keeps_its_boundary_loop_on_the_input_boundary():
    vertices, faces = grid_cloth(24, 0.5)
    vertices[:, 1] = 0.05 * np.sin(8 * vertices[:, 0]) * np.cos(6 * vertices[:, 2])
    result = collapse_edges(vertices, faces, EdgeCollapseConfig(target_vertex_count=150))
    assert len(result.vertices) == 150
    assert_manifold(result.vertices, result.faces)
    loops = boundary_loops(result.faces)
    assert len(loops) == len(boundary_loops(faces)) == 1
    boundary = result.vertices[loops[0]]
    # every boundary vertex still lies on the square's outline (x or z = ±0.25)
    outline = np.minimum(np.abs(np.abs(boundary[:, 0]) - 0.25), np.abs(np.abs(boundary[:, 2]) - 0.25))
    assert outline.max() < 1e-9
    assert trimesh.Trimesh(result.vertices, result.faces, process=False).is_winding_consistent
    assert np.allclose(result.vertices[:, 0], vertices[result.source_vertex, 0], atol=0.1)


def test_flat_regions_collapse_before_curved_ones():
    vertices, faces = grid_cloth(30, 0.6)
    curved = vertices[:, 0] > 0
    angle = vertices[curved, 0] / 0.08  # the x > 0 half rolls onto a cylinder of radius 8 cm
    vertices[curved, 0] = 0.08 * np.sin(angle)
    vertices[curved, 1] = 0.08 * (1 - np.cos(angle))
    integrated, area = vertex_mean_curvature(vertices, faces)
    interior = (np.abs(vertices[:, 2]) < 0.25) & (np.abs(grid_cloth(30, 0.6)[0][:, 0]) < 0.28)
    assert np.allclose((integrated / area)[curved & interior], 1 / (2 * 0.08), rtol=0.01)  # |H| = 1/(2R)
    assert np.allclose((integrated / area)[~curved & interior & (vertices[:, 0] < -0.02)], 0.0)
    result = collapse_edges(vertices, faces, EdgeCollapseConfig(target_vertex_count=len(vertices) // 2,
                                                                curvature_floor=1.0, project_to_surface=False))
    kept_curved = curved[result.source_vertex].sum() / curved.sum()
    kept_flat = (~curved)[result.source_vertex].sum() / (~curved).sum()
    assert kept_flat < 0.5 * kept_curved


def test_density_target_and_degenerate_input():
    vertices, faces = grid_cloth(20, 0.4)
    result = collapse_edges(vertices, faces, EdgeCollapseConfig(target_edge_length=0.04))
    expected = int(np.ceil(2 * 0.16 / (np.sqrt(3) * 0.04 ** 2)))
    assert len(result.vertices) == expected
    # duplicated vertices (zero-length edges), a face repeating a vertex and a zero-area sliver
    # (three collinear vertices of its own)
    count = len(vertices)
    sliver = np.array([[1.0, 0.0, 0.0], [1.1, 0.0, 0.0], [1.2, 0.0, 0.0]])
    noisy = np.concatenate([vertices, vertices[:5], sliver])
    faces_bad = faces.copy()
    first_of = {int(v): i for i, v in enumerate(faces_bad[:, 0])}
    for offset, vertex in enumerate(range(5)):
        if vertex in first_of:
            faces_bad[first_of[vertex], 0] = count + offset
    faces_bad = np.concatenate([faces_bad, [[0, 0, 1], [count + 5, count + 6, count + 7]]])
    result = collapse_edges(noisy, faces_bad, EdgeCollapseConfig(target_vertex_count=200))
    assert len(result.vertices) == 200 and np.isfinite(result.vertices).all()
    assert_manifold(result.vertices, result.faces)


def test_bad_inputs_are_rejected():
    vertices, faces = grid_cloth(4, 0.2)
    with pytest.raises(ValueError, match="exactly one"):
        collapse_edges(vertices, faces, EdgeCollapseConfig())
    with pytest.raises(ValueError, match="NaN"):
        bad = vertices.copy()
        bad[3, 1] = np.nan
        collapse_edges(bad, faces, EdgeCollapseConfig(target_vertex_count=10))
    with pytest.raises(ValueError, match="index"):
        collapse_edges(vertices, faces + 100, EdgeCollapseConfig(target_vertex_count=10))
    with pytest.raises(ValueError, match="max_normal_change_deg"):
        collapse_edges(vertices, faces, EdgeCollapseConfig(target_vertex_count=10, max_normal_change_deg=0))
