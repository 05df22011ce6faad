"""Small analytic scenes for tests and benchmarks: a square cloth grid and simple bodies."""
from __future__ import annotations

import numpy as np
import trimesh


def grid_cloth(cells: int = 10, size: float = 0.3, height: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal square cloth in the x-z plane at y = height, centred on the y axis.

    Returns vertices ((cells+1)², 3) m and faces (2 cells², 3), wound so the normals point up (+y).
    """
    if cells < 1 or size <= 0:
        raise ValueError("cells must be >= 1 and size > 0")
    ticks = np.linspace(-0.5 * size, 0.5 * size, cells + 1)
    grid_x, grid_z = np.meshgrid(ticks, ticks, indexing="ij")
    vertices = np.stack([grid_x.ravel(), np.full(grid_x.size, height), grid_z.ravel()], 1)
    index = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, c], 1)])
    return vertices, faces.astype(np.int64)


def sphere_body(radius: float = 0.15, centre: tuple[float, float, float] = (0.0, 0.0, 0.0),
                subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere body (outward winding): vertices (N, 3) m, faces (M, 3)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices) + np.asarray(centre), np.asarray(mesh.faces, np.int64)


def capsule_body(start: np.ndarray, end: np.ndarray, radius: float, sections: int = 12
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Capsule (a limb) from `start` to `end` (3,) m with `radius`, outward winding."""
    start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length <= 0 or radius <= 0:
        raise ValueError("capsule needs distinct end points and radius > 0")
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[sections, sections])
    rotation = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)
    mesh.apply_transform(rotation)
    mesh.apply_translation(0.5 * (start + end))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64)


def merge_meshes(*meshes: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes into one vertex/face list (overlaps and intersections are kept)."""
    vertices, faces, offset = [], [], 0
    for mesh_vertices, mesh_faces in meshes:
        vertices.append(np.asarray(mesh_vertices, np.float64))
        faces.append(np.asarray(mesh_faces, np.int64) + offset)
        offset += len(mesh_vertices)
    return np.concatenate(vertices), np.concatenate(faces)
