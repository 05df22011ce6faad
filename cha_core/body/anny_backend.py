"""The anny body model (NAVER, Apache-2.0 code, CC0 MakeHuman assets) as a BodyModel.

Frames. anny works z up with the body facing -y; our canonical frame is the SMPL-X one
(y up, x the body's left, z forward) with the pelvis (anny's ``root`` bone head) at the
origin, so a canonical point is ``ANNY_TO_CANONICAL @ (p_anny - root_head)``.

Canonical pose. The canonical mesh is anny's own rest pose, an A-pose (arms about 48°
below horizontal, elbows bent about 35° forward). It is not re-posed to a T-pose: re-posing
by LBS and skinning again would not reproduce anny's skinned output (LBS of LBS is not
LBS), and anny's weights were painted for this rest pose. The difference to the SMPL-X
T-pose is carried by the SMPL-X adapter's rest alignment (cha_core.body.smplx_adapter), so
the SMPL-X zero pose still drives the body into a T-pose. Avatars built here therefore
record ``canonical_pose = "a-pose"``.

Skeleton. The bones are anny's 104 (rig "anny"), with its rest orientations; a pose is a
rotation per bone in its rest frame, which is anny's "local-bone" parameterization with
the rest pose as reference (``anny.utils.kinematics.forward_kinematic``).

``build_cache()`` (run by scripts/setup.sh) builds anny's model cache in
``ANNY_CACHE_DIR`` (about 2-3 minutes and ~830 MB on a fresh machine; seconds when present).
Unset, ``ANNY_CACHE_DIR`` defaults to the repository's ``.cache/anny`` (REPO_ANNY_CACHE) in every
process that loads anny through this module, whatever its working directory.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from cha_core.body.kinematics import Skeleton, linear_blend_skinning
from cha_core.body.model import BodyModel, BodyOutput

ANNY_TO_CANONICAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation from anny's axes (z up, facing -y) to the canonical axes (y up, facing +z)."""

DEFAULT_SKIN_INFLUENCES = 8
"""Bones kept per vertex: anny stores 9, the 9th weighs at most 0.001."""

REPO_ANNY_CACHE = Path(__file__).resolve().parents[2] / ".cache" / "anny"


def anny_cache_dir() -> Path:
    """The cache anny will use: ANNY_CACHE_DIR, set to REPO_ANNY_CACHE when unset. anny reads the
    variable when it is first imported, so call this before importing it."""
    return Path(os.environ.setdefault("ANNY_CACHE_DIR", str(REPO_ANNY_CACHE)))


def load_anny(dtype: torch.dtype = torch.float64):
    """anny's default full-body model (rig "anny", 104 bones, 13,718 vertices) from the cache.

    The cache directory is anny_cache_dir().
    """
    anny_cache_dir()
    import anny

    return anny.Anny().to(dtype)


