"""anny backend: our Skeleton + LBS reproduce anny's own skinning; body avatar; cache CLI."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

from cha_core.avatar.model import load_avatar, save_avatar  # noqa: E402
from cha_core.body.anny_backend import ANNY_TO_CANONICAL, AnnyBody, anny_cache_dir  # noqa: E402
from cha_core.avatar.body_avatar import make_body_avatar  # noqa: E402
from cha_core.body.kinematics import axis_angle_to_matrix, linear_blend_skinning  # noqa: E402


PHENOTYPE = {"gender": 0.3, "age": 0.6, "muscle": 0.5, "weight": 0.7, "height": 0.2, "proportions": 0.5}


@pytest.fixture(scope="module")
def body():
    return AnnyBody()


def anny_reference(body, phenotype, count, seed):
    """anny's own skinned output for random poses, and the same poses as rest-frame bone rotations."""
    generator = torch.Generator().manual_seed(seed)
    axis_angles = 0.4 * torch.randn(count, len(body.bone_names), 3, generator=generator, dtype=torch.float64)
    deltas = torch.eye(4, dtype=torch.float64).repeat(count, len(body.bone_names), 1, 1)
    deltas[..., :3, :3] = axis_angle_to_matrix(axis_angles)
    shape = body.shape_tensor(phenotype)
    output = body.model(pose_parameters=deltas, phenotype_kwargs=shape)
    posed, rest = output["bone_poses"], output["rest_bone_poses"].expand(count, -1, -1, -1)
    parents = torch.as_tensor(body.bone_parents[1:])
    posed_relative = torch.linalg.inv(posed[:, parents]) @ posed[:, 1:]
    rest_relative = torch.linalg.inv(rest[:, parents]) @ rest[:, 1:]
    rotations = torch.zeros(count, len(body.bone_names), 3, 3, dtype=torch.float64)
    rotations[:, 1:] = rest_relative[..., :3, :3].transpose(-1, -2) @ posed_relative[..., :3, :3]
    to_canonical = torch.as_tensor(ANNY_TO_CANONICAL)
    root_rest = body.rest_state(shape)[1][:, 0]
    rotations[:, 0] = root_rest[:, :3, :3].transpose(-1, -2) @ to_canonical @ posed[:, 0, :3, :3]
    origin = rest[:, 0, :3, 3]
    translation = (posed[:, 0, :3, 3] - origin) @ to_canonical.T
    expected = (output["vertices"] - origin[:, None]) @ to_canonical.T
    return rotations, translation, expected


def test_forward_reproduces_anny_skinning(body):
    rotations, translation, expected = anny_reference(body, PHENOTYPE, count=3, seed=0)
    output = body.forward(PHENOTYPE, rotations, translation)
    error = (output.vertices - expected).norm(dim=-1).max().item()
    assert error < 1e-3, f"max vertex error {error * 1000:.3f} mm"
    assert output.vertices.shape == (3, 13718, 3) and output.joints.shape == (3, 104, 3)


def test_skeleton_lbs_path_reproduces_anny(body):
    """The per-frame path (Skeleton stored in the avatar + float32 LBS) matches anny too."""
    rotations, translation, expected = anny_reference(body, PHENOTYPE, count=2, seed=1)
    skeleton = body.skeleton(PHENOTYPE)
    bones, weights = body.skin_weights()
    assert bones.shape == weights.shape == (13718, 8)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    posed = skeleton.forward(rotations.float(), translation.float())
    vertices = linear_blend_skinning(body.rest_vertices(PHENOTYPE)[0].float(), torch.as_tensor(bones),
                                     torch.as_tensor(weights), skeleton.skinning_matrices(posed))
    error = (vertices.double() - expected).norm(dim=-1).max().item()
    assert error < 1e-3, f"max vertex error {error * 1000:.3f} mm"


def test_identity_pose_is_rest_and_canonical_frame(body):
    rest = body.rest_vertices(None)[0]
    identity = torch.eye(3, dtype=torch.float64).repeat(1, len(body.bone_names), 1, 1)
    output = body.forward(None, identity)
    assert (output.vertices[0] - rest).abs().max().item() < 1e-9
    skeleton = body.skeleton()
    heads = {name: skeleton.rest_transforms[skeleton.index(name), :3, 3] for name in skeleton.names}
    np.testing.assert_allclose(heads["root"], 0.0, atol=1e-12)
    assert heads["head"][1] > 0.5 and heads["foot.L"][1] < -0.7          # y up
    assert heads["upperleg01.L"][0] > 0.05 > -0.05 > heads["upperleg01.R"][0]  # x = body's left
    assert heads["eye.L"][2] > heads["head"][2] + 0.03                   # z forward


def test_batched_phenotypes_and_gradients(body):
    shape = torch.tensor([[0.5, 0.5, 0.5, 0.5, 0.1, 0.5], [0.5, 0.5, 0.5, 0.5, 0.9, 0.5]],
                         dtype=torch.float64, requires_grad=True)
    axis_angles = torch.zeros(2, len(body.bone_names), 3, dtype=torch.float64, requires_grad=True)
    output = body.forward(shape, axis_angle_to_matrix(axis_angles))
    heights = output.vertices[..., 1].amax(1) - output.vertices[..., 1].amin(1)
    assert heights[1] - heights[0] > 0.15
    (heights.sum() + output.vertices[:, :, 2].mean()).backward()
    assert shape.grad[:, 4].abs().min() > 0.1
    assert torch.isfinite(axis_angles.grad).all() and axis_angles.grad.abs().sum() > 0


def test_body_avatar_round_trip(body, tmp_path):
    avatar = make_body_avatar(PHENOTYPE, "demo", body=body)
    assert avatar.canonical_pose == "a-pose" and avatar.body_model == "anny"
    assert avatar.shape_names == body.shape_names
    np.testing.assert_allclose(avatar.shape_values, [PHENOTYPE[name] for name in body.shape_names], atol=1e-6)
    normals = avatar.body.normals
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    chest = np.argmax(avatar.body.vertices[:, 2])  # most forward vertex faces forward
    assert normals[chest, 2] > 0.5
    loaded = load_avatar(save_avatar(avatar, tmp_path / "demo.npz"))
    np.testing.assert_allclose(loaded.body.vertices, avatar.body.vertices)
    np.testing.assert_allclose(loaded.skeleton.rest_transforms, avatar.skeleton.rest_transforms)
    assert loaded.skeleton.names == avatar.skeleton.names


def test_rejects_bad_phenotype(body):
    with pytest.raises(ValueError, match="unknown phenotype"):
        body.shape_tensor({"stature": 0.5})
    with pytest.raises(ValueError, match="rotations must be"):
        body.forward(None, torch.eye(3).repeat(1, 5, 1, 1))


def test_build_cache_leaves_a_present_cache_alone(body):
    cache = anny_cache_dir()  # built by the `body` fixture if it was not there
    cache_files = {path: path.stat().st_mtime_ns for path in cache.rglob("*") if path.is_file()}
    result = subprocess.run([sys.executable, "-c", "from cha_core.body.anny_backend import build_cache; build_cache()"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert result.returncode == 0, result.stderr
    assert "anny cache present" in result.stdout and "anny ready: 104 bones" in result.stdout
    assert cache_files and {path: path.stat().st_mtime_ns for path in cache.rglob("*") if path.is_file()} == cache_files
