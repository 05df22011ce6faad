"""Scene effects planner: each rule on hand-made scenes (sphere body, spherical garment shells),
forced overrides, reasons, the cheap paths and the planned stepper."""

import numpy as np
import pytest
import trimesh

from cha_bench.effects import Run, Scene, layer_violation_percent
from cha_core.avatar.model import GarmentData, MeshData
from cha_core.config import config_from_dict, config_from_yaml, flat_settings
from cha_core.effects import (EFFECTS, BodyMotion, EffectsConfig, LayerGap, PlannedStepper, analyze_garments,
                              body_motion, layer_gap, plan_frame, project_out_of_body, view_fraction)
from cha_core.garments.geometry import SurfaceQuery, compact
from cha_core.physics import SolverConfig
from cha_core.physics.scenes import sphere_body
from cha_core.render import orbit_camera

RADIUS = 0.15
BODY = sphere_body(RADIUS, subdivisions=3)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def shell(name, offset, y_range=(-1.0, 1.0), layer=0, subdivisions=3):
    """A band of a sphere of radius RADIUS + offset between heights y_range (m)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=RADIUS + offset)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    centre_y = vertices[faces].mean(axis=1)[:, 1]
    vertices, faces = compact(vertices, faces[(centre_y > y_range[0]) & (centre_y < y_range[1])])
    return GarmentData(name=name, garment_type="tshirt", layer=layer,
                       mesh=MeshData(vertices=vertices.astype(np.float32), faces=faces))


MOVING = BodyMotion(max_speed=1.5, mean_speed=0.8, max_acceleration=20.0)
SLOW = BodyMotion(max_speed=0.2, mean_speed=0.1, max_acceleration=1.0)
STILL = BodyMotion(max_speed=0.01, mean_speed=0.004, max_acceleration=0.1)


def plan(garments, motion=MOVING, config=None, **kwargs):
    config = config or EffectsConfig()
    return plan_frame(analyze_garments(*BODY, garments, config), config, motion, 100, 1e-2, **kwargs)


def test_one_garment_has_no_separation():
    result = plan([shell("tshirt", 0.03)])
    garment = result.garments["tshirt"]
    assert garment.mode == "simulate" and garment.separation_from == ()
    assert any("no garment under it" in reason for reason in garment.reasons)


def test_overlapping_layers_get_separation_and_disjoint_layers_do_not():
    pants = shell("pants", 0.006, (-1.0, 0.02), layer=0)
    top = shell("tshirt", 0.03, (-0.04, 1.0), layer=1)
    analysis = analyze_garments(*BODY, [top, pants])
    assert analysis.order == ["pants", "tshirt"]
    overlap = analysis.overlap("tshirt", "pants")
    assert overlap.overlaps and 0.03 < overlap.extent_m < 0.09
    assert abs(overlap.min_gap_m - 0.024) < 0.004
    result = plan([top, pants])
    assert result.garments["tshirt"].separation_from == ("pants",)
    assert any("separation with pants on: overlaps pants over" in r for r in result.garments["tshirt"].reasons)

    high_top = shell("tshirt", 0.03, (0.06, 1.0), layer=1)
    disjoint = plan([high_top, pants])
    assert disjoint.garments["tshirt"].separation_from == ()
    assert any("no overlap with pants" in r for r in disjoint.garments["tshirt"].reasons)


def test_separation_between_canonically_apart_layers_follows_the_posed_gap():
    pants = shell("pants", 0.006, (-1.0, 0.02))
    high_top = shell("tshirt", 0.03, (0.06, 1.0), layer=1)

    def separation(closest_m, reach_m, garments=(high_top, pants)):
        garment = plan(list(garments), layer_gaps={("tshirt", "pants"): LayerGap("tshirt", "pants", closest_m, reach_m)}
                       ).garments["tshirt"]
        return garment.separation_from, next(r for r in garment.reasons if r.startswith("separation with pants"))

    kept, reason = separation(0.05, 0.005)
    assert kept == () and "posed: closest 50.0 mm >= 30 mm + 5.0 mm reach" in reason
    kept, reason = separation(float("inf"), 0.005)
    assert kept == () and "no vertex nearer to it than to the body" in reason
    kept, reason = separation(0.032, 0.004)                      # beyond 30 mm, but within the frame's reach
    assert kept == ("pants",) and "close when posed (posed: closest 32.0 mm < 30 mm + 4.0 mm" in reason
    kept, reason = separation(0.5, 0.0, (shell("tshirt", 0.03, (-0.04, 1.0), layer=1), pants))
    assert kept == ("pants",) and "in the canonical pose" in reason   # a canonical overlap always keeps it


def test_layer_gap_is_the_distance_of_the_vertices_the_joint_solver_would_keep():
    pants = shell("pants", 0.006, (-1.0, 0.02))
    body = SurfaceQuery(*BODY)
    points = {g.name: g.mesh.vertices.astype(np.float64) for g in (pants,)}
    over = layer_gap("tshirt", shell("tshirt", 0.03, (-0.04, 1.0)).mesh.vertices, "pants", points["pants"],
                     pants.mesh.faces, body, 0.01)
    assert abs(over.closest_m - 0.024) < 0.004 and over.reach_m == 0.01
    apart = layer_gap("tshirt", shell("tshirt", 0.03, (0.06, 1.0)).mesh.vertices, "pants", points["pants"],
                      pants.mesh.faces, body, 0.0)
    assert apart.closest_m == float("inf")                        # its vertices are all nearer to the body
    with pytest.raises(ValueError, match="reach_m"):
        layer_gap("tshirt", points["pants"], "pants", points["pants"], pants.mesh.faces, body, -1.0)


def test_dropping_separation_between_apart_layers_costs_nothing():
    # the top hangs 4 cm above the pants: apart, so forcing separation on must give the same frames bit for bit
    pants = shell("pants", 0.012, (-1.0, 0.0), subdivisions=2)
    top = shell("tshirt", 0.03, (0.04, 1.0), layer=1, subdivisions=2)
    config = EffectsConfig(tight_fit_m=0.0).with_force(inertia=True)
    planned = run_stepper([top, pants], config, 2, body_shift=(0.01, 0.0, 0.0))
    forced = run_stepper([top, pants], config.with_force(separation=True), 2, body_shift=(0.01, 0.0, 0.0))
    for (dropped, _), (kept, _) in zip(planned, forced):
        assert dropped.plan.garments["tshirt"].separation_from == ()
        assert any("posed: " in r for r in dropped.plan.garments["tshirt"].reasons)
        assert kept.plan.garments["tshirt"].separation_from == ("pants",)
        for name in ("pants", "tshirt"):
            assert np.array_equal(dropped.positions[name], kept.positions[name])

def test_tight_garment_is_carried_only_while_the_simulation_agrees_with_the_cheap_path():
    garments = [shell("leggings", 0.006), shell("coat", 0.04, layer=1)]
    unmeasured = plan(garments)
    assert unmeasured.garments["leggings"].mode == "simulate"
    assert "no recent measurement of the cheap path's error" in unmeasured.garments["leggings"].reasons[1]
    agrees = plan(garments, drape_deviation={"leggings": 2e-4, "coat": 0.0})
    assert agrees.garments["leggings"].mode == "skin_and_project"
    assert agrees.garments["leggings"].terms == {"inertia": False, "strain": False, "bending": False,
                                                 "gravity": False, "collision": True}
    assert ("tight (max ease 6.0 mm < 20 mm), the last simulated step left the cheap path by 0.20 mm (< 0.5 mm)"
            in agrees.garments["leggings"].reasons[-1])
    assert agrees.garments["coat"].mode == "simulate" and all(agrees.garments["coat"].terms.values())
    assert "loose: max ease 40.0 mm >= 20 mm" in agrees.garments["coat"].reasons[1]
    assert plan(garments, drape_deviation={"leggings": float("nan")}).garments["leggings"].mode == "simulate"
    sliding = plan(garments, drape_deviation={"leggings": 3e-3})
    assert sliding.garments["leggings"].mode == "simulate"
    assert "left the cheap path by 3.00 mm (>= 0.5 mm)" in sliding.garments["leggings"].reasons[1]


def test_still_body_gets_a_static_update_only_when_the_garment_is_still_too():
    garments = [shell("tshirt", 0.03)]
    still = plan(garments, STILL, garment_speeds={"tshirt": 0.001})
    assert still.garments["tshirt"].mode == "static_update"
    assert not still.garments["tshirt"].terms["inertia"]
    assert "body still (max speed 0.010 m/s < 0.05)" in still.garments["tshirt"].reasons[-1]
    settling = plan(garments, STILL, garment_speeds={"tshirt": 0.3})
    assert settling.garments["tshirt"].mode == "simulate"
    assert plan(garments, MOVING, garment_speeds={"tshirt": 0.0}).garments["tshirt"].mode == "simulate"
    assert plan(garments, None).garments["tshirt"].mode == "simulate"


def test_garment_outside_the_view_is_skipped_and_nothing_is_skipped_without_a_camera():
    garments = [shell("tshirt", 0.03), shell("hat", 0.03, (0.1, 1.0), layer=2)]
    camera = orbit_camera(np.zeros(3), yaw=0.0, distance=1.0, width=64, height=64)
    away = {"tshirt": garments[0].mesh.vertices, "hat": garments[1].mesh.vertices + np.array([5.0, 0.0, 0.0])}
    assert view_fraction(camera, away["tshirt"], 0.0) == 1.0 and view_fraction(camera, away["hat"], 32.0) == 0.0
    result = plan(garments, garment_points=away, camera=camera)
    assert result.garments["hat"].mode == "skip" and result.garments["tshirt"].mode == "simulate"
    assert "outside the view (+32 px margin)" in result.garments["hat"].reasons[0]
    assert all(p.mode == "simulate" for p in plan(garments).garments.values())
    behind = orbit_camera(np.zeros(3), yaw=0.0, distance=1.0, width=64, height=64)
    assert view_fraction(behind, away["tshirt"] + np.array([0.0, 0.0, 3.0]), 32.0) == 0.0


def test_forced_overrides_win_and_say_so():
    pants = shell("pants", 0.006, (-1.0, 0.02))
    top = shell("tshirt", 0.03, (-0.04, 1.0), layer=1)
    config = EffectsConfig().with_force(cloth_dynamics=True, separation=False)
    result = plan([top, pants], SLOW, config, drape_deviation={"pants": 0.0})
    assert result.garments["pants"].mode == "simulate"
    assert any("cloth_dynamics forced on in config (planner: tight" in r for r in result.garments["pants"].reasons)
    assert result.garments["tshirt"].separation_from == ()
    assert result.garments["tshirt"].max_iterations == 100
    static = plan([top], MOVING, EffectsConfig().with_force(inertia=False))
    assert static.garments["tshirt"].mode == "static_update"
    skipped = plan([top], MOVING, EffectsConfig().with_force(offscreen_simulation=False))
    assert skipped.garments["tshirt"].mode == "skip"
    disjoint = plan([shell("tshirt", 0.03, (0.06, 1.0), layer=1), shell("pants", 0.03, (-1.0, 0.0))],
                    MOVING, EffectsConfig().with_force(separation=True))
    assert disjoint.garments["tshirt"].separation_from == ("pants",)


def test_effects_strings_carry_every_decision():
    strings = plan([shell("tshirt", 0.03, (0.06, 1.0), layer=1), shell("pants", 0.006, (-1.0, 0.02))],
                   SLOW, drape_deviation={"pants": 1e-4}).effects_strings()
    assert strings[0].startswith("body max speed 0.200 m/s")
    assert any(s.startswith("pants: skin_and_project [collision] | ") for s in strings)
    tshirt = next(s for s in strings if s.startswith("tshirt:"))
    assert "simulate" in tshirt and "(100 it, tol 0.01 m/s²)" in tshirt and "no overlap with pants" in tshirt


def test_settings_load_from_yaml_and_flat_keys_and_bad_settings_are_rejected(tmp_path):
    config = EffectsConfig()
    assert config.tight_fit_m == 0.02 and set(config.force) == set(EFFECTS)
    assert all(value is None for value in config.force.values())
    overrides = tmp_path / "effects.yaml"
    overrides.write_text("effects:\n  tight_fit_m: 0.01\n  force:\n    separation: false\n")
    loaded = config_from_yaml(EffectsConfig, overrides, "effects")
    assert loaded.tight_fit_m == 0.01 and loaded.forced("separation") is False and loaded.forced("inertia") is None
    flat = config_from_dict(EffectsConfig, {"still_speed_mps": 0.02, "force.inertia": "keep",
                                            "force.separation": "auto", "force.cloth_dynamics": "drop"})
    assert flat.still_speed_mps == 0.02 and flat.forced("inertia") is True and flat.forced("separation") is None
    assert flat.forced("cloth_dynamics") is False
    settings = {item.name: item.default for item in flat_settings(EffectsConfig)}
    assert settings["force.inertia"] == "auto" and settings["revalidate_frames"] == 4
    with pytest.raises(ValueError, match="unknown EffectsConfig settings"):
        config_from_dict(EffectsConfig, {"tight_fit": 0.01})
    with pytest.raises(ValueError, match="must be one of"):
        config_from_dict(EffectsConfig, {"force.inertia": "maybe"})
    with pytest.raises(ValueError, match="unknown effects in force"):
        config_from_dict(EffectsConfig, {"force": {"wind": True}})
    with pytest.raises(ValueError, match="still_speed_mps"):
        EffectsConfig(still_speed_mps=-1.0)
    with pytest.raises(ValueError, match="must be an integer"):
        config_from_dict(EffectsConfig, {"revalidate_frames": 2.5})
    assert config_from_dict(EffectsConfig, {"revalidate_frames": 2.0}).revalidate_frames == 2


def test_body_motion_speeds_and_acceleration():
    rest = BODY[0]
    assert body_motion([rest], 0.1) is None
    motion = body_motion([rest, rest + [0.0, 0.01, 0.0], rest + [0.0, 0.03, 0.0]], 0.1)
    assert motion.max_speed == pytest.approx(0.2) and motion.mean_speed == pytest.approx(0.2)
    assert motion.max_acceleration == pytest.approx(1.0)


def test_projection_pushes_points_out_of_the_body():
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * rng.uniform(0.05, 0.16, size=(200, 1))
    projected, moved = project_out_of_body(points, *BODY, margin=2e-3)
    distance = SurfaceQuery(*BODY).signed_distance(projected)
    assert np.isfinite(projected).all() and distance.min() > 0.9 * 2e-3
    outside = SurfaceQuery(*BODY).signed_distance(points) >= 2e-3
    assert moved == int((~outside).sum()) and np.array_equal(projected[outside], points[outside])


def run_stepper(garments, config, frames, body_shift=(0.0, 0.0, 0.0), skinned_offset=0.0,
                solver=SolverConfig(tolerance=0.1)):
    """Garments ride a sphere body that translates by body_shift (m) per frame; skinning is
    the rigid translation pulled inwards by skinned_offset (m) (skinning that cuts into the body)."""
    analysis = analyze_garments(*BODY, garments, config)
    stepper = PlannedStepper(garments, BODY[1], analysis, config, solver, 1 / 30)
    rest = {g.name: g.mesh.vertices.astype(np.float64) for g in garments}
    stepper.reset(BODY[0], rest)
    results = []
    for frame in range(1, frames + 1):
        shift = frame * np.asarray(body_shift)
        skinned = {name: x * (1.0 - skinned_offset / RADIUS) + shift for name, x in rest.items()}
        results.append((stepper.step(BODY[0] + shift, skinned), shift))
    return results


def test_cheap_paths_keep_garments_out_of_the_body_and_finite():
    garments = [shell("leggings", 0.006, subdivisions=2)]
    for result, shift in run_stepper(garments, EffectsConfig().with_force(cloth_dynamics=False), 2,
                                     body_shift=(0.05, 0.0, 0.0), skinned_offset=0.01):
        assert result.plan.garments["leggings"].mode == "skin_and_project"
        x = result.positions["leggings"]
        assert np.isfinite(x).all()
        assert SurfaceQuery(BODY[0] + shift, BODY[1]).signed_distance(x).min() > 0.9 * 2e-3
    config = EffectsConfig().with_force(inertia=False)
    results = run_stepper([shell("tshirt", 0.03, subdivisions=2)], config, 2, body_shift=(0.001, 0.0, 0.0),
                          skinned_offset=0.035)
    for result, shift in results:
        assert result.plan.garments["tshirt"].mode == "static_update"
        x = result.positions["tshirt"]
        assert np.isfinite(x).all()
        assert SurfaceQuery(BODY[0] + shift, BODY[1]).signed_distance(x).min() > 0.9 * 2e-3


def test_stepper_simulates_with_separation_against_the_inner_layer():
    # no gravity and a still body: the only force on the top is the contact with the layer 1 mm under it
    pants = shell("pants", 0.012, (-1.0, 0.02), subdivisions=2)
    top = shell("tshirt", 0.013, (-0.06, 1.0), layer=1, subdivisions=2)
    config = EffectsConfig(tight_fit_m=0.0).with_force(inertia=True)
    solver = SolverConfig(tolerance=1e-3, gravity=(0.0, 0.0, 0.0))
    overlap = top.mesh.vertices[:, 1] < 0.0
    gaps = {}
    for separation in (True, False):
        (result, _), = run_stepper([top, pants], config.with_force(separation=separation), 1, solver=solver)
        assert result.plan.garments["tshirt"].separation_from == (("pants",) if separation else ())
        assert set(result.stats) == {"pants", "tshirt"}
        assert all(np.isfinite(x).all() for x in result.positions.values())
        inner = SurfaceQuery(result.positions["pants"], pants.mesh.faces)
        gaps[separation] = np.abs(inner.signed_distance(result.positions["tshirt"][overlap])).min()
    assert gaps[False] < 1.05e-3 < 1.2e-3 < gaps[True]


def test_cheap_paths_carry_the_current_drape_by_the_skinning_delta():
    leggings = shell("leggings", 0.006, subdivisions=2)
    analysis = analyze_garments(*BODY, [leggings])
    config = EffectsConfig().with_force(cloth_dynamics=False)
    stepper = PlannedStepper([leggings], BODY[1], analysis, config, SolverConfig(), 1 / 30)
    rest = leggings.mesh.vertices.astype(np.float64)
    draped = rest * (RADIUS + 0.011) / (RADIUS + 0.006)
    stepper.reset(BODY[0], {"leggings": draped}, {"leggings": rest})
    shift = np.array([0.0, 0.0, 0.02])
    result = stepper.step(BODY[0] + shift, {"leggings": rest + shift})
    assert result.plan.garments["leggings"].mode == "skin_and_project"
    assert np.allclose(result.positions["leggings"], draped + shift, atol=1e-9)
    assert np.allclose(stepper.states["leggings"].velocity(1 / 30).numpy(), shift * 30, atol=1e-6)


def translate_rigidly(garment, config, frames, step, solver):
    """A garment (rest = its shell) riding the sphere body that moves by `step` (m) per frame,
    started with the body's velocity; returns the FrameResults."""
    analysis = analyze_garments(*BODY, [garment], config)
    stepper = PlannedStepper([garment], BODY[1], analysis, config, solver, 1 / 30)
    rest = garment.mesh.vertices.astype(np.float64)
    step = np.asarray(step)
    stepper.reset(BODY[0], {garment.name: rest}, previous={garment.name: rest - step}, previous_body=BODY[0] - step)
    return [stepper.step(BODY[0] + frame * step, {garment.name: rest + frame * step})
            for frame in range(1, frames + 1)]


