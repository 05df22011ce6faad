"""Per-frame global optimisation (Eq. 17–20): each term does what it should on hand-made cases."""
from __future__ import annotations

import numpy as np
import pytest

from cha_core.config import config_from_dict
from cha_core.dynamics.features import BodyFrame
from cha_core.dynamics.global_opt import SWITCHES, GlobalOptConfig, GlobalOptimizer
from cha_core.dynamics.global_terms import uniform_laplacian
from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.scenes import grid_cloth, sphere_body

OFF = dict(spatial=False, temporal=False, separation=False, collision=False)


def sheet(cells: int = 16, size: float = 0.3, height: float = 0.0):
    vertices, faces = grid_cloth(cells, size, height)
    return vertices.astype(np.float32), faces


def roughness(x: np.ndarray, faces: np.ndarray) -> float:
    """RMS of the Laplacian (discrete mean-curvature vector) of the height above y = const, m."""
    curvature = uniform_laplacian(len(x), faces) @ x[:, 1].astype(np.float32)
    return float(np.sqrt((curvature ** 2).mean()))


def test_spatial_term_smooths_a_noisy_sheet_towards_its_reference():
    flat, faces = sheet()
    rng = np.random.default_rng(0)
    noisy = flat.copy()
    noisy[:, 1] += rng.normal(0.0, 3e-3, len(flat)).astype(np.float32)
    optimizer = GlobalOptimizer(GlobalOptConfig(**{**OFF, "spatial": True}, iterations=3), {"sheet": (flat, faces)})
    result = optimizer.refine({"sheet": noisy}, reference={"sheet": flat})
    smooth = result.positions["sheet"]
    assert roughness(smooth, faces) < 0.5 * roughness(noisy, faces)
    assert np.abs(smooth[:, 1]).mean() < 0.6 * np.abs(noisy[:, 1]).mean()
    assert result.energy_after["spatial"] < 0.3 * result.energy_before["spatial"]
    assert smooth.dtype == np.float32 and np.all(np.isfinite(smooth))
    # A smooth displacement (a gentle bulge) passes nearly unchanged: the term is a low-pass filter.
    bulge = flat.copy()
    bulge[:, 1] += 0.02 * np.exp(-((flat[:, 0] ** 2 + flat[:, 2] ** 2) / 0.01))
    kept = optimizer.refine({"sheet": bulge}, reference={"sheet": flat}).positions["sheet"]
    assert np.abs(kept - bulge).max() < 0.15 * 0.02


def test_spatial_term_without_a_reference_keeps_the_prediction():
    flat, faces = sheet(8)
    noisy = flat + np.random.default_rng(1).normal(0, 2e-3, flat.shape).astype(np.float32)
    optimizer = GlobalOptimizer(GlobalOptConfig(**{**OFF, "spatial": True}), {"sheet": (flat, faces)})
    assert np.allclose(optimizer.refine({"sheet": noisy}).positions["sheet"], noisy, atol=1e-6)


def jittery_run(config: GlobalOptConfig, frames: int = 30):
    """A sheet translating smoothly with per-frame jitter; refined frame by frame with its own history."""
    flat, faces = sheet(6)
    optimizer = GlobalOptimizer(config, {"sheet": (flat, faces)})
    rng = np.random.default_rng(2)
    inputs, outputs = [], []
    for frame in range(frames):
        smooth = flat + np.array([0.01 * frame, 0.002 * np.sin(frame / 4), 0.0], np.float32)
        predicted = smooth + rng.normal(0.0, 2e-3, flat.shape).astype(np.float32)
        history = {"sheet": outputs[::-1][:3]}
        outputs.append(optimizer.refine({"sheet": predicted}, history).positions["sheet"])
        inputs.append(predicted)
    return np.array(inputs), np.array(outputs)


def second_difference(trajectory: np.ndarray) -> float:
    return float(np.linalg.norm(trajectory[2:] - 2 * trajectory[1:-1] + trajectory[:-2], axis=-1).mean())


def test_temporal_term_smooths_a_jittery_trajectory():
    inputs, outputs = jittery_run(GlobalOptConfig(**{**OFF, "temporal": True}))
    assert second_difference(outputs) < 0.6 * second_difference(inputs)
    # It still follows the motion: the sheet travels 0.29 m, the lag stays a few mm.
    assert np.abs(outputs[-1].mean(0) - inputs[-1].mean(0)).max() < 0.01
    unchanged_inputs, unchanged = jittery_run(GlobalOptConfig(**OFF))
    assert np.allclose(unchanged, unchanged_inputs, atol=1e-7)


