"""Optional SMPL-X backend: loading path with a small generated model file in SMPL-X's npz layout."""
import numpy as np
import pytest
import torch

pytest.importorskip("smplx")

from cha_core.body.kinematics import axis_angle_to_matrix, linear_blend_skinning  # noqa: E402
from cha_core.body.smplx_backend import SMPLX_JOINT_COUNT, SmplxBody  # noqa: E402
from cha_core.body.smplx_layout import SMPLX_BODY_PARENTS  # noqa: E402


def smplx_parents():
    parents = list(SMPLX_BODY_PARENTS) + [15, 15, 15]  # jaw, left eye, right eye
    for wrist in (20, 21):
        for _ in range(5):
            parents += [wrist, len(parents), len(parents) + 1]
    return np.array(parents)


@pytest.fixture()
def model_file(tmp_path):
    rng = np.random.default_rng(0)
    vertices = 80
    joints = rng.normal(scale=0.3, size=(SMPLX_JOINT_COUNT, 3))
    template = joints[rng.integers(0, SMPLX_JOINT_COUNT, vertices)] + rng.normal(scale=0.02, size=(vertices, 3))
    regressor = rng.random((SMPLX_JOINT_COUNT, vertices))
    weights = rng.random((vertices, SMPLX_JOINT_COUNT)) ** 8
    kintree = np.stack([smplx_parents(), np.arange(SMPLX_JOINT_COUNT)]).astype(np.int64)
    kintree[0, 0] = 2 ** 32 - 1  # SMPL-X files store the root's parent as uint32 -1
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(path, v_template=template, f=rng.integers(0, vertices, (120, 3)),
             shapedirs=rng.normal(scale=0.01, size=(vertices, 3, 20)), posedirs=np.zeros((vertices, 3, 486)),
             J_regressor=regressor / regressor.sum(1, keepdims=True),
             weights=weights / weights.sum(1, keepdims=True), kintree_table=kintree,
             hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
             hands_meanl=np.zeros(45), hands_meanr=np.zeros(45),
             lmk_faces_idx=np.zeros(51, np.int64), lmk_bary_coords=np.full((51, 3), 1 / 3))
    return path


def test_loads_user_model_file(model_file):
    body = SmplxBody(model_file, num_betas=10, skin_influences=4)
    assert body.bone_names[:3] == ["pelvis", "left_hip", "right_hip"] and len(body.bone_names) == 55
    assert body.shape_names[0] == "beta_0" and len(body.shape_names) == 10
    np.testing.assert_array_equal(body.skeleton().parents, smplx_parents() * (np.arange(55) > 0) - (np.arange(55) == 0))
    bones, weights = body.skin_weights()
    assert bones.shape == (80, 4)
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-5)


def test_forward_matches_skeleton_lbs(model_file):
    """With zero pose correctives, SMPL-X's LBS equals our Skeleton FK + dense LBS (K = 55)."""
    body = SmplxBody(model_file, skin_influences=55)
    generator = torch.Generator().manual_seed(0)
    betas = torch.randn(1, 10, generator=generator, dtype=torch.float64)
    rotations = axis_angle_to_matrix(0.4 * torch.randn(2, 55, 3, generator=generator, dtype=torch.float64))
    translation = torch.tensor([[0.0, 0.1, 1.0], [0.5, 0.0, 0.0]], dtype=torch.float64)
    output = body.forward(betas, rotations, translation)
    skeleton = body.skeleton(betas[0])
    posed = skeleton.forward(rotations, translation)
    torch.testing.assert_close(posed, output.bone_transforms, atol=1e-9, rtol=0)
    bones, weights = body.skin_weights()
    vertices = linear_blend_skinning(body.rest_vertices(betas)[0], torch.as_tensor(bones),
                                     torch.as_tensor(weights, dtype=torch.float64),
                                     skeleton.skinning_matrices(posed))
    assert (vertices - output.vertices).abs().max() < 1e-5
    zero = body.forward(betas, torch.eye(3, dtype=torch.float64).repeat(1, 55, 1, 1))
    torch.testing.assert_close(zero.vertices, body.rest_vertices(betas), atol=1e-6, rtol=0)


def test_missing_model_file_says_where_to_get_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="SMPL-X data is not shipped"):
        SmplxBody(tmp_path / "absent.npz")