def test_stepper_measures_the_cheap_path_error_and_revalidates_it():
    weightless = SolverConfig(tolerance=1e-3, gravity=(0.0, 0.0, 0.0))
    results = translate_rigidly(shell("leggings", 0.006, subdivisions=2), EffectsConfig(), 7,
                                (0.03, 0.0, 0.0), weightless)
    modes = [result.plan.garments["leggings"].mode for result in results]
    assert modes == ["simulate"] + ["skin_and_project"] * 4 + ["simulate", "skin_and_project"]
    assert "left the cheap path by 0.00 mm" in results[1].plan.garments["leggings"].reasons[-1]
    for frame, result in enumerate(results, start=1):
        rest = shell("leggings", 0.006, subdivisions=2).mesh.vertices
        assert np.abs(result.positions["leggings"] - (rest + frame * np.array([0.03, 0.0, 0.0]))).max() < 1e-4
    # an open band slides down the frictionless body under gravity: the cheap path would be wrong
    band = shell("band", 0.006, (-0.05, 0.05), subdivisions=2)
    sliding = translate_rigidly(band, EffectsConfig(), 3, (0.03, 0.0, 0.0), SolverConfig(tolerance=1e-2))
    assert all(result.plan.garments["band"].mode == "simulate" for result in sliding)
    assert "(>= 0.5 mm)" in sliding[-1].plan.garments["band"].reasons[1]


