"""Skeleton forward kinematics and linear blend skinning (Eq. 1 of the paper).

Conventions: a skeleton has B bones whose rest transforms T_b (4x4, bone frame to
canonical frame) are given in the canonical pose; a pose is one rotation per bone,
expressed in that bone's rest frame. The posed bone transform is

    G_b = G_parent(b) · (T_parent(b)⁻¹ · T_b) · R_b,     G_root = Tr · T_root · R_root

and a vertex moves by the skinning matrices S_b = G_b · T_b⁻¹ blended with its
weights: x' = Σ_k w_k S_{b_k} x. All functions take a leading batch dimension N.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Skeleton:
    """A bone hierarchy with rest transforms.

    Args:
        names: B bone names.
        parents: (B,) parent index per bone, -1 for roots; parents come before children.
        rest_transforms: (B, 4, 4) bone-to-canonical transforms in the rest pose.
    """

    names: list[str]
    parents: np.ndarray
    rest_transforms: np.ndarray
    _levels: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.rest_transforms = np.asarray(self.rest_transforms, dtype=np.float64)
        count = len(self.names)
        if self.parents.shape != (count,) or self.rest_transforms.shape != (count, 4, 4):
            raise ValueError(
                f"skeleton of {count} bones needs parents ({count},) and rest_transforms "
                f"({count}, 4, 4), got {self.parents.shape} and {self.rest_transforms.shape}")
        if np.any(self.parents >= np.arange(count)):
            raise ValueError("every bone's parent must come before it (parents[b] < b)")
        if not np.all(np.isfinite(self.rest_transforms)):
            raise ValueError("rest_transforms contain NaN or inf")
        depth = np.zeros(count, dtype=np.int64)
        for bone, parent in enumerate(self.parents):
            depth[bone] = 0 if parent < 0 else depth[parent] + 1
        self._levels = [np.flatnonzero(depth == level) for level in range(int(depth.max()) + 1)]

    @property
    def bone_count(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def parent_relative_rest(self) -> np.ndarray:
        """(B, 4, 4) rest transform of each bone in its parent's frame (T_p⁻¹ T_b)."""
        relative = self.rest_transforms.copy()
        has_parent = self.parents >= 0
        parent_inverse = np.linalg.inv(self.rest_transforms[self.parents[has_parent]])
        relative[has_parent] = parent_inverse @ self.rest_transforms[has_parent]
        return relative

    def forward(self, rotations: torch.Tensor, translation: torch.Tensor | None = None) -> torch.Tensor:
        """Posed bone-to-world transforms.

        Args:
            rotations: (N, B, 3, 3) rotation of each bone in its rest frame.
            translation: (N, 3) world translation added to the roots, or None.
        Returns:
            (N, B, 4, 4) posed transforms G_b.
        """
        count = self.bone_count
        if rotations.ndim != 4 or rotations.shape[1:] != (count, 3, 3):
            raise ValueError(f"rotations must be (N, {count}, 3, 3), got {tuple(rotations.shape)}")
        batch = rotations.shape[0]
        dtype, device = rotations.dtype, rotations.device
        rest = torch.as_tensor(self.parent_relative_rest(), dtype=dtype, device=device).expand(batch, count, 4, 4)
        local = rest.clone()
        local[..., :3, :3] = rest[..., :3, :3] @ rotations
        if translation is not None:
            roots = torch.as_tensor(np.flatnonzero(self.parents < 0), device=device)
            local[:, roots, :3, 3] = local[:, roots, :3, 3] + translation[:, None, :].to(dtype)
        posed = [None] * count
        for level in self._levels:
            level_index = torch.as_tensor(level, device=device)
            if self.parents[level[0]] < 0:
                result = local[:, level_index]
            else:
                parent_index = torch.as_tensor(self.parents[level], device=device)
                parent_posed = torch.stack([posed[p] for p in parent_index.tolist()], dim=1)
                result = parent_posed @ local[:, level_index]
            for slot, bone in enumerate(level.tolist()):
                posed[bone] = result[:, slot]
        return torch.stack(posed, dim=1)

    def skinning_matrices(self, posed: torch.Tensor) -> torch.Tensor:
        """(N, B, 4, 4) S_b = G_b · T_b⁻¹ from posed transforms (N, B, 4, 4)."""
        rest_inverse = torch.as_tensor(np.linalg.inv(self.rest_transforms), dtype=posed.dtype,
                                       device=posed.device)
        return posed @ rest_inverse


def linear_blend_skinning(vertices: torch.Tensor, bones: torch.Tensor, weights: torch.Tensor,
                          skinning: torch.Tensor) -> torch.Tensor:
    """Skin rest vertices with sparse weights.

    Args:
        vertices: (V, 3) rest (canonical) positions.
        bones: (V, K) int64 bone index per influence.
        weights: (V, K) influence weights, rows summing to 1.
        skinning: (N, B, 4, 4) skinning matrices S_b.
    Returns:
        (N, V, 3) posed positions.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    if bones.shape != weights.shape or bones.shape[0] != vertices.shape[0]:
        raise ValueError(f"bones {tuple(bones.shape)} and weights {tuple(weights.shape)} "
                         f"must both be (V={vertices.shape[0]}, K)")
    flat = skinning[..., :3, :].reshape(skinning.shape[0], skinning.shape[1], 12)
    blended = torch.einsum("vk,nvkc->nvc", weights.to(skinning.dtype), flat[:, bones])
    blended = blended.reshape(skinning.shape[0], vertices.shape[0], 3, 4)
    return (blended[..., :3] @ vertices.to(skinning.dtype)[None, :, :, None]).squeeze(-1) + blended[..., 3]


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle vectors (rad) to (..., 3, 3) rotation matrices (Rodrigues).

    Near zero angle the series expansion keeps the result and its gradient finite.
    """
    angle_sq = (axis_angle * axis_angle).sum(-1, keepdim=True)
    angle = torch.sqrt(angle_sq.clamp_min(1e-24))
    small = angle_sq < 1e-8
    sin_over = torch.where(small, 1.0 - angle_sq / 6.0, torch.sin(angle) / angle)
    one_minus_cos_over = torch.where(small, 0.5 - angle_sq / 24.0, (1.0 - torch.cos(angle)) / angle_sq.clamp_min(1e-24))
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(cross)
    return eye + sin_over[..., None] * cross + one_minus_cos_over[..., None] * (cross @ cross)


def matrix_to_axis_angle(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 3) axis-angle vectors, angle in [0, pi].

    Uses atan2 of the rotation's sine and cosine (stable near 0 and pi).
    """
    from scipy.spatial.transform import Rotation

    flat = np.asarray(matrix, dtype=np.float64).reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(*np.shape(matrix)[:-2], 3)
