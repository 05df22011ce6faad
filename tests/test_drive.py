"""cha_core.drive: posing an avatar frame by frame (no ROS)."""
from __future__ import annotations


import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from cha_core.avatar import MeshData
from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix, linear_blend_skinning
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS, SmplxParams
from cha_core.drive.mesh_ops import VertexNormals, face_subset, triangle_soup
from cha_core.drive.poser import AvatarPoser, AvatarSkinner
from helpers import ELBOW, cylinder, make_arm_avatar, tight_top

def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture
def arm():
    return make_arm_avatar()


def test_identity_rotations_return_the_rest_mesh_shifted_by_the_translation(arm):
    poser = AvatarSkinner(arm)
    translation = np.array([0.1, -0.2, 1.5], np.float32)
    body, garments = poser.skin(np.tile(np.eye(3), (3, 1, 1)), translation)
    assert body.dtype == np.float32 and body.shape == arm.body.vertices.shape
    np.testing.assert_allclose(body, arm.body.vertices + translation, atol=1e-6)
    assert len(garments) == 1
    np.testing.assert_allclose(garments[0], arm.garments[0].mesh.vertices + translation, atol=1e-6)
    assert poser.vertex_counts == [len(arm.body.vertices), len(arm.garments[0].mesh.vertices)]


def test_elbow_bend_moves_only_forearm_and_hand_vertices(arm):
    poser = AvatarSkinner(arm)
    rotations = np.tile(np.eye(3), (3, 1, 1))
    rotations[1] = _rotation_z(np.pi / 2)
    body, _ = poser.skin(rotations)
    rest = arm.body.vertices
    on_forearm_or_hand = np.isin(arm.body.skin_bones, [1, 2]) & (arm.body.skin_weights > 0)
    unaffected = ~on_forearm_or_hand.any(axis=1)
    assert unaffected.sum() > 50
    np.testing.assert_allclose(body[unaffected], rest[unaffected], atol=1e-6)
    # Vertices skinned to the hand only turn rigidly by 90° about the elbow.
    hand_only = (arm.body.skin_bones[:, 0] == 2) & (arm.body.skin_weights[:, 0] == 1.0) | \
                (arm.body.skin_bones[:, 1] == 2) & (arm.body.skin_weights[:, 1] == 1.0)
    assert hand_only.sum() > 20
    elbow = np.array([ELBOW, 0.0, 0.0])
    expected = (rest[hand_only] - elbow) @ _rotation_z(np.pi / 2).T + elbow
    np.testing.assert_allclose(body[hand_only], expected, atol=1e-5)
    tip = np.argmax(rest[:, 0])
    assert np.linalg.norm(body[tip] - rest[tip]) > 0.5


def test_garments_follow_the_body(arm):
    poser = AvatarSkinner(arm)
    rotations = np.stack([_rotation_z(0.4), _rotation_z(1.2), _rotation_z(-0.3)])
    translation = np.array([0.0, 1.0, 0.0], np.float32)
    body, (sleeve,) = poser.skin(rotations, translation)
    rest_body, rest_sleeve = arm.body.vertices, arm.garments[0].mesh.vertices
    # Each sleeve vertex keeps its distance to the closest body vertex under the rest pose.
    nearest = np.argmin(np.linalg.norm(rest_sleeve[:, None] - rest_body[None], axis=2), axis=1)
    rest_gap = np.linalg.norm(rest_sleeve - rest_body[nearest], axis=1)
    posed_gap = np.linalg.norm(sleeve - body[nearest], axis=1)
    rigid = arm.garments[0].mesh.skin_weights.max(axis=1) == 1.0
    np.testing.assert_allclose(posed_gap[rigid], rest_gap[rigid], atol=1e-5)
    assert np.all(posed_gap < 0.03)
    assert np.linalg.norm(sleeve.mean(0) - rest_sleeve.mean(0)) > 0.9


def test_poser_rejects_unskinned_garments_and_batches(arm):
    arm.garments[0].mesh.skin_bones = None
    arm.garments[0].mesh.skin_weights = None
    with pytest.raises(ValueError, match="no skin weights"):
        AvatarSkinner(arm)
    poser = AvatarSkinner(make_arm_avatar())
    with pytest.raises(ValueError, match="one frame at a time"):
        poser.skin(torch.eye(3).expand(2, 3, 3, 3))