def test_without_separation_a_heavy_outer_layer_sinks_through_the_inner_one():
    # the bench's tshirt_over_undershirt in small: a cap 4.5 mm over a snug cap, both dropped onto the sphere
    # under gravity; the outer one is 5x heavier per area (denim over a light undershirt), so on the body's
    # collision hinge alone it sinks deeper than the inner one (equal weights would end where the inner one is)
    undershirt = shell("undershirt", 0.012, (0.0, 1.0), subdivisions=2)
    heavy = shell("tshirt", 0.0165, (0.0, 1.0), layer=1, subdivisions=2)
    heavy = GarmentData(**{**heavy.__dict__, "density": 5 * undershirt.density})
    config = EffectsConfig(tight_fit_m=0.0).with_force(inertia=True)
    analysis = analyze_garments(*BODY, [heavy, undershirt], config)
    scene = Scene("cap_over_cap", [heavy, undershirt], [BODY[0]], [], BODY[1], "still")
    crossing = {}
    for label, run_config in (("planned", config), ("off", config.with_force(separation=False))):
        frames = [result for result, _ in run_stepper([heavy, undershirt], run_config, 3)]
        kept = [result.kept_vertices.get(("tshirt", "undershirt"), 0) for result in frames]
        if label == "planned":
            assert all(result.plan.garments["tshirt"].separation_from == ("undershirt",) for result in frames)
            assert min(kept) > 0.9 * len(heavy.mesh.vertices)
        else:
            assert kept == [0, 0, 0]
        assert all(np.isfinite(x).all() for result in frames for x in result.positions.values())
        crossing[label] = layer_violation_percent(Run(frames, 0.0), scene, analysis)
    assert crossing["planned"] == 0.0 and crossing["off"] > 20.0