def layered_sheets():
    """Inner sheet at y = 0, outer sheet 1 cm above it in the canonical pose."""
    inner, faces = sheet(10, 0.2, 0.0)
    outer, _ = sheet(10, 0.2, 0.01)
    return inner, outer, faces


def test_separation_pushes_the_outer_layer_out_of_the_inner_one():
    inner, outer, faces = layered_sheets()
    meshes = {"inner": (inner, faces), "outer": (outer, faces)}
    config = GlobalOptConfig(**{**OFF, "separation": True})
    optimizer = GlobalOptimizer(config, meshes, layers=[("outer", "inner")])
    assert optimizer.order == ["inner", "outer"]
    assert len(optimizer.separation_vertices("outer", "inner")) == len(outer)
    sunk = outer.copy()
    sunk[:, 1] = -0.004 + 0.002 * np.sin(10 * outer[:, 0])  # through the inner layer
    result = optimizer.refine({"inner": inner, "outer": sunk})
    gap = result.positions["outer"][:, 1] - result.positions["inner"][:, 1]
    assert gap.min() > 0.9 * config.separation_margin_m
    assert result.energy_after["separation"] < 1e-3 * result.energy_before["separation"]
    # Off (the Table VI ablation), or not planned this frame: the layers stay interpenetrating.
    for off in (GlobalOptimizer(config.without("separation"), meshes, [("outer", "inner")]).refine(
                    {"inner": inner, "outer": sunk}),
                optimizer.refine({"inner": inner, "outer": sunk}, separation={})):
        assert np.allclose(off.positions["outer"], sunk)
    # An inner layer held fixed (not refined this frame) still separates.
    fixed = optimizer.refine({"outer": sunk}, fixed={"inner": inner}).positions["outer"]
    assert (fixed[:, 1] - inner[:, 1]).min() > 0.9 * config.separation_margin_m


def test_a_correspondence_that_slid_away_gets_no_plane():
    """An inner layer 5 cm above the outer one (farther than separation_radius_m from the canonical
    correspondences) must not drag the outer layer after it (e.g. through the body)."""
    inner, outer, faces = layered_sheets()
    optimizer = GlobalOptimizer(GlobalOptConfig(**{**OFF, "separation": True}),
                                {"inner": (inner, faces), "outer": (outer, faces)}, [("outer", "inner")])
    lifted = inner + np.array([0.0, 0.05, 0.0], np.float32)
    result = optimizer.refine({"outer": outer}, fixed={"inner": lifted})
    assert np.allclose(result.positions["outer"], outer)
    assert "separation" not in result.energy_before


def test_only_vertices_over_the_inner_layer_get_separation():
    inner, faces = sheet(10, 0.2, 0.0)
    outer, outer_faces = sheet(10, 0.2, 0.0)
    outer[:, 0] += 0.15  # overlaps the inner sheet over a quarter of its width only
    optimizer = GlobalOptimizer(GlobalOptConfig(), {"inner": (inner, faces), "outer": (outer, outer_faces)},
                                layers=[("outer", "inner")])
    rows = optimizer.separation_vertices("outer", "inner")
    assert 0 < len(rows) < 0.5 * len(outer)
    assert np.all(outer[rows, 0] <= 0.1 + 1e-6)


def test_collision_keeps_the_cloth_out_of_the_body_while_smoothing():
    body_vertices, body_faces = sphere_body(0.15, subdivisions=4)
    body = BodyFrame(body_vertices, body_faces)
    flat, faces = sheet(16, 0.2)
    flat[:, 1] = np.sqrt(0.15 ** 2 - flat[:, 0] ** 2 - flat[:, 2] ** 2) + 0.005  # a cap 5 mm over the sphere
    rng = np.random.default_rng(3)
    predicted = flat.copy()
    predicted[:, 1] += rng.normal(0.0, 3e-3, len(flat)).astype(np.float32) - 0.005  # partly inside the sphere
    surface = SurfaceQuery(body_vertices, body_faces)
    inside_before = int((surface.signed_distance(predicted) < 0).sum())
    assert inside_before > 50
    config = GlobalOptConfig(temporal=False, separation=False)
    result = GlobalOptimizer(config, {"sheet": (flat, faces)}).refine({"sheet": predicted}, body=body,
                                                                      reference={"sheet": flat})
    distance = surface.signed_distance(result.positions["sheet"])
    assert int((distance < 0).sum()) == 0
    assert distance.min() > 0.5 * config.collision_margin_m
    assert result.energy_after["collision"] < 1e-3 * result.energy_before["collision"]
    assert roughness(result.positions["sheet"], faces) < roughness(predicted, faces)


