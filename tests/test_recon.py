"""Reconstruction building blocks: LBS warping, projection and sampling, visibility, fusion,
ground-truth SDF, coarse-to-fine marching cubes, and rejection of bad input."""
import numpy as np
import pytest
import torch
import trimesh

from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix, linear_blend_skinning
from cha_core.recon.frames import KeyframeBatch
from cha_core.recon.groundtruth import ClothedSurface
from cha_core.recon.model import (INVISIBLE_LOGIT, FrameFusion, ImplicitConfig, ImplicitReconstructor, NormalNet,
                                  body_sdf_feature)
from cha_core.recon.projection import project, sample_bilinear, scale_intrinsics, visibility
from cha_core.recon.skinning import BodySkinWeights, blend_transforms, skin_points, unskin_points
from cha_core.recon.surface import ExtractionConfig, extract_surface, signed_volume
from cha_core.render import orbit_camera
from helpers import ProgressLog, is_monotone_to_100


def _chain_skeleton() -> Skeleton:
    """Three bones along +y (a tiny arm)."""
    rest = np.repeat(np.eye(4)[None], 3, axis=0)
    rest[:, 1, 3] = [0.0, 0.3, 0.6]
    return Skeleton(["root", "upper", "lower"], np.array([-1, 0, 1]), rest)


