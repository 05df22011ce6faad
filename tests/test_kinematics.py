"""Forward kinematics, linear blend skinning and rotation conversions."""
import numpy as np
import pytest
import torch

from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix, linear_blend_skinning, matrix_to_axis_angle


def arm_skeleton() -> Skeleton:
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[1, :3, 3] = [1.0, 0.0, 0.0]   # elbow 1 m along x from the shoulder
    rest[2, :3, 3] = [2.0, 0.0, 0.0]   # wrist
    return Skeleton(["shoulder", "elbow", "wrist"], [-1, 0, 1], rest)


def test_elbow_bend_moves_wrist_by_forearm_length():
    skeleton = arm_skeleton()
    pose = torch.zeros(1, 3, 3)
    pose[0, 1] = torch.tensor([0.0, 0.0, np.pi / 2])
    posed = skeleton.forward(axis_angle_to_matrix(pose), torch.tensor([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(posed[0, 2, :3, 3].numpy(), [1.0, 1.0, 1.0], atol=1e-6)


def test_skinning_blends_bones_linearly():
    skeleton = arm_skeleton()
    pose = torch.zeros(1, 3, 3)
    pose[0, 1] = torch.tensor([0.0, 0.0, np.pi / 2])
    skinning = skeleton.skinning_matrices(skeleton.forward(axis_angle_to_matrix(pose)))
    vertices = torch.tensor([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    bones = torch.tensor([[1, 0], [1, 0]])
    weights = torch.tensor([[1.0, 0.0], [0.5, 0.5]])
    posed = linear_blend_skinning(vertices, bones, weights, skinning)[0].numpy()
    np.testing.assert_allclose(posed[0], [1.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(posed[1], [1.5, 0.5, 0.0], atol=1e-6)


def test_parents_must_precede_children():
    with pytest.raises(ValueError, match="parent"):
        Skeleton(["a", "b"], [1, -1], np.tile(np.eye(4), (2, 1, 1)))


def test_axis_angle_round_trip_and_finite_gradient_at_zero():
    vectors = torch.tensor([[0.0, 0.0, 0.0], [1e-6, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, np.pi - 1e-4, 0.0]],
                           dtype=torch.float64, requires_grad=True)
    matrices = axis_angle_to_matrix(vectors)
    np.testing.assert_allclose(matrix_to_axis_angle(matrices.detach().numpy()), vectors.detach().numpy(),
                               atol=1e-7)
    matrices.sum().backward()
    assert torch.all(torch.isfinite(vectors.grad))
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (vectors[2:3].detach().clone().requires_grad_(),))
