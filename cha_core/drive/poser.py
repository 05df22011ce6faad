"""Posing an avatar frame by frame: SMPL-X parameters -> posed body and garment vertices.

The body and every garment are skinned with their own weights to the avatar's
skeleton (linear blend skinning, Eq. 1 of the paper, evaluated as one sparse
weights x skinning-matrices product: ~0.4 ms for the 13.7k-vertex body, against
~3 ms for the gather form of kinematics.linear_blend_skinning). Garments simply follow the
body: this is the `skinning` baseline; cloth dynamics come on top of it.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy import sparse

from cha_core.avatar import Avatar
from cha_core.body.smplx_adapter import SmplxAdapter, SmplxPoseBatch
from cha_core.body.smplx_layout import SmplxParams


class AvatarSkinner:
    """Skins one avatar's body and garments with explicit bone rotations (float32, CPU).

    Construction stacks the rest vertices of the body and all garments and their skin
    weights as one sparse (V, B) matrix, so a frame is one forward-kinematics pass,
    one sparse product giving each vertex its blended 3x4 transform, and one
    per-vertex transform.

    Args:
        avatar: a valid Avatar whose body and garments are all skinned (any skeleton).
    """

    def __init__(self, avatar: Avatar):
        avatar.validate()
        for garment in avatar.garments:
            if garment.mesh.skin_bones is None:
                raise ValueError(f"garment {garment.name!r} has no skin weights to follow the body")
        meshes = [avatar.body] + [garment.mesh for garment in avatar.garments]
        counts = [len(mesh.vertices) for mesh in meshes]
        first_rows = np.cumsum([0] + counts[:-1])
        rows = np.concatenate([first + np.repeat(np.arange(len(mesh.vertices)), mesh.skin_bones.shape[1])
                               for mesh, first in zip(meshes, first_rows)])
        bones = np.concatenate([mesh.skin_bones.reshape(-1) for mesh in meshes])
        weights = np.concatenate([mesh.skin_weights.reshape(-1) for mesh in meshes]).astype(np.float32)
        self.avatar = avatar
        self._weights = sparse.csr_matrix((weights, (rows, bones)), shape=(sum(counts), avatar.skeleton.bone_count))
        self._rest = np.concatenate([mesh.vertices for mesh in meshes]).astype(np.float32)
        self._split_rows = np.cumsum(counts)[:-1]

    @property
    def vertex_counts(self) -> list[int]:
        """Vertices of the body, then of each garment."""
        return np.diff(np.concatenate([[0], self._split_rows, [len(self._rest)]])).tolist()

    def skin(self, rotations: np.ndarray | torch.Tensor,
             translation: np.ndarray | torch.Tensor | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        """Posed vertices for one frame.

        Args:
            rotations: (B, 3, 3) or (1, B, 3, 3) rotation of each bone in its rest frame.
            translation: (3,) or (1, 3) translation added to the skeleton roots, metres, or None.
        Returns:
            body (N, 3) float32 and a list of (N_g, 3) float32 garment vertices.
        """
        rotations = torch.as_tensor(rotations, dtype=torch.float32)
        if rotations.ndim == 3:
            rotations = rotations[None]
        if rotations.shape[0] != 1:
            raise ValueError(f"skin one frame at a time, got a batch of {rotations.shape[0]}")
        if translation is not None:
            translation = torch.as_tensor(translation, dtype=torch.float32).reshape(1, 3)
        skeleton = self.avatar.skeleton
        with torch.inference_mode():
            skinning = skeleton.skinning_matrices(skeleton.forward(rotations, translation))
        affine = skinning[0, :, :3, :].numpy().reshape(skeleton.bone_count, 12)
        blended = (self._weights @ affine).reshape(-1, 3, 4)
        vertices = np.einsum("vij,vj->vi", blended[:, :, :3], self._rest) + blended[:, :, 3]
        parts = np.split(vertices, self._split_rows)
        return parts[0], parts[1:]


class AvatarPoser(AvatarSkinner):
    """Poses an avatar with an anny skeleton by SMPL-X parameters (see cha_core.body.smplx_adapter).

    Args:
        avatar: a valid, fully skinned Avatar whose skeleton has anny's bone names;
            raises ValueError otherwise.
    """

    def __init__(self, avatar: Avatar):
        super().__init__(avatar)
        self.adapter = SmplxAdapter(avatar.skeleton)

    def pose(self, params: SmplxParams) -> tuple[np.ndarray, list[np.ndarray]]:
        """Posed body (N, 3) and garments [(N_g, 3), ...] (float32, metres) for one frame."""
        def batch(values: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.asarray(values, np.float32))[None]

        with torch.inference_mode():
            rotations, translation = self.adapter.bone_rotations(SmplxPoseBatch(
                batch(params.global_orient), batch(params.body_pose), batch(params.left_hand_pose),
                batch(params.right_hand_pose), batch(params.leye_pose), batch(params.reye_pose),
                batch(params.transl)))
        return self.skin(rotations, translation)
