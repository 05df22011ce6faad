"""The inference fast path gives the plain model's results: the traced + frozen network (model.TracedNet)
against the eager module, on garments and frames it was not traced on; the per-column blend against
the (V, m, L) gather; the global strain limiter reaching the whole garment in one pass, and the
contact guard that keeps it from pulling cloth into the body."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cha_core.dynamics import BodyFrame, ClothDynamics, FeatureConfig, GarmentGraph, frame_inputs
from cha_core.dynamics.graph import StrainLimiter, body_proximity, without_inward_motion
from cha_core.dynamics.model import TracedNet, blend
from cha_core.garments import MATERIAL_PRESETS
from cha_core.physics.scenes import grid_cloth, sphere_body

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DT = 1.0 / 30.0


def frame_of(rest: np.ndarray, sphere: np.ndarray, faces: np.ndarray, config: FeatureConfig, velocity: float):
    """FrameInputs of a garment at rest moving down at `velocity` m/s towards the sphere."""
    garment = GarmentGraph.build(rest, MATERIAL_PRESETS["denim"], config)
    previous = rest + [0.0, velocity * DT, 0.0]
    inputs, _ = frame_inputs(garment, rest, previous, BodyFrame(sphere, faces), np.zeros_like(sphere), DT, config)
    return inputs


def test_traced_network_matches_the_eager_model_on_other_garments_and_frames():
    dynamics = ClothDynamics(traced=False)
    config = dynamics.feature_config
    sphere, faces = sphere_body(0.15, subdivisions=3)
    draped, _ = grid_cloth(20, 0.5, 0.152)  # touching the sphere: body edges
    small, _ = grid_cloth(9, 0.3, 0.16)
    far, _ = grid_cloth(12, 0.4, 0.6)  # no body vertex within reach: no body edges at all
    frames = [frame_of(draped, sphere, faces, config, 0.5), frame_of(small, sphere, faces, config, 2.0),
              frame_of(far, sphere, faces, config, 0.1)]
    assert frames[0].body_edge.shape[0] > 0 and frames[2].body_edge.shape[0] == 0
    traced = TracedNet(dynamics.model)
    with torch.inference_mode():
        for inputs in frames:  # traced on the first, reused on the others
            eager = dynamics.model(inputs).total
            fast = traced(inputs)
            assert fast.shape == eager.shape
            scale = float(eager.abs().max())
            assert scale > 1e-3  # the checkpoint predicts something here
            assert float((fast - eager).abs().max()) <= 1e-5 * max(1.0, scale)


def test_traced_rollout_matches_the_eager_rollout():
    sphere, faces = sphere_body(0.15, subdivisions=3)
    rest, _ = grid_cloth(18, 0.45, 0.16)
    runs = []
    for traced in (False, True):
        dynamics = ClothDynamics(traced=traced)
        state = dynamics.start(rest, MATERIAL_PRESETS["cotton"], rest, sphere, faces, DT)
        runs.append(np.stack([dynamics.step(state, sphere + [0.0, 0.01 * frame, 0.0]) for frame in range(6)]))
    assert np.all(np.isfinite(runs[1]))
    assert np.abs(runs[1] - runs[0]).max() < 1e-5  # m, over 6 frames
    assert np.abs(runs[0][-1] - rest).max() > 1e-3  # and the cloth did move


def test_blend_per_column_equals_the_weighted_gather():
    generator = torch.Generator().manual_seed(3)
    values = torch.randn(40, 48, generator=generator)
    index = torch.randint(0, 40, (500, 3), generator=generator)
    weight = torch.rand(500, 3, generator=generator)
    expected = (values[index] * weight[..., None]).sum(1)
    assert torch.allclose(blend(values, index, weight), expected, atol=1e-6)
    assert torch.allclose(blend(values, index[:, :1], weight[:, :1]), values[index[:, 0]] * weight[:, :1])


def test_one_global_strain_pass_reaches_the_whole_garment():
    rest, _ = grid_cloth(21, 0.4, 0.0)  # 2 cm spacing
    limiter = StrainLimiter.build(rest, k=6)
    pulled = rest.copy()
    corner = np.linalg.norm(rest[:, [0, 2]] - [0.2, 0.2], axis=1) < 0.03
    pulled[corner] += [0.1, 0.0, 0.1]  # a 10 cm drag of one corner: edges there stretched 8x
    stretch = lambda x: np.linalg.norm(limiter.incidence @ x, axis=1) / limiter.rest_length - 1.0
    projected = limiter.apply(pulled, max_stretch=0.1, iterations=1)
    assert stretch(pulled).max() > 2.0
    assert stretch(projected).max() < 0.15 * stretch(pulled).max()
    # vertices 10 cm (5 edges) and more from the dragged corner follow it; Jacobi edge averaging
    # would move only the corner's first ring in one pass
    distance = np.linalg.norm(rest[:, [0, 2]] - [0.2, 0.2], axis=1)
    middle = (distance > 0.1) & (distance < 0.2)
    follow = (projected[middle] - pulled[middle]) @ np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    assert np.all(follow > 1e-4) and follow.mean() > 1e-3
    # an unstretched garment is left exactly as it is
    assert np.array_equal(limiter.apply(rest * 1.05, max_stretch=0.1, iterations=3), rest * 1.05)


def test_strain_limiter_rejects_a_non_positive_anchor():
    rest, _ = grid_cloth(5, 0.2, 0.0)
    with pytest.raises(ValueError, match="anchor"):
        StrainLimiter.build(rest, anchor=0.0)


def test_strain_pass_may_not_pull_contact_vertices_into_the_body():
    sphere, faces = sphere_body(0.15, subdivisions=3)
    body = BodyFrame(sphere, faces)
    directions = np.random.default_rng(4).normal(size=(300, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    before = directions * np.where(np.arange(300) < 150, 0.155, 0.19)[:, None]  # 5 mm and 4 cm out
    proximity = body_proximity(before, body.tree, body.vertices, body.normals, 0.05, 3, 0.1)
    tangent = np.cross(directions, [0.0, 0.0, 1.0])
    moved = before - 0.004 * directions + 0.003 * tangent  # 4 mm inwards, 3 mm sideways
    kept = without_inward_motion(moved, before, proximity, body.vertices, margin=0.01)
    close = np.arange(300) < 150
    radial = lambda x: np.linalg.norm(x, axis=1)
    assert radial(kept[close]).min() > 0.155 - 1e-3  # inward part dropped (up to the sphere's facets)
    assert np.abs(radial(moved[close]) - 0.151).max() < 1e-3
    sideways = np.einsum("ij,ij->i", kept[close] - before[close], tangent[close])
    assert np.allclose(sideways, 0.003 * np.einsum("ij,ij->i", tangent[close], tangent[close]), atol=6e-4)
    assert np.array_equal(kept[~close], moved[~close])  # beyond the margin: untouched
    outward = before + 0.004 * directions
    assert np.allclose(without_inward_motion(outward, before, proximity, body.vertices, 0.01), outward)