class AnnyBody(BodyModel):
    """anny as a BodyModel: phenotype (S=6 values in [0, 1]) + bone rotations -> skinned mesh.

    Args:
        model: a loaded ``anny.Anny`` (rig "anny"); loaded with load_anny() if None.
        skin_influences: K bones kept per vertex (top-K of anny's weights, renormalised), 1..9.
    """

    name = "anny"

    def __init__(self, model=None, skin_influences: int = DEFAULT_SKIN_INFLUENCES) -> None:
        self.model = load_anny() if model is None else model
        if not 1 <= skin_influences <= self.model.vertex_bone_weights.shape[1]:
            raise ValueError(f"skin_influences must lie in [1, {self.model.vertex_bone_weights.shape[1]}], "
                             f"got {skin_influences}")
        self.dtype = self.model.dtype
        self._to_canonical = torch.as_tensor(ANNY_TO_CANONICAL, dtype=self.dtype)
        self._faces = self.model.faces.detach().cpu().numpy().astype(np.int64)
        if self._faces.ndim != 2 or self._faces.shape[1] != 3:
            self._faces = self.model.get_triangular_faces().cpu().numpy().astype(np.int64)
        weights, order = torch.sort(self.model.vertex_bone_weights, dim=1, descending=True)
        weights = weights[:, :skin_influences]
        bones = torch.gather(self.model.vertex_bone_indices, 1, order[:, :skin_influences])
        weights = weights / weights.sum(dim=1, keepdim=True).clamp_min(1e-12)
        self._skin_bones = bones.to(torch.int64)
        self._skin_weights = weights
        self._chain = (self.model.kinematic_chain_levels, self.model.kinematic_chain_indices)

    @property
    def shape_names(self) -> list[str]:
        return list(self.model.phenotype_labels)

    @property
    def bone_names(self) -> list[str]:
        return list(self.model.bone_labels)

    @property
    def bone_parents(self) -> np.ndarray:
        return np.asarray(self.model.bone_parents, dtype=np.int64)

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    def default_shape(self) -> torch.Tensor:
        return torch.full((len(self.shape_names),), 0.5, dtype=self.dtype)

    def shape_tensor(self, phenotype: dict[str, float] | torch.Tensor | np.ndarray | None) -> torch.Tensor:
        """(N, S) phenotype tensor from a dict {name: value} (missing names 0.5), an (S,) or (N, S) array."""
        if phenotype is None:
            return self.default_shape()[None]
        if isinstance(phenotype, dict):
            unknown = set(phenotype) - set(self.shape_names)
            if unknown:
                raise ValueError(f"unknown phenotype names {sorted(unknown)}; anny has {self.shape_names}")
            values = [float(phenotype.get(name, 0.5)) for name in self.shape_names]
            return torch.tensor(values, dtype=self.dtype)[None]
        shape = torch.as_tensor(phenotype, dtype=self.dtype)
        if shape.ndim == 1:
            shape = shape[None]
        if shape.ndim != 2 or shape.shape[1] != len(self.shape_names):
            raise ValueError(f"phenotype must be (S,) or (N, S) with S={len(self.shape_names)} "
                             f"({self.shape_names}), got {tuple(shape.shape)}")
        return shape

    def rest_state(self, phenotype=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical rest mesh and bone rest transforms of phenotypes (differentiable).

        Args:
            phenotype: dict, (S,) or (N, S) values in [0, 1] (see shape_tensor).
        Returns:
            vertices (N, V, 3) and rest_transforms (N, B, 4, 4) bone-to-canonical.
        """
        shape = self.shape_tensor(phenotype)
        _, phenotypes, local_changes, facial_actions = self.model.get_tensor_inputs(None, shape, None, None)
        coefficients = self.model._get_phenotype_blendshape_coefficients(phenotypes, local_changes,
                                                                          facial_actions)
        rest = self.model.get_rest_model(coefficients)
        poses = rest["rest_bone_poses"]
        origin = poses[:, :1, :3, 3]
        vertices = (rest["rest_vertices"] - origin) @ self._to_canonical.T
        transforms = torch.zeros_like(poses)
        transforms[..., :3, :3] = self._to_canonical @ poses[..., :3, :3]
        transforms[..., :3, 3] = (poses[..., :3, 3] - origin) @ self._to_canonical.T
        transforms[..., 3, 3] = 1.0
        return vertices, transforms

    def rest_vertices(self, shape=None) -> torch.Tensor:
        return self.rest_state(shape)[0]

    def skeleton(self, shape=None) -> Skeleton:
        shape = self.shape_tensor(shape)
        if shape.shape[0] != 1:
            raise ValueError(f"skeleton() takes one phenotype, got a batch of {shape.shape[0]}")
        with torch.no_grad():
            transforms = self.rest_state(shape)[1][0]
        return Skeleton(self.bone_names, self.bone_parents, transforms.cpu().numpy().astype(np.float64))

    def skin_weights(self) -> tuple[np.ndarray, np.ndarray]:
        return (self._skin_bones.cpu().numpy(),
                self._skin_weights.cpu().numpy().astype(np.float32))

    def forward(self, shape, rotations: torch.Tensor, translation: torch.Tensor | None = None) -> BodyOutput:
        """Pose anny (differentiable in phenotype, rotations and translation).

        Args:
            shape: phenotype dict, (S,), (1, S) or (N, S) (broadcast over the pose batch).
            rotations: (N, B, 3, 3) rotation of each bone in its rest frame.
            translation: (N, 3) root translation, or None.
        Returns:
            BodyOutput in the canonical frame, float64.
        """
        bone_count = len(self.bone_names)
        if rotations.ndim != 4 or rotations.shape[1:] != (bone_count, 3, 3):
            raise ValueError(f"rotations must be (N, {bone_count}, 3, 3), got {tuple(rotations.shape)}")
        from anny.utils.kinematics import forward_kinematic

        batch = rotations.shape[0]
        rest_vertices, rest_transforms = self.rest_state(shape)
        if rest_transforms.shape[0] not in (1, batch):
            raise ValueError(f"shape batch {rest_transforms.shape[0]} does not match pose batch {batch}")
        rest_transforms = rest_transforms.expand(batch, -1, -1, -1)
        rest_vertices = rest_vertices.expand(batch, -1, -1)
        rotations = rotations.to(self.dtype)
        deltas = torch.zeros(batch, bone_count, 4, 4, dtype=self.dtype)
        deltas[..., :3, :3] = rotations
        deltas[..., 3, 3] = 1.0
        # 'local-bone' reads the root's delta as its world pose.
        deltas[:, 0, :3, :3] = rest_transforms[:, 0, :3, :3] @ rotations[:, 0]
        deltas[:, 0, :3, 3] = rest_transforms[:, 0, :3, 3]
        if translation is not None:
            deltas[:, 0, :3, 3] = deltas[:, 0, :3, 3] + translation.to(self.dtype)
        skinning, posed = forward_kinematic(self._chain, rest_transforms, deltas, "local-bone")
        vertices = torch.cat([linear_blend_skinning(rest_vertices[index], self._skin_bones, self._skin_weights,
                                                    skinning[index:index + 1]) for index in range(batch)])
        return BodyOutput(vertices=vertices, joints=posed[..., :3, 3], bone_transforms=posed,
                          skinning=skinning, rest_vertices=rest_vertices)


def build_cache() -> float:
    """Build (or load) anny's model cache in anny_cache_dir(); return the seconds it took."""
    anny_cache_dir()
    from anny.paths import get_anny_cache_path

    cache = Path(get_anny_cache_path())
    present = sorted(cache.glob("v*/build_compact_model_data_*.safetensors"))
    if present:
        print(f"anny cache present in {cache} ({present[0].name}); loading it", flush=True)
    else:
        print(f"building anny's model cache in {cache}: about 2-3 minutes and ~830 MB on first run ...",
              flush=True)
    start = time.perf_counter()
    model = load_anny()
    seconds = time.perf_counter() - start
    print(f"anny ready: {model.bone_count} bones, {model.template_vertices.shape[0]} vertices, "
          f"{seconds:.1f} s", flush=True)
    return seconds
