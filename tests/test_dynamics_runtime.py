"""GarmentAnimator (the dynamics node's algorithm, no ROS): solvers, the planner's modes, catch-up
after dropped frames, restarts, a new avatar resetting the state, bad inputs."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cha_core.avatar import load_avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_core.drive.poser import AvatarPoser
from cha_core.config import config_from_dict, flat_settings
from cha_core.dynamics import ClothDynamics, ClothDynamicsNet, FeatureConfig, LevelConfig, ModelConfig
from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator, load_dynamics, rotation_to_y_up
from cha_core.dynamics.tiers import DeadlineConfig
from cha_core.effects import EffectsConfig
from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.collision import DEFAULT_COLLISION_MARGIN_M
from helpers import REPO

FRAME = 1.0 / 30.0


@pytest.fixture(scope="module")
def avatar():
    return load_avatar(REPO / "bags" / "demo_avatar.npz")


@pytest.fixture(scope="module")
def skinned(avatar):
    poser = AvatarPoser(avatar)
    return [poser.pose(walk(index)) for index in range(12)]


def tiny_dynamics() -> ClothDynamics:
    """An untrained small network: zero output, i.e. inertial garments (the plumbing, not the physics)."""
    torch.manual_seed(0)
    return ClothDynamics.from_model(ClothDynamicsNet(ModelConfig(LevelConfig(16, 1), LevelConfig(8, 1))),
                                    FeatureConfig())


def walk(index: float) -> SmplxParams:
    """A body turning and walking forward (y up), 1 cm and 0.03 rad per frame."""
    params = SmplxParams(transl=np.array([0.0, 0.0, 0.01 * index], np.float32))
    params.global_orient[:] = (0.0, 0.03 * index, 0.0)
    params.body_pose[0] = (0.4 * np.sin(index / 5), 0.0, 0.0)   # left hip
    params.body_pose[17] = (0.0, 0.8, 0.0)                      # left elbow
    return params


def animator(avatar, solver: str = "network+global", **settings) -> GarmentAnimator:
    needs_network = solver.startswith("network")
    settings.setdefault("up", (0.0, 1.0, 0.0))  # walk() moves the body in a y-up frame
    settings.setdefault("deadline", DeadlineConfig(enabled=False))  # the best tier on every frame
    result = GarmentAnimator(AnimatorConfig(solver=solver, **settings), tiny_dynamics() if needs_network else None)
    assert result.set_avatar(avatar)
    return result


def run(animator_, frames, stamps=None):
    stamps = [index * FRAME for index in frames] if stamps is None else stamps
    return [animator_.animate(walk(index), stamp) for index, stamp in zip(frames, stamps)]


def inside_fraction(body: np.ndarray, faces: np.ndarray, garment: np.ndarray) -> float:
    return float((SurfaceQuery(body, faces).signed_distance(garment) < 0).mean())


def test_skinning_solver_is_the_skinned_avatar(avatar, skinned):
    frames = run(animator(avatar, "skinning"), range(3))
    for index, frame in enumerate(frames):
        body, garments = skinned[index]
        assert np.allclose(frame.body, body) and all(np.allclose(g, s) for g, s in zip(frame.garments, garments))
        assert list(frame.stage_ms) == ["posing", "dynamics"]
    assert frames[-1].effects == ["solver: skinning", "garments follow the body's skinning"]


@pytest.mark.slow
def test_network_solvers_simulate_what_the_planner_decides(avatar, skinned):
    network = run(animator(avatar, "network"), range(6))
    refined = run(animator(avatar, "network+global"), range(6))
    assert network[0].restarted and network[0].effects[1].startswith("start:")
    body, garments = skinned[5]
    for frames in (network, refined):
        last = frames[-1]
        assert all(np.all(np.isfinite(g)) and g.dtype == np.float32 for g in last.garments)
        # The untrained network carries the garments by inertia: they lag behind the skinned pose.
        assert all(np.linalg.norm(g - s, axis=1).mean() > 0.01 for g, s in zip(last.garments, garments))
        assert not any(f.restarted for f in frames[1:])
        assert any(line.startswith("tshirt: simulate") and "separation from pants" in line for line in last.effects)
        assert any(line.startswith("pants: simulate") for line in last.effects)
        assert [f.plan_changed for f in frames[1:4]] == [True, False, False]
    assert list(network[-1].stage_ms) == ["posing", "dynamics", "network"]
    assert list(refined[-1].stage_ms) == ["posing", "dynamics", "network", "global_opt"]
    assert min(refined[-1].stage_ms.values()) > 0
    assert any(line.startswith("global optimisation: 2 Gauss") for line in refined[-1].effects)
    # The global optimisation's collision term keeps the lagging cloth out of the body.
    for index in (3, 5):
        body = skinned[index][0]
        assert (inside_fraction(body, avatar.body.faces, refined[index].garments[1])
                <= inside_fraction(body, avatar.body.faces, network[index].garments[1]))
        assert inside_fraction(body, avatar.body.faces, refined[index].garments[1]) < 0.01


def test_forced_off_dynamics_takes_the_cheap_path(avatar, skinned):
    effects = EffectsConfig().with_force(cloth_dynamics=False)
    frames = run(animator(avatar, "network", effects=effects), range(3))
    last = frames[-1]
    body, garments = skinned[2]
    assert all(line.split(":")[1].strip().startswith("skin_and_project") for line in last.effects
               if line.startswith(("tshirt:", "pants:")))
    for garment, skin in zip(last.garments, garments):
        assert np.abs(garment - skin).max() < 0.03  # skinned, pushed out of the body where needed
        assert inside_fraction(body, avatar.body.faces, garment) == 0.0


@pytest.mark.slow
def test_dropped_frames_are_bridged_without_exploding(avatar, skinned):
    consecutive = run(animator(avatar), range(12))
    kept = [0, 1, 2, 3, 9, 10, 11]  # 5 frames lost
    dropped = run(animator(avatar), kept)
    by_index = dict(zip(kept, dropped))
    assert by_index[9].missed_frames == 5 and by_index[10].missed_frames == 0
    assert any(line.startswith("catch-up: 5 frame(s) missing (gap 200 ms)") for line in by_index[9].effects)
    for index, frame in by_index.items():
        assert not frame.restarted or index == 0
        for garment, skin, reference in zip(frame.garments, skinned[index][1], consecutive[index].garments):
            assert np.all(np.isfinite(garment))
            assert np.linalg.norm(garment - skin, axis=1).max() < 0.3
            # Close to the run that saw every frame: the gap only loses the dynamics of the missing frames.
            assert np.linalg.norm(garment - reference, axis=1).mean() < 0.06


def test_stamps_going_back_or_a_long_gap_restart_from_skinning(avatar, skinned):
    animator_ = animator(avatar, "network")
    frames = run(animator_, [0, 1, 2, 3, 4, 5], [0.0, FRAME, 2 * FRAME, FRAME, 10.0, 10.0])
    assert [f.restarted for f in frames] == [True, False, False, True, True, True]
    assert "restart: stamp gap -0.033 s" in frames[3].effects[1]
    for index in (3, 4, 5):
        assert all(np.allclose(g, s) for g, s in zip(frames[index].garments, skinned[index][1]))
    assert not frames[-1].plan_changed or frames[-1].restarted


def test_a_new_avatar_version_resets_the_state(avatar, skinned):
    from dataclasses import replace

    animator_ = animator(avatar, "network")
    run(animator_, range(4))
    assert not animator_.set_avatar(avatar)  # same id and version: the state is kept
    assert not animator_.animate(walk(4), 4 * FRAME).restarted
    bare = replace(avatar, version=avatar.version + 1, garments=[avatar.garments[1]])
    assert animator_.set_avatar(bare) and animator_.avatar_key == (avatar.avatar_id, avatar.version + 1)
    frame = animator_.animate(walk(5), 5 * FRAME)
    assert frame.restarted and len(frame.garments) == 1
    assert np.allclose(frame.garments[0], skinned[5][1][1])
    assert not animator_.animate(walk(6), 6 * FRAME).restarted


def test_bad_inputs_are_rejected(avatar, tmp_path):
    from dataclasses import replace

    animator_ = GarmentAnimator(AnimatorConfig(solver="skinning"))
    with pytest.raises(RuntimeError, match="set_avatar"):
        animator_.animate(walk(0), 0.0)
    animator_.set_avatar(avatar)
    with pytest.raises(ValueError, match="stamp must be finite"):
        animator_.animate(walk(0), float("nan"))
    broken = replace(avatar, version=9, garments=[replace(avatar.garments[0], mesh=replace(
        avatar.garments[0].mesh, skin_bones=None, skin_weights=None))])
    with pytest.raises(ValueError, match="no skin weights"):
        animator_.set_avatar(broken)
    assert animator_.avatar_key == (avatar.avatar_id, avatar.version), "a broken avatar must not replace the good one"
    with pytest.raises(FileNotFoundError, match="cha train dynamics"):
        GarmentAnimator(AnimatorConfig(solver="network", checkpoint=str(tmp_path / "missing.pt")))
    with pytest.raises(FileNotFoundError, match="not found"):
        load_dynamics(tmp_path / "missing.pt")
    for settings, message in (({"solver": "physics"}, "solver must be one of"), ({"up": (0.0, 0.0, 0.0)}, "up must be"),
                              ({"frame_time_s": 0.0}, "frame_time_s"), ({"catch_up_after": 0.5}, "catch_up_after"),
                              ({"restart_after_s": 0.02}, "restart_after_s")):
        with pytest.raises(ValueError, match=message):
            AnimatorConfig(**settings)
    with pytest.raises(ValueError, match="unknown AnimatorConfig settings"):
        config_from_dict(AnimatorConfig, {"solver": "skinning", "speed": 1.0})


def test_flat_parameters_build_the_config():
    config = config_from_dict(AnimatorConfig, {
        "solver": "skinning", "up": [0.0, 1.0, 0.0], "frame_time_s": 0.05, "effects.force.separation": "drop",
        "global_opt.iterations": 5, "global_opt.spatial": False})
    assert config.up == (0.0, 1.0, 0.0) and config.frame_time_s == 0.05
    assert config.global_opt.iterations == 5 and not config.global_opt.spatial and config.global_opt.temporal
    assert config.effects.forced("separation") is False and config.effects.tight_fit_m == 0.02
    names = {item.name for item in flat_settings(AnimatorConfig)}
    assert {"solver", "up", "effects.force.separation", "global_opt.iterations"} <= names
    assert not any(name.startswith("reference.") for name in names)


def test_input_frame_with_y_down_simulates_with_gravity_down():
    for up in ((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), (1.0, 2.0, -0.5), (0.0, 0.0, 1.0)):
        rotation = rotation_to_y_up(up)
        assert np.allclose(rotation @ (np.array(up) / np.linalg.norm(up)), [0.0, 1.0, 0.0])
        assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.isclose(np.linalg.det(rotation), 1.0)


class RecordingDynamics(ClothDynamics):
    """The tiny network, recording the height of the head above the feet in every body it steps against."""

    def step(self, state, body_next, anchor=None):
        self.head_above_feet.append(float(body_next.vertices[self.head, 1] - body_next.vertices[self.foot, 1]))
        return super().step(state, body_next, anchor)


@pytest.mark.slow
def test_the_network_sees_an_upright_body_whatever_the_input_frame(avatar, one_torch_thread):
    """Body parameters in the camera optical frame (y down) with up = (0, -1, 0): the network and the
    global optimisation work in the frame rotated to y up (gravity along -y, as trained), and the
    garments come back in the input frame."""
    from scipy.spatial.transform import Rotation

    tiny = tiny_dynamics()
    flip = Rotation.from_rotvec([np.pi, 0.0, 0.0])  # optical frame of a level camera: y down, z forward
    results = {}
    for up in ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0)):
        dynamics = RecordingDynamics.from_model(tiny.model, tiny.feature_config)
        dynamics.head, dynamics.foot = int(np.argmax(avatar.body.vertices[:, 1])), int(np.argmin(avatar.body.vertices[:, 1]))
        dynamics.head_above_feet = []
        animator_ = GarmentAnimator(AnimatorConfig(solver="network+global", up=up, batch_garments=False,  # step() records
                                                   deadline=DeadlineConfig(enabled=False)), dynamics)
        animator_.set_avatar(avatar)
        frames = []
        for index in range(4):
            params = walk(index)
            if up[1] < 0:
                params.global_orient[:] = (flip * Rotation.from_rotvec(params.global_orient)).as_rotvec()
                params.transl[:] = flip.apply(params.transl)
            frames.append(animator_.animate(params, index * FRAME))
        assert len(dynamics.head_above_feet) == 6 and min(dynamics.head_above_feet) > 1.4
        results[up[1]] = frames
    head, foot = dynamics.head, dynamics.foot
    for upright, flipped in zip(results[1.0], results[-1.0]):
        assert upright.body[head, 1] - upright.body[foot, 1] > 1.4 and flipped.body[head, 1] - flipped.body[foot, 1] < -1.4
        for a, b in zip(upright.garments, flipped.garments):  # the same animation, rotated with the body
            offset_a = a - upright.body.mean(0)
            offset_b = flip.inv().apply(b - flipped.body.mean(0))
            difference = np.linalg.norm(offset_a - offset_b, axis=1)
            # The two frames differ by float32 rounding (~1e-7 relative). The global optimisation's
            # contact and layer hinges (2 mm margins) are not smooth: a vertex near one can switch
            # sides on that rounding and move by up to about the margin, and the cloth's stiffness
            # spreads some of it to its neighbours (measured, one thread: after 4 frames 1.2 % of
            # the vertices over 1 mm, the farthest 2-7.5 mm). Gravity along the wrong axis would
            # move every vertex by 0.5 g t^2 = 8.7 cm in 4 frames.
            assert np.percentile(difference, 95) < 0.5 * DEFAULT_COLLISION_MARGIN_M
            assert difference.max() < 5 * DEFAULT_COLLISION_MARGIN_M


def garment_line(frame, name: str) -> str:
    return next(line for line in frame.effects if line.startswith(f"{name}: "))


def mode(frame, name: str) -> str:
    return garment_line(frame, name).split()[1]


@pytest.mark.slow
def test_a_tight_garment_is_carried_cheaply_once_its_drape_measurement_agrees(avatar, skinned):
    """The pants (21.1 mm max ease) count as tight under 25 mm: simulated once to measure how far
    the network's step lands from the cheap path, then carried by skin + projection for
    revalidate_frames frames while that measurement agrees, then measured again."""
    agreeing = EffectsConfig(tight_fit_m=0.025, drape_tolerance_m=0.1, revalidate_frames=2)
    animator_ = animator(avatar, "network", effects=agreeing)
    frames = run(animator_, range(6))
    assert [mode(f, "pants") for f in frames[1:]] == ["simulate", "skin_and_project", "skin_and_project",
                                                      "simulate", "skin_and_project"]
    assert all(mode(f, "tshirt") == "simulate" for f in frames[1:])  # 28.8 mm: loose
    deviation_mm = float(garment_line(frames[2], "pants").split("left the cheap path by ")[1].split()[0])
    assert 1.0 < deviation_mm < 100.0  # the untrained network lags: it is not the cheap path, but within 10 cm
    body = skinned[3][0]
    assert inside_fraction(body, avatar.body.faces, frames[3].garments[0]) == 0.0
    assert all(np.all(np.isfinite(g)) for f in frames for g in f.garments)
    savings = animator_.effect_savings
    assert savings["cloth_dynamics"].skipped == 3 and np.isfinite(savings["cloth_dynamics"].saved_ms)
    assert all(savings[effect].skipped == 0 for effect in ("separation", "inertia", "offscreen_simulation"))
    # A disagreeing measurement keeps the simulation; it is renewed only every revalidate_frames + 1 frames.
    strict = run(animator(avatar, "network", effects=replace(agreeing, drape_tolerance_m=1e-4)), range(5))
    assert all(mode(f, "pants") == "simulate" for f in strict[1:])
    fresh = ["left the cheap path by" in garment_line(f, "pants") for f in strict[1:]]
    assert fresh == [False, True, True, False]
    # Without the planner's measurements the tight garment is never trusted to the cheap path.
    blind = run(animator(avatar, "network", effects=agreeing, plan_measurements=False), range(3))
    assert all(mode(f, "pants") == "simulate" for f in blind[1:])


def test_a_garment_out_of_the_camera_view_is_skipped(avatar, skinned):
    """A viewer camera on the head and shoulders (512², 40°, 0.6 m away) sees the T-shirt but not the pants."""
    from cha_core.render import orbit_camera

    body = skinned[0][0]
    camera = orbit_camera(np.array([body[:, 0].mean(), body[:, 1].max() - 0.1, body[:, 2].mean()]), yaw=0.0,
                          distance=0.6)
    animator_ = animator(avatar, "network")
    frames = [animator_.animate(walk(index), index * FRAME, camera) for index in range(4)]
    assert all(mode(f, "pants") == "skip" and mode(f, "tshirt") == "simulate" for f in frames[1:])
    assert "outside the view" in garment_line(frames[-1], "pants")
    assert "% of vertices in view" in garment_line(frames[-1], "tshirt")
    # Skipped: carried by the skinning delta from where it was (here the skinned start), unsimulated.
    for index in (1, 2, 3):
        assert np.allclose(frames[index].garments[0], skinned[index][1][0], atol=1e-5)
    assert np.all(np.isfinite(frames[-1].garments[1]))
    assert animator_.effect_savings["offscreen_simulation"].skipped == 3


def coat_avatar(avatar, offset_m: float):
    """The demo avatar with its T-shirt replaced by a coat: the T-shirt grown offset_m along its
    vertex normals, layered over the pants (and apart from them by more than offset_m)."""
    from cha_core.garments.geometry import vertex_normals

    tshirt = avatar.garments[1]
    grown = tshirt.mesh.vertices + offset_m * vertex_normals(tshirt.mesh.vertices, tshirt.mesh.faces)
    coat = replace(tshirt, name="coat", mesh=replace(tshirt.mesh, vertices=grown.astype(np.float32)))
    return replace(avatar, version=avatar.version + 1, garments=[avatar.garments[0], coat])


@pytest.mark.slow
def test_layered_garments_far_apart_drop_separation(avatar, skinned):
    """A coat 15 cm out over the pants: no canonical overlap (3 cm), so its separation follows the
    posed gap; apart by more than 3 cm + the frame's reach it is dropped, counted as skipped. A coat
    8 cm out comes within 3 cm + reach when posed on the faster walk and keeps it."""
    animator_ = animator(coat_avatar(avatar, 0.15), "network")
    frames = [animator_.animate(walk(0.2 * index), index * FRAME) for index in range(4)]  # a slow walk: 5 cm reach
    dropped = []
    for frame in frames[1:]:
        line = garment_line(frame, "coat")
        closest_mm, reach_mm = (float(line.split(word)[1].split()[0]) for word in ("posed: closest ", "+ "))
        assert mode(frame, "coat") == "simulate" and reach_mm > 0.0
        # the reach includes the garments' own speeds: the untrained network's first steps make it jump
        dropped.append("separation from" not in line.split("|")[0])
        assert dropped[-1] == (closest_mm >= 30.0 + reach_mm)
        assert all(np.all(np.isfinite(g)) for g in frame.garments)
    assert dropped[0] and animator_.effect_savings["separation"].skipped == sum(dropped)
    close = run(animator(coat_avatar(avatar, 0.08), "network+global"), range(3))
    assert all("separation from pants" in garment_line(f, "coat").split("|")[0] for f in close[1:])
    assert "close when posed" in garment_line(close[-1], "coat")
    assert all(np.all(np.isfinite(g)) for g in close[-1].garments)
    # Blind to the posed gap, the planner judges the pair by the canonical pose alone.
    blind = run(animator(coat_avatar(avatar, 0.08), "network", plan_measurements=False), range(2))
    assert "posed state not measured" in garment_line(blind[-1], "coat")
