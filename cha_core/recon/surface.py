"""Surface extraction: coarse-to-fine SDF evaluation near the surface, then marching cubes.

The grid starts at `coarse` cells per axis over the box and is refined by factors of two up
to `resolution`. At each refinement the known values are trilinearly upsampled and only the
nodes whose upsampled |SDF| lies within `band` coarse-cell diagonals of zero are evaluated
again; elsewhere the upsampled value keeps the right sign (an SDF changes by at most one
cell diagonal across a cell). Boundary nodes are forced outside, so marching cubes
(scikit-image) returns a closed surface; the largest connected component is kept.

Each refinement band is half as wide as the one before at twice the node density per axis, so it
holds about four times the nodes: progress reports weigh grid level k by 4^k (on the demo
keyframes the three levels of a 128 grid held 8 %, 16 % and 76 % of the evaluations; the weights
give 5 %, 19 % and 76 %).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as functional
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from cha_core.config import setting
from cha_core.physics.checks import check_finite
from cha_core.progress import Progress, report


@dataclass(frozen=True)
class ExtractionConfig:
    """resolution: cells per axis of the finest grid; coarse: of the first grid (resolution =
    coarse * 2^k); band: refinement band in coarse-cell diagonals; chunk: points per SDF call."""

    resolution: int = setting(128, "finest marching-cubes grid, cells per axis (coarse * 2^k; lower: faster, "
                                   "coarser)")
    coarse: int = setting(32, "first grid of the coarse-to-fine evaluation, cells per axis")
    band: float = setting(1.5, "refinement band around the surface, coarse-cell diagonals")
    chunk: int = setting(16384, "query points per SDF call")

    def validate(self) -> None:
        ratio = self.resolution / self.coarse if self.coarse > 0 else 0
        if self.coarse < 4 or ratio < 1 or ratio != 2 ** int(round(np.log2(ratio))):
            raise ValueError(f"resolution must be coarse * 2^k with coarse >= 4, got {self}")
        if not self.band > 0 or self.chunk < 1:
            raise ValueError(f"need band > 0 and chunk >= 1: {self}")


@dataclass
class ExtractedSurface:
    """vertices (N, 3) float64 and faces (M, 3) int64 of a closed, outward-oriented mesh;
    evaluations: SDF calls made (points); dense_evaluations: what a full grid would need."""

    vertices: np.ndarray
    faces: np.ndarray
    evaluations: int
    dense_evaluations: int


def _grid_points(low: np.ndarray, spacing: np.ndarray, index: np.ndarray) -> np.ndarray:
    return low + index * spacing


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected component (through shared vertices) with the most faces, reindexed."""
    if not len(faces):
        return vertices, faces
    count = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    columns = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = sparse.coo_matrix((np.ones(len(rows)), (rows, columns)), shape=(count, count))
    _, labels = connected_components(graph, directed=False)
    face_labels = labels[faces[:, 0]]
    keep_faces = faces[face_labels == np.bincount(face_labels).argmax()]
    used = np.unique(keep_faces)
    remap = np.full(count, -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep_faces]


_MARCHING_CUBES_PERCENT = 5.0
"""Share of a progress report left for marching cubes and the component search (after the SDF)."""


def extract_surface(sdf: Callable[[np.ndarray], np.ndarray], low: np.ndarray, high: np.ndarray,
                    config: ExtractionConfig = ExtractionConfig(), progress: Progress | None = None
                    ) -> ExtractedSurface:
    """Zero level set of `sdf` (points (N, 3) float64 -> (N,) metres, negative inside) in the
    box [low, high]; raises ValueError if the SDF is non-finite or has no zero crossing.
    progress (cha_core.progress): step "surface", after every chunk of SDF points."""
    config.validate()
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    check_finite("box", np.concatenate([low, high]))
    if low.shape != (3,) or high.shape != (3,) or np.any(high <= low):
        raise ValueError(f"need a box with low < high, got {low} and {high}")
    levels = (config.resolution // config.coarse).bit_length() - 1
    level_weights = 4.0 ** np.arange(levels + 1)
    level_starts = np.concatenate([[0.0], np.cumsum(level_weights)]) / level_weights.sum() * (
        100.0 - _MARCHING_CUBES_PERCENT)

    def evaluate(points: np.ndarray, level: int) -> np.ndarray:
        chunks = []
        for start in range(0, len(points), config.chunk):
            chunks.append(np.asarray(sdf(points[start:start + config.chunk]), np.float64))
            done = min(start + config.chunk, len(points)) / len(points)
            report(progress, "surface", level_starts[level] + done * (level_starts[level + 1] - level_starts[level]))
        values = np.concatenate(chunks) if chunks else np.zeros(0)
        if values.shape != (len(points),):
            raise ValueError(f"sdf returned {values.shape} for {len(points)} points")
        check_finite("sdf values", values)
        return values

    cells = config.coarse
    spacing = (high - low) / cells
    index = np.stack(np.meshgrid(*[np.arange(cells + 1)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    values = evaluate(_grid_points(low, spacing, index), 0).reshape((cells + 1,) * 3)
    evaluations = values.size
    for level in range(1, levels + 1):
        band = config.band * float(np.linalg.norm(spacing))
        cells *= 2
        spacing = (high - low) / cells
        upsampled = functional.interpolate(torch.from_numpy(values)[None, None], size=(cells + 1,) * 3,
                                           mode="trilinear", align_corners=True)[0, 0].numpy()
        active = np.argwhere(np.abs(upsampled) < band)
        upsampled[tuple(active.T)] = evaluate(_grid_points(low, spacing, active), level)
        evaluations += len(active)
        values = upsampled
    if not (values.min() < 0.0 < values.max()):
        raise ValueError("the SDF has no zero crossing in the box: nothing to extract")
    outside = float(np.linalg.norm(spacing))
    for axis in range(3):
        for end in (0, -1):
            face = [slice(None)] * 3
            face[axis] = end
            values[tuple(face)] = np.maximum(values[tuple(face)], outside)
    vertices, faces, _, _ = marching_cubes(values, level=0.0, spacing=tuple(spacing))
    vertices, faces = largest_component(vertices + low, faces.astype(np.int64))
    report(progress, "surface", 100.0)
    return ExtractedSurface(vertices, faces, evaluations, (config.resolution + 1) ** 3)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh (positive when faces are outward-oriented)."""
    corners = vertices[faces]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)
