"""Coarser versions of a mesh whose vertices are a subset of the original's (a level of detail for
viewers): the posed coarse mesh of a frame is the full frame's vertices at `vertex_indices`, so a
viewer sends a fraction of the positions and no new topology per frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BISECTION_STEPS = 24


@dataclass(frozen=True)
class MeshLod:
    vertex_indices: np.ndarray
    """(M,) int64: the original vertex each coarse vertex is"""
    faces: np.ndarray
    """(F, 3) int64 into vertex_indices"""


def _clusters(vertices: np.ndarray, cell: float) -> tuple[np.ndarray, int]:
    """(N,) cluster id of each vertex on a cubic grid of `cell` metres, and the cluster count."""
    cells = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
    _, ids = np.unique(cells, axis=0, return_inverse=True)
    ids = ids.reshape(-1)
    return ids, int(ids.max()) + 1


def cluster_lod(vertices: np.ndarray, faces: np.ndarray, max_vertices: int) -> MeshLod:
    """Vertex clustering: the finest cubic grid (bisection on the cell size) with at most max_vertices
    occupied cells; each cell keeps the vertex nearest its vertices' mean, faces with corners in
    fewer than three cells are dropped, duplicate faces kept once. A mesh with at most max_vertices
    vertices comes back whole.

    vertices (N, 3) float, faces (F, 3) int; max_vertices >= 3."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected (N, 3) vertices and (F, 3) faces, got {vertices.shape}, {faces.shape}")
    if max_vertices < 3:
        raise ValueError(f"max_vertices must be >= 3, got {max_vertices}")
    if len(vertices) <= max_vertices:
        return MeshLod(np.arange(len(vertices)), faces)
    extent = float(np.max(np.ptp(vertices, axis=0)))
    if not extent > 0:
        raise ValueError("the mesh has no extent")
    fine, coarse = 0.0, extent  # coarse: one cell holds everything (fits); fine: too many cells
    for _ in range(BISECTION_STEPS):
        middle = 0.5 * (fine + coarse)
        if _clusters(vertices, middle)[1] <= max_vertices:
            coarse = middle
        else:
            fine = middle
    ids, count = _clusters(vertices, coarse)
    sizes = np.bincount(ids, minlength=count)
    means = np.stack([np.bincount(ids, vertices[:, axis], count) for axis in range(3)], axis=1) / sizes[:, None]
    distance = np.linalg.norm(vertices - means[ids], axis=1)
    order = np.lexsort((distance, ids))  # by cluster, nearest first
    first = np.searchsorted(ids[order], np.arange(count))
    representative = order[first]
    corners = ids[faces]
    kept = (corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2]) & (corners[:, 0] != corners[:, 2])
    corners = corners[kept]
    # One face per set of three clusters, whichever winding came first.
    _, unique = np.unique(np.sort(corners, axis=1), axis=0, return_index=True)
    return MeshLod(representative, corners[np.sort(unique)])
