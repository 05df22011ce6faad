"""Dynamics rollouts: the clipped collision loss, collision-free starts, the end-of-step
projection (strain limiting, collision projection) also on damaged topology, and the shipped
checkpoint on a held-out clip and body (finite, outside the body, not torn apart)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cha_core.dynamics import ClothDynamics, ClothDynamicsNet, FeatureConfig, LevelConfig, ModelConfig
from cha_core.dynamics.features import BodyFrame
from cha_core.dynamics.graph import StrainLimiter, body_proximity, push_out_of_body, tether_to_anchor
from cha_core.dynamics.inference import DEFAULT_CHECKPOINT, Projection
from cha_core.dynamics.loss import clipped_collision_energy
from cha_core.dynamics.sequences import HELD_OUT_CLIPS, HELD_OUT_SEED_START, clear_of_body
from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics import StepProblem, hinge_penalty
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DT = 1.0 / 30.0


def damaged_cloth() -> np.ndarray:
    """A grid cloth with a hole, a second floating component and one half at a quarter density."""
    vertices, _ = grid_cloth(24, 0.4, 0.0)
    rng = np.random.default_rng(5)
    keep = np.linalg.norm(vertices[:, [0, 2]], axis=1) > 0.06
    keep &= (vertices[:, 0] >= 0) | (rng.random(len(vertices)) < 0.25)
    damaged = vertices[keep].copy()
    damaged[damaged[:, 2] > 0.1] += [0.0, 0.3, 0.0]
    return damaged


def collision_problem(distance: torch.Tensor) -> StepProblem:
    """A StepProblem whose only meaningful part is one contact plane y = 0 under points at
    heights `distance` (P,)."""
    count = len(distance)
    x = torch.zeros(1, count, 3)
    x[0, :, 1] = distance
    normal = torch.zeros(1, count, 3)
    normal[0, :, 1] = 1.0
    return StepProblem(None, None, x, x, torch.ones(1, count), torch.zeros(1, count, 3), normal, DT, 2e-3, 1e6)


def test_clipped_collision_is_the_cubic_hinge_then_its_tangent():
    heights = torch.tensor([0.01, 0.0015, -0.001, -0.0029, -0.02, -0.2], dtype=torch.float64, requires_grad=True)
    problem = collision_problem(heights.detach())
    x = problem.x_current.double().clone()
    x[0, :, 1] = heights
    clip = 5e-3
    energy = clipped_collision_energy(x, problem, clip)
    per_point = [float(clipped_collision_energy(x.detach()[:, i:i + 1], collision_problem(heights.detach()[i:i + 1]), clip))
                 for i in range(len(heights))]
    cubic = hinge_penalty(heights.detach(), 2e-3, 1e6)
    assert per_point[0] == 0.0  # beyond the margin
    assert np.allclose(per_point[1:4], cubic[1:4].numpy())  # depth <= clip: unchanged
    deep = 2e-3 - heights.detach()[4:]
    tangent = 1e6 * clip ** 3 + 3e6 * clip ** 2 * (deep - clip)
    assert np.allclose(per_point[4:], tangent.numpy()) and np.all(tangent.numpy() < cubic[4:].numpy())
    (gradient,) = torch.autograd.grad(energy.sum(), heights)
    assert np.allclose(gradient[4:].numpy(), -3e6 * clip ** 2)  # bounded push out, still outward
    assert float(gradient[3]) == pytest.approx(-3e6 * (2e-3 + 2.9e-3) ** 2)  # just inside the clip: cubic


def test_clear_of_body_moves_inside_vertices_out():
    sphere, faces = sphere_body(0.15, subdivisions=3)
    directions = np.random.default_rng(0).normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * np.linspace(0.1, 0.2, 200)[:, None]
    cleared = clear_of_body(points, sphere, faces, clearance=4e-3)
    radius = np.linalg.norm(cleared, axis=1)
    assert radius.min() > 0.15 + 3e-3
    outside = np.linalg.norm(points, axis=1) > 0.16
    assert np.allclose(cleared[outside], points[outside])


def test_projection_on_damaged_topology_limits_strain_and_pushes_out():
    rest = damaged_cloth()
    limiter = StrainLimiter.build(rest, k=6)
    rng = np.random.default_rng(2)
    torn = rest + rng.normal(scale=6e-3, size=rest.shape)  # local stretch up to ~100 %
    before = np.linalg.norm(limiter.incidence @ torn, axis=1) / limiter.rest_length
    after_points = limiter.apply(torn, max_stretch=0.1, iterations=8)
    after = np.linalg.norm(limiter.incidence @ after_points, axis=1) / limiter.rest_length
    assert before.max() > 1.5
    assert np.percentile(after, 99) < 0.5 * (np.percentile(before, 99) - 1.0) + 1.0
    assert after.max() < before.max()
    # the two components stay apart: no rest edge joins them
    assert limiter.rest_length.max() < 0.3
    # collision projection against a sphere just under the cloth
    sphere, faces = sphere_body(0.15, subdivisions=3)
    body = BodyFrame(sphere + [0.1, -0.14, -0.05], faces)
    proximity = body_proximity(rest, body.tree, body.vertices, body.normals, 0.05, 3, 0.1)
    pushed = push_out_of_body(rest, proximity, body.vertices, 2e-3)
    inside = np.linalg.norm(rest - [0.1, -0.14, -0.05], axis=1) < 0.15
    assert inside.any()
    assert np.linalg.norm(pushed[inside] - [0.1, -0.14, -0.05], axis=1).min() > 0.15
    far = ~proximity.near
    assert far.any() and np.array_equal(pushed[far], rest[far])


def test_damaged_garment_rollout_stays_finite():
    rest = damaged_cloth() + [0.0, 0.2, 0.0]
    sphere, faces = sphere_body(0.15, subdivisions=2)
    torch.manual_seed(0)
    model = ClothDynamicsNet(ModelConfig(LevelConfig(16, 2), LevelConfig(16, 1)))
    with torch.no_grad():
        for level in (model.coarse, model.fine):
            torch.nn.init.normal_(level.decoder.output.weight, std=0.3)
    dynamics = ClothDynamics.from_model(model, FeatureConfig())
    state = dynamics.start(rest, MATERIAL_PRESETS["silk"], rest, sphere, faces, DT)
    for frame in range(20):
        positions = dynamics.step(state, sphere + [0.0, 0.004 * frame, 0.0])
    assert np.all(np.isfinite(positions))
    raw = ClothDynamics.from_model(model, FeatureConfig(), projection=Projection.off())
    raw_state = raw.start(rest, MATERIAL_PRESETS["silk"], rest, sphere, faces, DT)
    projected_state = dynamics.start(rest, MATERIAL_PRESETS["silk"], rest, sphere, faces, DT)
    assert not np.allclose(raw.step(raw_state, sphere), dynamics.step(projected_state, sphere))


def test_shipped_checkpoint_records_how_it_was_made():
    assert DEFAULT_CHECKPOINT.exists(), "the shipped dynamics checkpoint is missing"
    assert DEFAULT_CHECKPOINT.stat().st_size < 20e6
    state = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)
    assert state["command"].startswith("cha train dynamics")
    assert state["stage"] == "fine" and len(state["recipe"]) >= 4
    garments = {item["garment_type"] for item in state["recipe"]}
    assert {"tshirt", "pants", "dress", "tanktop"} <= garments
    assert not {item["clip"] for item in state["recipe"]} & set(HELD_OUT_CLIPS)
    assert max(item["seed"] for item in state["recipe"]) < HELD_OUT_SEED_START
    assert state["held_out"]["clips"] == list(HELD_OUT_CLIPS)


@pytest.mark.slow
def test_shipped_checkpoint_rollout_on_a_held_out_clip_and_body():
    from cha_bench.dynamics.evaluate import evaluate_rollout
    from cha_core.dynamics.sequences import build_sequences, held_out_recipe

    sequence = build_sequences(held_out_recipe(61, garments=("tshirt",), clips=("cmu_131_01",)),
                               progress=False, keep_skinned=True)[0]
    dynamics = ClothDynamics()
    material = MATERIAL_PRESETS["cotton"]
    network = evaluate_rollout("network", sequence, material, 61, dynamics, metric_every=20)
    skinning = evaluate_rollout("skinning", sequence, material, 61, metric_every=20)
    assert network.finite and network.frames == 61
    assert network.collision_hood_percent < 5.0  # mostly outside the body (1 mm, exact surface)
    assert network.max_penetration_m < 0.03
    assert network.strain_p50 < 0.5  # not torn apart: half the triangles stretched < 50 %
    # tethered to the skinned shirt (3 cm + its gap): it cannot slide off (untethered it was 0.2-0.4 m off by frame 60)
    assert network.drift_mm < 60.0 and network.end_drift_mm < 60.0
    assert skinning.finite and skinning.drift_mm == 0.0


def test_tether_moves_only_vertices_beyond_their_radius_onto_it():
    anchors = np.zeros((4, 3))
    points = np.array([[0.01, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.0], [0.0, -0.04, 0.03]])
    radius = np.array([0.02, 0.05, 0.0, 0.05])
    tethered = tether_to_anchor(points, anchors, radius)
    np.testing.assert_array_equal(tethered[[0, 2, 3]], points[[0, 2, 3]])  # within reach (or on the anchor)
    np.testing.assert_allclose(tethered[1], [0.0, 0.05, 0.0])
    assert np.all(np.isfinite(tether_to_anchor(points, points, np.zeros(4))))


def test_tether_keeps_a_garment_on_a_body_that_slides_away():
    """A cloth resting on a sphere that moves off sideways 2 cm per frame: frictionless physics
    leaves it behind; tethered to the cloth carried along (its skinned pose) it stays within reach."""
    sphere, faces = sphere_body(0.15, subdivisions=3)
    rest, _ = grid_cloth(10, 0.14, 0.0)
    rest[:, 1] = np.sqrt(np.maximum(0.156**2 - rest[:, 0] ** 2 - rest[:, 2] ** 2, 0.0))
    shift = np.array([0.02, 0.0, 0.0])
    ends = {}
    for name, projection in (("free", Projection(tether_slack=0.0)), ("tethered", Projection(tether_slack=0.03))):
        dynamics = ClothDynamics(projection=projection)
        state = dynamics.start(rest, MATERIAL_PRESETS["cotton"], rest, sphere, faces, DT)
        for frame in range(1, 16):
            x = dynamics.step(state, sphere + frame * shift, anchor=rest + frame * shift)
        ends[name] = np.linalg.norm(x - (rest + 15 * shift), axis=1)
        assert np.all(np.isfinite(x))
    assert ends["free"].mean() > 0.05  # left behind: 30 cm of motion, the cloth 5+ cm behind
    assert ends["tethered"].max() <= 0.03 + 0.006 + 0.005  # slack + the start gap (3-6 mm) + the collision push


def test_garments_on_threads_or_batched_step_as_one_after_the_other():
    sphere, faces = sphere_body(0.15, subdivisions=3)
    rest, _ = grid_cloth(14, 0.3, 0.16)
    garments = [rest, rest[::2] + [0.0, 0.02, 0.0], rest + [0.0, 0.05, 0.0]]
    results = []
    for threads, batched in ((1, False), (3, False), (1, True), (3, True)):
        dynamics = ClothDynamics(garment_threads=threads)
        states = [dynamics.start(garment, MATERIAL_PRESETS["cotton"], garment, sphere, faces, DT) for garment in garments]
        for frame in range(1, 4):
            stepped = dynamics.step_garments(states, dynamics.prepare_body(sphere + [0.0, 0.01 * frame, 0.0], faces),
                                             batched=batched)
        results.append(stepped)
        assert all(state.frame == 3 and state.last_timing["network"] > 0 for state in states)
    serial = results[0]
    for other in results[1:]:  # threads and one batched network call (disjoint graphs side by side) alike
        for garment, again in zip(serial, other, strict=True):
            np.testing.assert_allclose(again, garment, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="garment_threads"):
        ClothDynamics(garment_threads=0)


def test_outfit_motion_resamples_tshirt_and_pants_to_a_vertex_count():
    """The speed benchmark's input: fewer vertices are a subset of the garment's own, more add
    edge midpoints to all of them; the skinned frames follow the same points. (Its timings are
    the benchmark's output, `cha bench dynamics`, not asserted here.)"""
    from scipy.spatial import cKDTree

    from cha_bench.dynamics.timing import outfit_motion, time_dynamics

    motions = {count: outfit_motion(count, frames=6) for count in (1200, 10000)}  # the native outfit has ~8.7k
    for count, motion in motions.items():
        assert motion.vertex_count == count and motion.names == ("pants", "tshirt")
        assert all(skinned.shape == (6, len(rest), 3) for rest, skinned in zip(motion.rest, motion.skinned))
        assert all(np.all(np.isfinite(skinned)) for skinned in motion.skinned)
    for garment in range(2):
        fewer, more = (motions[count] for count in (1200, 10000))
        distance, index = cKDTree(more.rest[garment]).query(fewer.rest[garment])
        assert distance.max() == 0.0 and len(set(index)) == len(index)
        np.testing.assert_array_equal(fewer.skinned[garment], more.skinned[garment][:, index])
    report = time_dynamics(ClothDynamics(), motions[10000], threads=1, warmup=1)
    assert report.vertices == 10000 and report.frames == 3 and report.garment_threads == 1
