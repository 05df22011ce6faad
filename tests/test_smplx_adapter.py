"""SMPL-X -> anny adapter: poses in SMPL-X convention give the expected joint positions."""
import numpy as np
import pytest
import torch

from cha_core.avatar.model import load_avatar, save_avatar
from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix
from cha_core.body.smplx_adapter import (SmplxAdapter, SmplxPoseBatch, smplx_joint_positions,
                                         smplx_to_bone_rotations)
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS, SMPLX_BODY_PARENTS

J = {name: index for index, name in enumerate(SMPLX_BODY_JOINTS)}


@pytest.fixture(scope="module")
def skeleton(tmp_path_factory):
    """The skeleton as the body driver sees it: read back from an avatar file."""
    from cha_core.avatar.body_avatar import make_body_avatar

    avatar = make_body_avatar({"height": 0.7, "weight": 0.4}, "adapter-test")
    return load_avatar(save_avatar(avatar, tmp_path_factory.mktemp("avatar") / "a.npz")).skeleton


def pose(count=1, **joints):
    body = torch.zeros(count, 21, 3, dtype=torch.float64)
    orient = torch.zeros(count, 3, dtype=torch.float64)
    for name, value in joints.items():
        target = orient if name == "pelvis" else body[:, J[name] - 1]
        target[:] = torch.as_tensor(value, dtype=torch.float64)
    return orient, body


def positions(skeleton, orient, body, transl=None):
    return smplx_joint_positions(skeleton, orient, body, transl=transl).numpy()


def smplx_forward_kinematics(rest, orient, body, transl):
    """SMPL-X's FK applied to the T-pose joints `rest` (22, 3): p_j = p_parent + Rw_parent (J_j - J_parent)."""
    local = axis_angle_to_matrix(torch.cat([orient[:, None], body], dim=1)).numpy()
    world = np.zeros_like(local)
    out = np.zeros((len(orient), 22, 3))
    for joint, parent in enumerate(SMPLX_BODY_PARENTS):
        if parent < 0:
            world[:, joint] = local[:, joint]
            out[:, joint] = rest[joint] + transl
        else:
            world[:, joint] = world[:, parent] @ local[:, joint]
            out[:, joint] = out[:, parent] + np.einsum("nij,j->ni", world[:, parent], rest[joint] - rest[parent])
    return out


def test_zero_pose_is_t_pose(skeleton):
    p = positions(skeleton, *pose())[0]
    for side, sign in (("left", 1), ("right", -1)):
        shoulder, elbow, wrist = (p[J[f"{side}_{name}"]] for name in ("shoulder", "elbow", "wrist"))
        for point in (elbow, wrist):
            np.testing.assert_allclose(point[1:], shoulder[1:], atol=1e-4)  # same height and depth (0.1 mm)
        assert sign * (elbow[0] - shoulder[0]) > 0.2 and sign * (wrist[0] - elbow[0]) > 0.18
        # The legs keep anny's rest attitude: knee below hip, ankle below knee.
        hip, knee, ankle = (p[J[f"{side}_{name}"]] for name in ("hip", "knee", "ankle"))
        assert hip[1] - knee[1] > 0.35 and knee[1] - ankle[1] > 0.35
    rest_heads = skeleton.rest_transforms[:, :3, 3]
    np.testing.assert_allclose(p[J["left_knee"]], rest_heads[skeleton.index("lowerleg01.L")], atol=1e-6)
    np.testing.assert_allclose(p[J["pelvis"]], 0.0, atol=1e-9)


def test_elbow_bend_points_forearm_forward(skeleton):
    t_pose = positions(skeleton, *pose())[0]
    bent = positions(skeleton, *pose(left_elbow=[0, -np.pi / 2, 0], right_elbow=[0, np.pi / 2, 0]))[0]
    for side in ("left", "right"):
        forearm = np.linalg.norm(t_pose[J[f"{side}_wrist"]] - t_pose[J[f"{side}_elbow"]])
        np.testing.assert_allclose(bent[J[f"{side}_elbow"]], t_pose[J[f"{side}_elbow"]], atol=1e-6)
        np.testing.assert_allclose(bent[J[f"{side}_wrist"]] - bent[J[f"{side}_elbow"]], [0, 0, forearm], atol=1e-4)


def test_a_pose_lowers_arms_by_45_degrees(skeleton):
    t_pose = positions(skeleton, *pose())[0]
    a_pose = positions(skeleton, *pose(left_shoulder=[0, 0, -np.pi / 4], right_shoulder=[0, 0, np.pi / 4]))[0]
    for side, sign in (("left", 1), ("right", -1)):
        shoulder = t_pose[J[f"{side}_shoulder"]]
        arm = np.linalg.norm(t_pose[J[f"{side}_wrist"]] - shoulder)
        expected = shoulder + arm * np.array([sign * np.sqrt(0.5), -np.sqrt(0.5), 0.0])
        np.testing.assert_allclose(a_pose[J[f"{side}_wrist"]], expected, atol=1e-4)