def test_vertex_normals_of_a_tube_point_outwards():
    vertices, faces = cylinder(0.0, 1.0, 0.5, rings=6, segments=16)
    normals = VertexNormals(faces, len(vertices))(vertices)
    radial = vertices[:, 1:] / np.linalg.norm(vertices[:, 1:], axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    inner = (vertices[:, 0] > 0.1) & (vertices[:, 0] < 0.9)  # away from the open rims
    np.testing.assert_allclose(normals[inner, 1:], radial[inner], atol=1e-5)
    np.testing.assert_allclose(normals[inner, 0], 0.0, atol=1e-5)
    isolated = VertexNormals(faces, len(vertices) + 1)(np.vstack([vertices, [[5.0, 5.0, 5.0]]]))
    np.testing.assert_array_equal(isolated[-1], 0.0)


def test_face_subset_keeps_the_budget_in_proportion():
    subsets = face_subset([27420, 5000, 100], 6000)
    counts = [len(s) for s in subsets]
    assert sum(counts) <= 6000 and sum(counts) >= 5990
    assert counts[0] > counts[1] > counts[2] >= 1
    assert abs(counts[0] / counts[1] - 27420 / 5000) < 0.1
    for subset, total in zip(subsets, [27420, 5000, 100]):
        assert np.all(np.diff(subset) > 0) and subset[0] == 0 and subset[-1] == total - 1
    assert [len(s) for s in face_subset([10, 20], 100)] == [10, 20]
    with pytest.raises(ValueError):
        face_subset([10], 0)


def test_triangle_soup_gathers_corners_in_order():
    vertices = np.arange(12, dtype=np.float32).reshape(4, 3)
    soup = triangle_soup([(vertices, np.array([[0, 1, 2]])), (vertices[::-1], np.array([[3, 2, 1]]))])
    np.testing.assert_array_equal(soup, np.vstack([vertices[[0, 1, 2]], vertices[[0, 1, 2]]]))


# --- the anny body avatar driven by SMPL-X parameters ------------------------------

@pytest.fixture(scope="module")
def body_avatar():
    from cha_core.avatar.body_avatar import make_body_avatar

    avatar = make_body_avatar(None, "test-body")
    avatar.garments.append(tight_top(avatar))
    return avatar


def _descendants(skeleton: Skeleton, name: str) -> np.ndarray:
    inside = np.zeros(skeleton.bone_count, bool)
    inside[skeleton.index(name)] = True
    for bone, parent in enumerate(skeleton.parents):
        if parent >= 0 and inside[parent]:
            inside[bone] = True
    return np.flatnonzero(inside)


def _weight_on(mesh: MeshData, bones: np.ndarray) -> np.ndarray:
    return (mesh.skin_weights * np.isin(mesh.skin_bones, bones)).sum(axis=1)


def test_zero_pose_is_the_t_pose_shifted_by_transl(body_avatar):
    poser = AvatarPoser(body_avatar)
    body, garments = poser.pose(SmplxParams())
    skeleton, mesh = body_avatar.skeleton, body_avatar.body
    for side, sign in (("L", 1.0), ("R", -1.0)):
        upper = _weight_on(mesh, [skeleton.index(f"upperarm0{i}.{side}") for i in (1, 2)]) > 0.8
        hand = _weight_on(mesh, _descendants(skeleton, f"wrist.{side}")) > 0.9
        assert upper.sum() > 100 and hand.sum() > 100
        arm = body[hand].mean(0) - body[upper].mean(0)
        rest_arm = mesh.vertices[hand].mean(0) - mesh.vertices[upper].mean(0)
        # The canonical mesh is anny's A-pose (arms well below horizontal); SMPL-X zero is a T-pose.
        assert rest_arm[1] / np.linalg.norm(rest_arm) < -0.5
        assert arm[0] * sign / np.linalg.norm(arm) > 0.97
    shifted = SmplxParams(transl=np.array([0.3, 0.1, 2.0], np.float32))
    moved, moved_garments = poser.pose(shifted)
    np.testing.assert_allclose(moved - body, np.broadcast_to(shifted.transl, body.shape), atol=1e-5)
    np.testing.assert_allclose(moved_garments[0] - garments[0],
                               np.broadcast_to(shifted.transl, garments[0].shape), atol=1e-5)


def test_elbow_bend_moves_only_forearm_and_hand(body_avatar):
    poser = AvatarPoser(body_avatar)
    straight, _ = poser.pose(SmplxParams())
    bent_params = SmplxParams()
    bent_params.body_pose[SMPLX_BODY_JOINTS.index("left_elbow") - 1] = (0.0, np.pi / 2, 0.0)
    bent, _ = poser.pose(bent_params)
    forearm = _weight_on(body_avatar.body, _descendants(body_avatar.skeleton, "lowerarm01.L"))
    moved = np.linalg.norm(bent - straight, axis=1)
    assert np.all(moved[forearm == 0] < 1e-5)
    assert (forearm == 0).sum() > 10_000
    hand = forearm > 0.999
    assert np.median(moved[hand]) > 0.15
    assert moved.max() > 0.3


def test_garment_follows_the_posed_body(body_avatar):
    poser = AvatarPoser(body_avatar)
    params = SmplxParams(global_orient=np.array([0.0, 1.0, 0.0], np.float32),
                         transl=np.array([0.0, 0.0, 3.0], np.float32))
    params.body_pose[2] = (0.3, 0.0, 0.2)     # spine1
    params.body_pose[5] = (0.2, 0.4, 0.0)     # spine2
    body, (top,) = poser.pose(params)
    top_mesh = body_avatar.garments[0].mesh
    rest_index = cKDTree(body_avatar.body.vertices).query(top_mesh.vertices)[1]
    gap = np.linalg.norm(top - body[rest_index], axis=1)
    assert np.all(np.isfinite(top)) and top.dtype == np.float32
    np.testing.assert_allclose(np.median(gap), 0.01, atol=0.002)
    assert np.percentile(gap, 99) < 0.015 and gap.max() < 0.04
    assert np.linalg.norm(top.mean(0) - top_mesh.vertices.mean(0)) > 2.5


def test_sparse_skinning_matches_the_reference_lbs(body_avatar):
    skeleton = body_avatar.skeleton
    generator = torch.Generator().manual_seed(3)
    rotations = axis_angle_to_matrix(0.4 * torch.randn(1, skeleton.bone_count, 3, generator=generator))
    translation = torch.tensor([[0.1, 0.2, 0.3]])
    body, _ = AvatarSkinner(body_avatar).skin(rotations, translation)
    mesh = body_avatar.body
    with torch.no_grad():
        skinning = skeleton.skinning_matrices(skeleton.forward(rotations.double(), translation.double()))
        reference = linear_blend_skinning(torch.from_numpy(mesh.vertices).double(), torch.from_numpy(mesh.skin_bones),
                                          torch.from_numpy(mesh.skin_weights).double(), skinning)[0]
    np.testing.assert_allclose(body, reference.numpy(), atol=2e-5)


