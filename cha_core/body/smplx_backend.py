"""Optional SMPL-X backend through the `smplx` package (smplx==0.1.28, code only).

SMPL-X model data is license-gated and ships in no package: a user who has it points
``model_path`` at their ``SMPLX_NEUTRAL.npz`` (or the folder holding it). The body uses the
55 SMPL-X joints as bones with world-aligned rest frames, so a bone's rotation in its rest
frame is the SMPL-X axis-angle joint rotation; the shape is the betas (expression zero).
Frame: SMPL-X's own model frame (y up, facing +z), not re-centred on the pelvis.
forward() includes SMPL-X's pose-corrective blendshapes; the sparse skin weights
(top-K of SMPL-X's dense weights) drive plain LBS (Eq. 1) without them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cha_core.body.kinematics import Skeleton
from cha_core.body.model import BodyModel, BodyOutput

SMPLX_JOINT_COUNT = 55


class SmplxBody(BodyModel):
    """SMPL-X loaded with `smplx.SMPLX` from user-supplied model files.

    Args:
        model_path: an SMPL-X ``.npz`` file, or a folder with ``SMPLX_{GENDER}.npz``.
        gender: "neutral", "female" or "male" (selects the file inside a folder).
        num_betas: shape coefficients used (at most what the file holds).
        skin_influences: K bones kept per vertex in skin_weights().
    """

    name = "smplx"

    def __init__(self, model_path: str | Path, gender: str = "neutral", num_betas: int = 10,
                 skin_influences: int = 4) -> None:
        import smplx
        from smplx.joint_names import JOINT_NAMES

        path = Path(model_path)
        if not path.exists():
            raise FileNotFoundError(f"SMPL-X model not found at {path} (SMPL-X data is not shipped: "
                                    "download it from smpl-x.is.tue.mpg.de and point model_path to it)")
        self.model = smplx.SMPLX(str(path), gender=gender, num_betas=num_betas, ext="npz",
                                 use_pca=False, flat_hand_mean=True, dtype=torch.float64)
        self.dtype = torch.float64
        self._names = list(JOINT_NAMES[:SMPLX_JOINT_COUNT])
        self._parents = self.model.parents.cpu().numpy().astype(np.int64)
        self._parents[0] = -1
        weights = self.model.lbs_weights
        top, bones = torch.topk(weights, k=min(skin_influences, weights.shape[1]), dim=1)
        self._skin_bones = bones.to(torch.int64)
        self._skin_weights = top / top.sum(dim=1, keepdim=True).clamp_min(1e-12)
        self._faces = np.asarray(self.model.faces, dtype=np.int64)

    @property
    def shape_names(self) -> list[str]:
        return [f"beta_{index}" for index in range(self.model.num_betas)]

    @property
    def bone_names(self) -> list[str]:
        return self._names

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    def default_shape(self) -> torch.Tensor:
        return torch.zeros(self.model.num_betas, dtype=self.dtype)

    def _betas(self, shape) -> torch.Tensor:
        betas = self.default_shape()[None] if shape is None else torch.as_tensor(shape, dtype=self.dtype)
        if betas.ndim == 1:
            betas = betas[None]
        if betas.ndim != 2 or betas.shape[1] != self.model.num_betas:
            raise ValueError(f"betas must be (S,) or (N, S) with S={self.model.num_betas}, "
                             f"got {tuple(betas.shape)}")
        return betas

    def _shaped(self, betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from smplx.lbs import blend_shapes, vertices2joints

        vertices = self.model.v_template[None] + blend_shapes(betas, self.model.shapedirs)
        return vertices, vertices2joints(self.model.J_regressor, vertices)

    def rest_vertices(self, shape=None) -> torch.Tensor:
        return self._shaped(self._betas(shape))[0]

    def skeleton(self, shape=None) -> Skeleton:
        betas = self._betas(shape)
        if betas.shape[0] != 1:
            raise ValueError(f"skeleton() takes one shape, got a batch of {betas.shape[0]}")
        with torch.no_grad():
            joints = self._shaped(betas)[1][0].cpu().numpy()
        rest = np.repeat(np.eye(4)[None], SMPLX_JOINT_COUNT, axis=0)
        rest[:, :3, 3] = joints
        return Skeleton(self._names, self._parents, rest)

    def skin_weights(self) -> tuple[np.ndarray, np.ndarray]:
        return self._skin_bones.cpu().numpy(), self._skin_weights.cpu().numpy().astype(np.float32)

    def forward(self, shape, rotations: torch.Tensor, translation: torch.Tensor | None = None) -> BodyOutput:
        """Pose SMPL-X (with pose correctives).

        Args:
            shape: betas (S,), (1, S) or (N, S).
            rotations: (N, 55, 3, 3) SMPL-X joint rotations (global_orient, body, jaw, eyes, hands).
            translation: (N, 3) transl, or None.
        """
        from smplx.lbs import batch_rigid_transform, lbs

        if rotations.ndim != 4 or rotations.shape[1:] != (SMPLX_JOINT_COUNT, 3, 3):
            raise ValueError(f"rotations must be (N, {SMPLX_JOINT_COUNT}, 3, 3), got {tuple(rotations.shape)}")
        batch = rotations.shape[0]
        rotations = rotations.to(self.dtype)
        betas = self._betas(shape).expand(batch, -1)
        vertices, _ = lbs(betas, rotations, self.model.v_template, self.model.shapedirs, self.model.posedirs,
                          self.model.J_regressor, self.model.parents, self.model.lbs_weights, pose2rot=False)
        rest_vertices, rest_joints = self._shaped(betas)
        joints, skinning = batch_rigid_transform(rotations, rest_joints, self.model.parents, dtype=self.dtype)
        rest = torch.eye(4, dtype=self.dtype).repeat(batch, SMPLX_JOINT_COUNT, 1, 1)
        rest[..., :3, 3] = rest_joints
        posed = skinning @ rest
        if translation is not None:
            offset = translation.to(self.dtype)
            vertices = vertices + offset[:, None]
            joints = joints + offset[:, None]
            posed = posed.clone()
            posed[..., :3, 3] = posed[..., :3, 3] + offset[:, None]
            skinning = skinning.clone()
            skinning[..., :3, 3] = skinning[..., :3, 3] + offset[:, None]
        return BodyOutput(vertices=vertices, joints=joints, bone_transforms=posed, skinning=skinning,
                          rest_vertices=rest_vertices)