def test_total_energy_falls_and_every_switch_removes_its_term():
    inner, outer, faces = layered_sheets()
    meshes = {"inner": (inner, faces), "outer": (outer, faces)}
    rng = np.random.default_rng(4)
    predicted = {"inner": inner + rng.normal(0, 2e-3, inner.shape).astype(np.float32),
                 "outer": inner + rng.normal(0, 2e-3, inner.shape).astype(np.float32)}
    history = {name: [x, x, x] for name, x in meshes_rest(meshes).items()}
    full = GlobalOptimizer(GlobalOptConfig(), meshes, [("outer", "inner")]).refine(
        predicted, history, reference=meshes_rest(meshes))
    assert set(full.energy_before) == {"data", "spatial", "velocity", "acceleration", "separation"}
    assert sum(full.energy_after.values()) < 0.5 * sum(full.energy_before.values())
    for term in SWITCHES:
        result = GlobalOptimizer(GlobalOptConfig().without(term), meshes, [("outer", "inner")]).refine(
            predicted, history, reference=meshes_rest(meshes))
        removed = {"temporal": {"velocity", "acceleration"}}.get(term, {term})
        assert not removed & set(result.energy_before)
        assert not np.allclose(result.positions["outer"], full.positions["outer"])
    nothing = GlobalOptimizer(GlobalOptConfig().without("all"), meshes, [("outer", "inner")]).refine(
        predicted, history, reference=meshes_rest(meshes))
    assert all(np.array_equal(nothing.positions[n], predicted[n]) for n in predicted)


def meshes_rest(meshes):
    return {name: np.asarray(rest, np.float32) for name, (rest, _) in meshes.items()}


def test_bad_inputs_are_rejected_with_clear_errors():
    flat, faces = sheet(4)
    optimizer = GlobalOptimizer(GlobalOptConfig(), {"sheet": (flat, faces)})
    broken = flat.copy()
    broken[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        optimizer.refine({"sheet": broken})
    with pytest.raises(ValueError, match=r"history\['sheet'\]\[1\]"):
        optimizer.refine({"sheet": flat}, {"sheet": [flat, broken]})
    with pytest.raises(ValueError, match="shape"):
        optimizer.refine({"sheet": flat[:-1]})
    with pytest.raises(ValueError, match="unknown garments"):
        optimizer.refine({"shirt": flat})
    with pytest.raises(ValueError, match="data_weight"):
        GlobalOptConfig(data_weight=0.0)
    with pytest.raises(ValueError, match="spatial_weight"):
        GlobalOptConfig(spatial_weight=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        GlobalOptConfig(iterations=1.5)
    with pytest.raises(ValueError, match="unknown terms"):
        GlobalOptConfig().without("gravity")
    with pytest.raises(ValueError, match="unknown GlobalOptConfig settings"):
        config_from_dict(GlobalOptConfig, {"weight": 1.0})
    with pytest.raises(ValueError, match="two different garments"):
        GlobalOptimizer(GlobalOptConfig(), {"sheet": (flat, faces)}, [("sheet", "sheet")])
    with pytest.raises(ValueError, match="cycle"):
        GlobalOptimizer(GlobalOptConfig(), {"a": (flat, faces), "b": (flat, faces)}, [("a", "b"), ("b", "a")])
    assert config_from_dict(GlobalOptConfig, {"iterations": 4, "spatial": False}) == GlobalOptConfig(iterations=4,
                                                                                                    spatial=False)


def test_degenerate_geometry_gives_finite_output():
    flat, faces = sheet(4)
    collapsed = np.zeros_like(flat)  # every face has zero area, every vertex at one point
    extra = np.vstack([flat, [[1.0, 1.0, 1.0]]]).astype(np.float32)  # an unreferenced vertex
    optimizer = GlobalOptimizer(GlobalOptConfig(), {"sheet": (extra, faces), "inner": (flat, faces)},
                                [("sheet", "inner")])
    body_vertices, body_faces = sphere_body(0.05, subdivisions=1)
    result = optimizer.refine({"sheet": np.vstack([collapsed, [[0, 0, 0]]]).astype(np.float32),
                               "inner": collapsed}, body=BodyFrame(body_vertices, body_faces))
    assert all(np.all(np.isfinite(x)) for x in result.positions.values())
