"""Mesh helpers for streaming posed avatars to viewers (numpy, float32 hot path)."""
from __future__ import annotations

import numpy as np
from scipy import sparse


class VertexNormals:
    """Area-weighted unit vertex normals of a fixed topology.

    The vertex-face incidence is a sparse matrix built once, so a frame costs one
    gather, one cross product and one sparse product (~2 ms for 27k faces).

    Args:
        faces: (M, 3) int vertex indices, counter-clockwise seen from outside.
        vertex_count: N vertices of the mesh.
    """

    def __init__(self, faces: np.ndarray, vertex_count: int):
        faces = np.asarray(faces, dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (M, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= vertex_count):
            raise ValueError(f"face indices must lie in [0, {vertex_count})")
        self.faces = faces
        self.vertex_count = vertex_count
        self._incidence = sparse.csr_matrix(
            (np.ones(faces.size, np.float32), (faces.reshape(-1), np.repeat(np.arange(len(faces)), 3))),
            shape=(vertex_count, len(faces)))

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        """(N, 3) float32 unit normals of posed vertices (N, 3); vertices on no face,
        or only on degenerate faces, get (0, 0, 0)."""
        if vertices.shape != (self.vertex_count, 3):
            raise ValueError(f"vertices must be ({self.vertex_count}, 3), got {vertices.shape}")
        corners = np.asarray(vertices, dtype=np.float32)[self.faces]
        # The cross product's length is twice the face area: summing unnormalised
        # face normals weights each face by its area.
        face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = np.asarray(self._incidence @ face_normals, dtype=np.float32)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return np.divide(normals, length, out=np.zeros_like(normals), where=length > 1e-20)


def face_subset(face_counts: list[int], max_triangles: int) -> list[np.ndarray]:
    """Evenly spread face indices per mesh so that all meshes together keep at most max_triangles.

    The budget is shared in proportion to each mesh's face count (every mesh keeps
    at least one face while the budget allows).

    Args:
        face_counts: M_i faces of each mesh.
        max_triangles: total triangle budget (> 0).
    Returns:
        one sorted int64 index array into each mesh's faces.
    """
    if max_triangles <= 0:
        raise ValueError(f"max_triangles must be > 0, got {max_triangles}")
    total = int(sum(face_counts))
    if total <= max_triangles:
        return [np.arange(count, dtype=np.int64) for count in face_counts]
    budgets = [min(count, max(1, int(max_triangles * count / total))) for count in face_counts]
    while sum(budgets) > max_triangles:
        largest = int(np.argmax(budgets))
        budgets[largest] -= 1
    return [np.unique(np.linspace(0, count - 1, budget).round().astype(np.int64)) if budget else
            np.zeros(0, np.int64) for count, budget in zip(face_counts, budgets)]


def triangle_soup(meshes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Concatenate the corners of the given faces of several meshes.

    Args:
        meshes: (vertices (N_i, 3), faces (F_i, 3)) pairs; faces already subset.
    Returns:
        (3 * sum F_i, 3) float64 corner positions, three per triangle, in the faces' order.
    """
    if not meshes:
        return np.zeros((0, 3), np.float64)
    return np.concatenate([np.asarray(v, np.float64)[f].reshape(-1, 3) for v, f in meshes])