def _skinned_body(rng):
    skeleton = _chain_skeleton()
    vertices = rng.uniform([-0.1, -0.1, -0.1], [0.1, 0.9, 0.1], (200, 3))
    segment = (vertices[:, 1] // 0.3).astype(int)
    bones = np.stack([np.clip(segment, 0, 2), np.clip(segment - 1, 0, 2)], 1)
    weights = np.stack([np.full(200, 0.7), np.full(200, 0.3)], 1).astype(np.float32)
    rotations = axis_angle_to_matrix(torch.tensor(rng.normal(0, 0.6, (2, 3, 3))))
    skinning = skeleton.skinning_matrices(skeleton.forward(rotations, torch.tensor(rng.normal(0, 0.2, (2, 3)))))
    return skeleton, vertices, bones, weights, skinning


def test_lbs_matches_body_kinematics_and_round_trips():
    rng = np.random.default_rng(0)
    skeleton, vertices, bones, weights, skinning = _skinned_body(rng)
    skin = BodySkinWeights(vertices, bones, weights, skeleton.bone_count)
    dense = torch.from_numpy(skin.query(vertices))
    posed = skin_points(torch.from_numpy(vertices), blend_transforms(dense, skinning))
    reference = linear_blend_skinning(torch.from_numpy(vertices), torch.from_numpy(bones),
                                      torch.from_numpy(weights), skinning)
    assert torch.allclose(posed, reference, atol=1e-6)
    # query points off the body take their nearest vertex's weights and come back exactly
    queries = vertices[:50] + rng.normal(0, 0.003, (50, 3))
    assert np.array_equal(skin.nearest(queries), skin.nearest(vertices[:50]))
    transforms = blend_transforms(torch.from_numpy(skin.query(queries)), skinning)
    posed_queries = skin_points(torch.from_numpy(queries), transforms)
    assert (posed_queries[1] - torch.from_numpy(queries)).norm(dim=-1).max() > 0.05
    back = unskin_points(posed_queries, transforms)
    assert torch.allclose(back, torch.from_numpy(queries).expand_as(back), atol=1e-9)


def test_projection_matches_camera_and_sampling_is_exact_on_linear_maps():
    rng = np.random.default_rng(1)
    camera = orbit_camera(np.array([0.0, 1.0, 0.0]), 0.7, 3.0, 96, 96, elevation=0.1)
    points = rng.uniform([-0.4, 0.3, -0.3], [0.4, 1.7, 0.3], (300, 3))
    pixels, depth = project(torch.from_numpy(points)[None], torch.from_numpy(camera.intrinsics)[None],
                            torch.from_numpy(camera.rotation)[None], torch.from_numpy(camera.translation)[None])
    expected_pixels, expected_depth = camera.project(points)
    assert np.allclose(pixels[0].numpy(), expected_pixels, atol=1e-9)
    assert np.allclose(depth[0].numpy(), expected_depth, atol=1e-12)
    # half-resolution intrinsics move pixel centres by (u + 1/2) / 2 - 1/2
    half = scale_intrinsics(camera.intrinsics, 0.5)
    half_pixels, _ = project(torch.from_numpy(points)[None], torch.from_numpy(half)[None],
                             torch.from_numpy(camera.rotation)[None], torch.from_numpy(camera.translation)[None])
    assert np.allclose(half_pixels[0].numpy(), (expected_pixels + 0.5) / 2 - 0.5, atol=1e-9)
    # a map linear in (u, v) per channel is reproduced exactly by bilinear sampling inside the image
    height, width = 40, 56
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    coefficients = np.array([[0.02, -0.01, 0.3], [-0.005, 0.03, -0.2], [0.01, 0.01, 0.0]])
    maps = np.stack([a * u + b * v + c for a, b, c in coefficients])[None]
    query = np.stack([rng.uniform(0, width - 1, 500), rng.uniform(0, height - 1, 500)], -1)
    sampled = sample_bilinear(torch.from_numpy(maps), torch.from_numpy(query)[None])[0].numpy()
    expected = query[:, :1] * coefficients[:, 0] + query[:, 1:] * coefficients[:, 1] + coefficients[:, 2]
    assert np.allclose(sampled, expected, atol=1e-10)
    # on a pixel centre, the pixel's own value
    assert np.allclose(sample_bilinear(torch.from_numpy(maps), torch.tensor([[[7.0, 3.0]]], dtype=torch.float64))[0, 0],
                       maps[0, :, 3, 7])


def test_visibility_uses_the_body_depth_and_the_image_bounds():
    body_depth = torch.zeros(1, 1, 10, 10)
    body_depth[..., 2:8, 2:8] = 2.0
    pixels = torch.tensor([[[5.0, 5.0], [5.0, 5.0], [5.0, 5.0], [0.0, 0.0], [12.0, 5.0]]])
    depth = torch.tensor([[1.9, 2.02, 2.3, 5.0, 1.0]])
    visible = visibility(pixels, depth, body_depth, tolerance=0.03)
    assert visible.tolist() == [[1.0, 1.0, 0.0, 1.0, 0.0]]


def test_attention_gives_an_invisible_frame_no_weight():
    torch.manual_seed(0)
    fusion = FrameFusion(features=6, fused=8, mode="attention")
    features = torch.randn(4, 30, 6)
    visible = torch.ones(4, 30)
    visible[2] = 0.0
    weights = fusion.weights(features, visible)
    assert weights.shape == (4, 30)
    assert torch.allclose(weights.sum(dim=0), torch.ones(30))
    assert weights[2].max() < 1e-12 and weights[[0, 1, 3]].min() > 1e-4
    fused = fusion(features, visible)
    assert fused.shape == (30, 8)
    changed = features.clone()
    changed[2] = 100.0 * torch.randn(30, 6)
    assert torch.allclose(fusion(changed, visible), fused, atol=1e-6)
    # nothing visible: a finite, even spread instead of NaN
    none_visible = fusion.weights(features, torch.zeros(4, 30))
    assert torch.isfinite(none_visible).all() and torch.allclose(none_visible.sum(0), torch.ones(30))
    assert INVISIBLE_LOGIT < -100


def test_average_fusion_is_the_mean_over_visible_frames():
    torch.manual_seed(1)
    fusion = FrameFusion(features=5, fused=4, mode="average")
    features, visible = torch.randn(3, 7, 5), torch.tensor([[1.0] * 7, [0.0] * 7, [1.0] * 7])
    values = fusion.value(torch.cat([features, visible[..., None]], dim=-1))
    assert torch.allclose(fusion(features, visible), 0.5 * (values[0] + values[2]), atol=1e-6)


def _sphere(radius, centre=(0.0, 0.0, 0.0), subdivisions=4):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices) + np.asarray(centre), np.asarray(mesh.faces)


def test_ground_truth_sdf_counts_the_space_under_a_garment_as_inside():
    body_vertices, body_faces = _sphere(0.3)
    shell_vertices, shell_faces = _sphere(0.35)
    cap = shell_faces[shell_vertices[shell_faces].mean(axis=1)[:, 1] > -0.1]  # open at the bottom
    vertices = np.concatenate([body_vertices, shell_vertices])
    surface = ClothedSurface(vertices, np.concatenate([body_faces, cap + len(body_vertices)]))
    under_cap, bare = np.array([[0.0, 0.32, 0.0]]), np.array([[0.0, -0.32, 0.0]])
    assert surface.signed_distance(under_cap)[0] == pytest.approx(-0.03, abs=2e-3)
    assert surface.signed_distance(bare)[0] == pytest.approx(0.02, abs=2e-3)
    assert surface.signed_distance(np.array([[0.0, 0.0, 0.0]]))[0] < -0.25
    # the body patch under the cap is not part of the outer surface
    outer_centres = vertices[surface.outer_faces].mean(axis=1)
    radii = np.linalg.norm(outer_centres, axis=1)
    assert not np.any((radii < 0.31) & (outer_centres[:, 1] > 0.0))
    points, normals = surface.sample(np.random.default_rng(0), 400)
    assert np.all(np.abs(surface.signed_distance(points)) < 1e-6)
    assert np.all(np.einsum("ij,ij->i", normals, points) > 0)


