"""`cha bench recon` helpers: grid choice, sparse LBS posing back, keyframe choice, the normal
cache, the samba meshes and the body fit that stands in for their missing body model."""

import numpy as np
import pytest
import torch


from cha_core.body.anny_backend import AnnyBody
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.body.kinematics import axis_angle_to_matrix
from cha_core.data.subjects import a_pose_params
from cha_bench.recon.bench import NormalCache, coarse_for, frame_choice, pose_sparse
from cha_bench.recon.samba import (FitConfig, PoseModel, area_sample, fit_pose, keyframe_choice,
                                   load_samba, lowered_arms, pool_frames, robust_distance, samba_frames,
                                   scan_labels)
from cha_core.recon.frames import KeyframeBatch
from cha_core.recon.model import NormalNet, NormalNetConfig
from cha_core.recon.surface import ExtractionConfig
from cha_core.render import CLASS_IDS, vertex_normals

def test_coarse_grid_of_each_sweep_resolution_is_valid():
    assert [coarse_for(r) for r in (64, 128, 256, 384, 16, 96)] == [32, 32, 32, 48, 16, 48]
    for resolution in (64, 128, 256, 384):
        ExtractionConfig(resolution=resolution, coarse=coarse_for(resolution)).validate()
    with pytest.raises(ValueError):
        coarse_for(2)


def test_pose_sparse_matches_dense_blend_and_rigid_motion():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(50, 3))
    rotations = axis_angle_to_matrix(torch.tensor(rng.normal(0, 0.7, (4, 3)))).numpy()
    skinning = np.repeat(np.eye(4)[None], 4, axis=0)
    skinning[:, :3, :3], skinning[:, :3, 3] = rotations, rng.normal(size=(4, 3))
    bones = rng.integers(0, 4, (50, 2))
    weights = rng.dirichlet([1.0, 1.0], 50)
    dense = np.zeros((50, 4))
    np.add.at(dense, (np.arange(50)[:, None], bones), weights)
    blended = np.einsum("nb,bij->nij", dense, skinning)
    expected = np.einsum("nij,nj->ni", blended[:, :3, :3], vertices) + blended[:, :3, 3]
    np.testing.assert_allclose(pose_sparse(vertices, bones, weights, skinning), expected, atol=1e-12)
    rigid = pose_sparse(vertices, np.zeros((50, 1), int), np.ones((50, 1)), skinning)
    np.testing.assert_allclose(rigid, vertices @ rotations[0].T + skinning[0, :3, 3], atol=1e-12)
    with pytest.raises(ValueError):
        pose_sparse(vertices, bones[:, :1], weights, skinning)


def test_keyframe_choices_spread_poses_and_views():
    assert keyframe_choice(1, 7, 8) == [(0, 0)]
    seven = keyframe_choice(7, 7, 8)
    assert [pose for pose, _ in seven] == list(range(7)) and len({view for _, view in seven}) == 7
    three = keyframe_choice(3, 7, 8)
    assert three == [(0, 0), (2, 2), (4, 5)]
    with pytest.raises(ValueError):
        keyframe_choice(8, 7, 8)
    assert frame_choice(7, 2, 8) == [0, 9, 2, 11, 4, 13, 6]
    assert pool_frames(list(range(0, 175, 5)), 7) == [0, 25, 50, 75, 100, 125, 150]
    with pytest.raises(ValueError):
        pool_frames([0, 5], 3)


def test_robust_distance_is_quadratic_near_zero_and_saturates():
    distance = torch.tensor([0.0, 0.001, 0.03, 3.0])
    rho = robust_distance(distance, 0.03)
    assert rho[0] == 0.0 and abs(float(rho[1]) - (0.001 / 0.03) ** 2) < 1e-3 * (0.001 / 0.03) ** 2 + 1e-6
    assert abs(float(rho[2]) - 0.5) < 1e-6 and 0.999 < float(rho[3]) < 1.0


