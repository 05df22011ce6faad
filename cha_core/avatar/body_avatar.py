"""Body-only avatars from an anny phenotype (the demo avatar file, the garment helper's input)."""
from __future__ import annotations

import numpy as np
import torch

from cha_core.avatar.model import Avatar, MeshData
from cha_core.body.anny_backend import AnnyBody

ANNY_CANONICAL_POSE = "a-pose"
"""anny's rest pose is the canonical pose (see cha_core.body.anny_backend)."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a triangle mesh (zero where undefined)."""
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(length > 1e-12, normals / np.maximum(length, 1e-12), 0.0)


def make_body_avatar(phenotype: dict[str, float] | None, avatar_id: str, body: AnnyBody | None = None) -> Avatar:
    """A skinned, garment-free avatar of an anny body in its canonical pose.

    Args:
        phenotype: {name: value in [0, 1]} over anny's phenotype names (gender, age, muscle,
            weight, height, proportions); missing names take 0.5; None for the mean body.
        avatar_id: the avatar's id.
        body: a loaded AnnyBody to reuse (loaded if None, ~0.5 s).
    Returns:
        Avatar with body mesh (13,718 vertices, float32, canonical frame y up, pelvis at the
        origin), normals, top-8 skin weights, anny's 104-bone skeleton, shape names/values
        and canonical_pose "a-pose".
    """
    body = AnnyBody() if body is None else body
    shape = body.shape_tensor(phenotype)
    with torch.no_grad():
        vertices = body.rest_vertices(shape)[0].cpu().numpy()
    skeleton = body.skeleton(shape)
    bones, weights = body.skin_weights()
    faces = body.faces
    mesh = MeshData(vertices=vertices.astype(np.float32), faces=faces,
                    normals=vertex_normals(vertices, faces).astype(np.float32),
                    skin_bones=bones, skin_weights=weights)
    avatar = Avatar(avatar_id=avatar_id, skeleton=skeleton, body=mesh, body_model=body.name,
                    shape_names=body.shape_names, shape_values=shape[0].cpu().numpy().astype(np.float32),
                    canonical_pose=ANNY_CANONICAL_POSE)
    avatar.validate()
    return avatar