def test_coarse_to_fine_marching_cubes_recovers_a_sphere():
    centre, radius = np.array([0.05, 0.9, -0.02]), 0.25
    calls = []

    def sdf(points):
        calls.append(len(points))
        return np.linalg.norm(points - centre, axis=1) - radius

    progress = ProgressLog()
    surface = extract_surface(sdf, centre - 0.4, centre + 0.4, ExtractionConfig(resolution=128, coarse=16),
                              progress)
    # one report per SDF chunk (one per call here) and one after marching cubes
    assert progress.steps == ["surface"] and len(progress) == len(calls) + 1 and is_monotone_to_100(progress.percents)
    assert progress[-2][1] == pytest.approx(95.0)       # the SDF evaluations done, 5 % left for marching cubes
    radii = np.linalg.norm(surface.vertices - centre, axis=1)
    assert abs(radii.mean() - radius) < 2e-4 and np.abs(radii - radius).max() < 2e-3
    assert surface.evaluations == sum(calls) < 0.15 * surface.dense_evaluations
    mesh = trimesh.Trimesh(surface.vertices, surface.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert signed_volume(surface.vertices, surface.faces) == pytest.approx(4 / 3 * np.pi * radius ** 3, rel=0.01)


def test_surface_extraction_rejects_bad_sdfs_and_keeps_the_largest_component():
    with pytest.raises(ValueError, match="NaN"):
        extract_surface(lambda p: np.full(len(p), np.nan), -np.ones(3), np.ones(3), ExtractionConfig(32, 8))
    with pytest.raises(ValueError, match="zero crossing"):
        extract_surface(lambda p: np.ones(len(p)), -np.ones(3), np.ones(3), ExtractionConfig(32, 8))
    with pytest.raises(ValueError):
        ExtractionConfig(100, 32).validate()

    def two_spheres(points):
        return np.minimum(np.linalg.norm(points - 0.4, axis=1) - 0.3, np.linalg.norm(points + 0.5, axis=1) - 0.1)

    surface = extract_surface(two_spheres, -np.ones(3), np.ones(3), ExtractionConfig(64, 16))
    assert np.linalg.norm(surface.vertices - 0.4, axis=1).max() < 0.32


def _frames(count=3, size=32, bones=3, seed=0):
    generator = torch.Generator().manual_seed(seed)
    camera = orbit_camera(np.array([0.0, 0.4, 0.0]), 0.0, 2.5, size, size)
    depth = torch.zeros(count, 1, size, size)
    depth[..., 8:24, 10:22] = 2.4
    return KeyframeBatch(
        rgb=torch.rand(count, 3, size, size, generator=generator), body_normal=torch.zeros(count, 3, size, size),
        body_depth=depth, intrinsics=torch.tensor(camera.intrinsics, dtype=torch.float32).expand(count, 3, 3),
        rotation=torch.tensor(camera.rotation, dtype=torch.float32).expand(count, 3, 3),
        translation=torch.tensor(camera.translation, dtype=torch.float32).expand(count, 3),
        skinning=torch.eye(4).expand(count, bones, 4, 4).clone(), body_centre=torch.zeros(count, 3),
        normal=torch.rand(count, 4, size, size, generator=generator))


def test_implicit_network_shapes_gradients_and_bad_input():
    torch.manual_seed(0)
    model = ImplicitReconstructor(ImplicitConfig(hidden=32, layers=2))
    frames = _frames()
    points = (torch.rand(50, 3) * 0.6 - 0.3).requires_grad_(True)
    weights = torch.zeros(50, 3)
    weights[:, 0] = 1.0
    closest = torch.zeros(50, 3)
    body_sdf = body_sdf_feature(points, closest, torch.ones(50))
    sdf = model(points, weights, body_sdf, frames)
    assert sdf.shape == (50,) and torch.isfinite(sdf).all()
    # g starts at zero: the initial SDF is the body SDF, whose gradient is a unit vector
    gradient = torch.autograd.grad(sdf.sum(), points)[0]
    assert torch.allclose(gradient.norm(dim=-1), torch.ones(50), atol=1e-4)
    bad = points.detach().clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model(bad, weights, body_sdf.detach(), frames)
    broken = _frames()
    broken.rgb[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="inf"):
        broken.validate()
    no_normals = _frames()
    no_normals.normal = None
    with pytest.raises(ValueError, match="normals"):
        model(points.detach(), weights, body_sdf.detach(), no_normals)
    with pytest.raises(ValueError):
        ImplicitConfig(fusion="max").validate()


def test_normal_net_outputs_unit_normals_and_rejects_odd_sizes():
    torch.manual_seed(0)
    net = NormalNet()
    frames = _frames(count=2, size=32)
    output = net.predict(frames)
    assert output.shape == (2, 4, 32, 32)
    lengths = output[:, :3].norm(dim=1)
    on = output[:, 3] > 0.5
    assert torch.allclose(lengths[on], torch.ones_like(lengths[on]), atol=1e-4)
    assert torch.all(lengths[~on] == 0)
    with pytest.raises(ValueError, match="divisible"):
        net(torch.zeros(1, 3, 30, 30), torch.zeros(1, 3, 30, 30), torch.zeros(1, 1, 30, 30))


def test_skin_weight_and_surface_inputs_reject_nan():
    rng = np.random.default_rng(0)
    skeleton, vertices, bones, weights, _ = _skinned_body(rng)
    skin = BodySkinWeights(vertices, bones, weights, skeleton.bone_count)
    with pytest.raises(ValueError, match="NaN"):
        skin.query(np.array([[0.0, np.nan, 0.0]]))
    body_vertices, body_faces = _sphere(0.3, subdivisions=2)
    broken = body_vertices.copy()
    broken[0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        ClothedSurface(broken, body_faces)
    with pytest.raises(ValueError, match="NaN"):
        ClothedSurface(body_vertices, body_faces).signed_distance(np.array([[np.nan, 0.0, 0.0]]))


def test_bench_metrics_on_concentric_spheres():
    from cha_bench.recon.bench import evaluate_mesh, frame_choice
    from cha_core.render import Renderer

    vertices, faces = _sphere(0.3, centre=(0.0, 1.0, 0.0))
    larger, _ = _sphere(0.31, centre=(0.0, 1.0, 0.0))
    truth = ClothedSurface(vertices, faces)
    with Renderer() as renderer:
        same = evaluate_mesh(renderer, vertices, faces, truth, seed=0)
        offset = evaluate_mesh(renderer, larger, faces, truth, seed=0)
        assert evaluate_mesh(renderer, larger, faces, truth, seed=0) == offset
    assert same["p2s_cm"] < 1e-6 and same["chamfer_cm"] < 1e-6 and same["normal"] == 0.0
    # 1 cm larger everywhere; the facets make the distance a little under 1 cm in places
    assert offset["p2s_cm"] == pytest.approx(1.0, abs=0.1) and offset["chamfer_cm"] == pytest.approx(1.0, abs=0.1)
    assert offset["normal"] > 0.0
    assert frame_choice(3, poses=3, views=8) == [0, 8 + 2, 16 + 5]


def test_shipped_weights_load_with_their_recipe():
    from cha_core.recon.model import load_implicit, load_normal_net
    from cha_core.recon.reconstruct import WEIGHTS_DIR

    for name in ("normal_net.pt", "implicit.pt", "implicit_average.pt"):
        path = WEIGHTS_DIR / name
        assert path.stat().st_size < 20e6
        recipe = torch.load(path, map_location="cpu", weights_only=False)["recipe"]
        assert recipe["command"].startswith("cha train recon") and recipe["data_command"].startswith("cha data recon")
    frames = _frames(count=2, size=128)
    frames.normal = load_normal_net(WEIGHTS_DIR / "normal_net.pt").predict(frames)
    points = torch.rand(20, 3) * 0.4 - 0.2
    weights = torch.zeros(20, 3)
    weights[:, 0] = 1.0
    for name, fusion in (("implicit.pt", "attention"), ("implicit_average.pt", "average")):
        model = load_implicit(WEIGHTS_DIR / name)
        assert model.config.fusion == fusion
        with torch.no_grad():
            # the networks have no per-bone parameters: any bone count B fits
            sdf = model(points, weights, points.norm(dim=-1) - 0.1, frames)
        assert torch.isfinite(sdf).all()
    with pytest.raises(ValueError, match="checkpoint"):
        load_implicit(WEIGHTS_DIR / "normal_net.pt")
