"""The body-model interface both backends implement (anny by default, SMPL-X optionally).

A body model maps shape parameters and a pose to a skinned mesh. Conventions shared by
every backend: the canonical frame is y up, x the body's left, z forward, metres, the
pelvis (root bone head) at the origin for the anny backend; a pose is one rotation per
bone expressed in that bone's rest frame (cha_core.body.kinematics); the LBS transforms
of Eq. 1 are the skinning matrices S_b = G_b · T_b⁻¹.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch

from cha_core.body.kinematics import Skeleton


@dataclass
class BodyOutput:
    """One batched forward pass of a body model (all tensors in the canonical frame).

    Shapes: vertices (N, V, 3) metres; joints (N, B, 3) posed bone heads; bone_transforms
    (N, B, 4, 4) posed bone-to-world transforms G_b; skinning (N, B, 4, 4) LBS transforms
    S_b = G_b · T_b⁻¹ (Eq. 1); rest_vertices (N, V, 3) the unposed mesh of the shape.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    bone_transforms: torch.Tensor
    skinning: torch.Tensor
    rest_vertices: torch.Tensor


class BodyModel(ABC):
    """Shape + pose -> mesh, joints, skinning weights and LBS transforms; torch, batched."""

    name: str

    @property
    @abstractmethod
    def shape_names(self) -> list[str]:
        """Names of the S shape parameters."""

    @property
    @abstractmethod
    def bone_names(self) -> list[str]:
        """Names of the B bones, parents before children."""

    @property
    @abstractmethod
    def faces(self) -> np.ndarray:
        """(F, 3) int64 triangle indices."""

    @abstractmethod
    def default_shape(self) -> torch.Tensor:
        """(S,) the model's mean shape."""

    @abstractmethod
    def skeleton(self, shape: torch.Tensor | None = None) -> Skeleton:
        """The rest skeleton (float64 numpy) of one shape (S,), the default shape if None."""

    @abstractmethod
    def rest_vertices(self, shape: torch.Tensor | None = None) -> torch.Tensor:
        """(N, V, 3) canonical rest mesh for shapes (N, S) or (S,)."""

    @abstractmethod
    def skin_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Sparse skinning weights: bones (V, K) int64 and weights (V, K) float32, rows summing to 1."""

    @abstractmethod
    def forward(self, shape: torch.Tensor, rotations: torch.Tensor,
                translation: torch.Tensor | None = None) -> BodyOutput:
        """Pose the body.

        Args:
            shape: (N, S) or (1, S) shape parameters (broadcast over the pose batch).
            rotations: (N, B, 3, 3) rotation of each bone in its rest frame.
            translation: (N, 3) world translation of the root, or None.
        """