def test_squat(skeleton):
    squat = dict(left_hip=[-np.pi / 2, 0, 0], right_hip=[-np.pi / 2, 0, 0],
                 left_knee=[np.pi / 2, 0, 0], right_knee=[np.pi / 2, 0, 0])
    transl = torch.tensor([[0.1, -0.4, 2.0]], dtype=torch.float64)
    t_pose = positions(skeleton, *pose())[0]
    p = positions(skeleton, *pose(**squat), transl=transl)[0]
    np.testing.assert_allclose(p[J["pelvis"]], transl[0].numpy(), atol=1e-9)
    for side in ("left", "right"):
        hip, knee, ankle = (p[J[f"{side}_{name}"]] for name in ("hip", "knee", "ankle"))
        thigh = t_pose[J[f"{side}_knee"]] - t_pose[J[f"{side}_hip"]]
        shin = t_pose[J[f"{side}_ankle"]] - t_pose[J[f"{side}_knee"]]
        # Thigh rotated -90 deg about x: forward (+z), horizontal; the shin hangs as in the T-pose.
        np.testing.assert_allclose(knee - hip, [thigh[0], thigh[2], -thigh[1]], atol=1e-5)
        np.testing.assert_allclose(ankle - knee, shin, atol=1e-5)
        assert knee[2] - hip[2] > 0.35


def test_random_poses_follow_smplx_kinematics(skeleton):
    generator = torch.Generator().manual_seed(3)
    count = 16
    orient = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    body = 0.5 * torch.randn(count, 21, 3, generator=generator, dtype=torch.float64)
    transl = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    rest = positions(skeleton, *pose())[0]
    error = np.linalg.norm(positions(skeleton, orient, body, transl)
                           - smplx_forward_kinematics(rest, orient, body, transl.numpy()), axis=-1)
    assert error.max() < 1e-4, f"max joint error {error.max() * 1000:.4f} mm"


def test_unmapped_bones_keep_identity_and_shapes(skeleton):
    orient, body = pose(count=2, left_elbow=[0.3, -1.0, 0.2], spine2=[0.2, 0.1, 0.0])
    rotations, translation = smplx_to_bone_rotations(skeleton, orient, body)
    assert rotations.shape == (2, skeleton.bone_count, 3, 3) and translation.shape == (2, 3)
    eye = torch.eye(3, dtype=torch.float64)
    for bone in ("upperleg02.L", "spine05", "spine04", "neck02", "clavicle.L", "pelvis.R", "metacarpal2.L", "toe2-2.R"):
        torch.testing.assert_close(rotations[:, skeleton.index(bone)], eye.expand(2, 3, 3), atol=1e-9, rtol=0)
    det = torch.linalg.det(rotations)
    torch.testing.assert_close(det, torch.ones_like(det), atol=1e-9, rtol=0)


def test_hand_and_eye_poses_move_their_bones(skeleton):
    orient, body = pose()
    curl = torch.zeros(1, 15, 3, dtype=torch.float64)
    curl[:, 3:6, 2] = 0.8  # middle finger of the SMPL-X hand order (index, middle, pinky, ring, thumb)
    adapter = SmplxAdapter(skeleton)
    rotations, _ = adapter.bone_rotations(SmplxPoseBatch(orient, body, left_hand_pose=curl,
                                                         leye_pose=torch.tensor([[0.0, 0.3, 0.0]])))
    angle = lambda bone: torch.arccos(((rotations[0, skeleton.index(bone)].trace() - 1) / 2).clamp(-1, 1))
    for bone in ("finger3-1.L", "finger3-2.L", "finger3-3.L"):
        assert abs(angle(bone) - 0.8) < 1e-6
    assert abs(angle("eye.L") - 0.3) < 1e-6 and angle("finger2-1.L") < 1e-6 and angle("finger3-1.R") < 1e-6


def test_gradients_flow_to_smplx_parameters(skeleton):
    orient, body = pose()
    body.requires_grad_(True)
    p = smplx_joint_positions(skeleton, orient, body)
    p[:, J["left_wrist"], 2].sum().backward()
    assert body.grad[0, J["left_elbow"] - 1].abs().sum() > 0.1


def test_rejects_non_anny_skeleton_and_bad_shapes(skeleton):
    other = Skeleton(["a", "b"], np.array([-1, 0]), np.repeat(np.eye(4)[None], 2, axis=0))
    with pytest.raises(ValueError, match="not an anny skeleton"):
        SmplxAdapter(other)
    with pytest.raises(ValueError, match="body_pose must be"):
        smplx_to_bone_rotations(skeleton, torch.zeros(1, 3), torch.zeros(1, 20, 3))
