"""Per-frame avatar posing.

- `cha_core.drive.poser`: AvatarSkinner (bone rotations) and AvatarPoser (SMPL-X parameters)
  -> posed body and garment vertices (torch, float32).
- `cha_core.drive.mesh_ops`: vertex normals (VertexNormals) and preview face subsets for viewers (numpy only).
"""