def test_normal_cache_predicts_once_per_keyframe_set():
    torch.manual_seed(0)
    net = NormalNet(NormalNetConfig(width=4, levels=1)).eval()

    def frames(seed: int) -> KeyframeBatch:
        generator = torch.Generator().manual_seed(seed)
        return KeyframeBatch(rgb=torch.rand(2, 3, 16, 16, generator=generator),
                             body_normal=torch.rand(2, 3, 16, 16, generator=generator),
                             body_depth=torch.rand(2, 1, 16, 16, generator=generator),
                             intrinsics=torch.eye(3).repeat(2, 1, 1), rotation=torch.eye(3).repeat(2, 1, 1),
                             translation=torch.zeros(2, 3), skinning=torch.eye(4).repeat(2, 1, 1, 1),
                             body_centre=torch.zeros(2, 3))

    cache = NormalCache(net)
    first, again, other = frames(0), frames(0), frames(1)
    seconds = cache.fill(("s", (0, 1)), first)
    assert cache.fill(("s", (0, 1)), again) == seconds and again.normal is first.normal
    cache.fill(("s", (2, 3)), other)
    assert cache.predictions == 2 and not torch.equal(other.normal, first.normal)
    with torch.no_grad():
        torch.testing.assert_close(first.normal, net.predict(frames(0)))


def test_area_sample_prefers_vertices_of_large_triangles():
    big = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tiny = np.array([[5.0, 0.0, 0.0], [5.001, 0.0, 0.0], [5.0, 0.001, 0.0]])
    vertices, faces = np.concatenate([big, tiny]), np.array([[0, 1, 2], [3, 4, 5]])
    counts = np.zeros(6)
    for seed in range(40):
        counts[area_sample(vertices, faces, 2, np.random.default_rng(seed))] += 1
    assert counts[:3].sum() == 80
    assert len(area_sample(vertices, faces, 10, np.random.default_rng(0))) == 6


def test_scan_labels_split_dress_from_skin_by_the_gap_to_the_body():
    body = np.zeros((1, 3))
    scan = np.array([[0.01, 0.0, 0.0], [0.05, 0.0, 0.0]])
    assert scan_labels(scan, body, 0.02).tolist() == [CLASS_IDS["skin"], CLASS_IDS["dress"]]


def test_samba_frames_and_meshes_load_from_a_directory_in_file_order(tmp_path):
    """The loader reads mesh_NNNN.obj files as written (no merging or reordering): here two
    icospheres standing in for the samba meshes, which only the benchmark reads from ../shared."""
    import trimesh

    spheres = {frame: trimesh.creation.icosphere(subdivisions=2, radius=0.5 + 0.1 * index)
               for index, frame in enumerate((10, 0, 5))}
    for frame, sphere in spheres.items():
        sphere.export(tmp_path / f"mesh_{frame:04d}.obj")
    (tmp_path / "notes.txt").write_text("not a mesh")
    assert samba_frames(tmp_path) == [0, 5, 10]
    for frame, sphere in spheres.items():
        vertices, faces = load_samba(frame, tmp_path)
        assert vertices.dtype == np.float64 and faces.dtype == np.int64
        np.testing.assert_allclose(vertices, sphere.vertices, atol=1e-6)
        np.testing.assert_array_equal(faces, sphere.faces)
    assert samba_frames(tmp_path / "absent") == []


def test_body_fit_recovers_a_posed_body_from_a_turned_start(one_torch_thread):
    avatar = make_body_avatar(None, "fit_test", AnnyBody())
    vertices, faces = avatar.body.vertices, avatar.body.faces
    rest_pose = np.asarray(a_pose_params().body_pose, np.float64)
    model = PoseModel(avatar, area_sample(vertices, faces, 500, np.random.default_rng(0)), rest_pose=rest_pose)
    scan_model = PoseModel(avatar, rest_pose=rest_pose)
    truth = (np.array([0.0, 0.8, 0.0]), lowered_arms(rest_pose, 0.3), np.array([0.3, 1.0, -0.1]))
    with torch.no_grad():
        scan = scan_model.posed(*(torch.from_numpy(v) for v in truth)).numpy()
    normals = vertex_normals(scan, faces).astype(np.float64)
    start = (np.array([0.0, 0.4, 0.0]), rest_pose, truth[2] + np.array([0.05, 0.0, 0.05]))
    _, fitted = fit_pose(model, scan, normals, start, 150, FitConfig(scan_points=1000), np.random.default_rng(0))

    surface = area_sample(vertices, faces, 3000, np.random.default_rng(1))

    def vertex_error(parameters) -> float:
        """Mean vertex error over the surface (area-drawn vertices: the fingers do not dominate)."""
        with torch.no_grad():
            posed = scan_model.posed(*(torch.from_numpy(np.asarray(v, np.float64)) for v in parameters)).numpy()
        return float(np.linalg.norm(posed[surface] - scan[surface], axis=1).mean())

    # the body pose may share the root turn with the spine, so the check is on the vertices
    assert vertex_error(start) > 0.08
    assert vertex_error(fitted) < 0.015, vertex_error(fitted)
