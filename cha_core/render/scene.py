"""Scene description for the renderer: semantic classes, materials and meshes (world frame, y up)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cha_core.avatar.model import check_triangle_mesh

SEMANTIC_CLASSES: tuple[str, ...] = (
    "background", "skin", "hair", "upper_garment", "lower_garment", "dress", "shoes",
)
"""Per-pixel label names; the index is the class id written into RenderOutput.labels."""

CLASS_IDS: dict[str, int] = {name: index for index, name in enumerate(SEMANTIC_CLASSES)}

PATTERNS: tuple[str, ...] = ("plain", "stripes", "checks", "noise")
"""Procedural garment textures; the index is the pattern code the shader receives."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, float32 (render hot path).

    Args:
        vertices: (N, 3) positions.
        faces: (M, 3) int, counter-clockwise seen from outside.
    Returns:
        (N, 3) float32; vertices on no (or only degenerate) faces get (0, 0, 0).
    """
    vertices = np.asarray(vertices, dtype=np.float32)
    faces = np.asarray(faces)
    first = vertices[faces[:, 0]]
    edge_a = vertices[faces[:, 1]] - first
    edge_b = vertices[faces[:, 2]] - first
    # The cross product's length is twice the face area, so summing it weights by area.
    # Written out: np.cross is several times slower on (M, 3) float32 arrays.
    face_normals = (
        edge_a[:, 1] * edge_b[:, 2] - edge_a[:, 2] * edge_b[:, 1],
        edge_a[:, 2] * edge_b[:, 0] - edge_a[:, 0] * edge_b[:, 2],
        edge_a[:, 0] * edge_b[:, 1] - edge_a[:, 1] * edge_b[:, 0],
    )
    normals = np.zeros((len(vertices), 3), dtype=np.float32)
    for axis in range(3):
        for corner in range(3):
            normals[:, axis] += np.bincount(faces[:, corner], weights=face_normals[axis], minlength=len(vertices))
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 1e-20)


@dataclass(frozen=True)
class Material:
    """Albedo of a surface: base colour with an optional procedural pattern on top.

    The pattern is evaluated on the mesh's texture coordinates (metres when they are
    positions): stripes along ``pattern_direction``, 3D checks or smooth value noise,
    ``pattern_frequency`` cycles per texture-coordinate unit. Colours are linear RGB in [0, 1].
    """

    base_color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    pattern: str = "plain"
    pattern_color: tuple[float, float, float] = (0.2, 0.2, 0.2)
    pattern_frequency: float = 10.0
    pattern_direction: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        for name in ("base_color", "pattern_color", "pattern_direction"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} must have 3 entries, got {getattr(self, name)}")

    @property
    def pattern_code(self) -> int:
        return PATTERNS.index(self.pattern)


@dataclass
class Mesh:
    """One triangle mesh of the scene, in the world frame (metres, y up).

    Shapes: vertices (N, 3); faces (M, 3) int, counter-clockwise seen from outside;
    labels: one class id for the whole mesh or (N,) per vertex (a triangle takes the label
    of its last vertex); colors: None (use the material's base colour), (3,) or (N, 3) in [0, 1];
    texcoords: None (pattern on the world positions, fixed in space), (N, 2) UV or (N, 3)
    (e.g. rest-pose positions, so the pattern moves with the cloth); normals: None
    (area-weighted vertex normals) or (N, 3); material: None (the Appearance's material of
    each vertex label) or one Material for the whole mesh; two_sided: draw back faces too
    (cloth shows its inside; normals then face the camera). A closed surface seen only from
    outside, such as a body, may set False: back faces are culled, which is faster.
    """

    vertices: np.ndarray
    faces: np.ndarray
    labels: int | np.ndarray = CLASS_IDS["skin"]
    colors: np.ndarray | None = None
    texcoords: np.ndarray | None = None
    normals: np.ndarray | None = None
    material: Material | None = None
    two_sided: bool = True

    def validate(self) -> None:
        """Raise ValueError with the reason if the mesh is malformed."""
        vertices, faces = np.asarray(self.vertices), np.asarray(self.faces)
        check_triangle_mesh(vertices, faces)
        count = len(vertices)
        labels = np.asarray(self.labels)
        if labels.shape not in ((), (count,)):
            raise ValueError(f"labels must be a scalar or ({count},), got {labels.shape}")
        if labels.size and (labels.min() < 0 or labels.max() >= len(SEMANTIC_CLASSES)):
            raise ValueError(f"labels must lie in [0, {len(SEMANTIC_CLASSES)})")
        if self.colors is not None and np.shape(self.colors) not in ((3,), (count, 3)):
            raise ValueError(f"colors must be (3,) or ({count}, 3), got {np.shape(self.colors)}")
        if self.texcoords is not None and np.shape(self.texcoords) not in ((count, 2), (count, 3)):
            raise ValueError(f"texcoords must be ({count}, 2) or ({count}, 3), "
                             f"got {np.shape(self.texcoords)}")
        if self.normals is not None and np.shape(self.normals) != (count, 3):
            raise ValueError(f"normals must be ({count}, 3), got {np.shape(self.normals)}")
