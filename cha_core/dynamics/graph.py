"""Graphs of the dynamics network, built from 3-D positions only (never from mesh topology).

- garment graph: K nearest neighbours of every garment vertex in 3-D, made symmetric (an edge
  i→j for each neighbour pair in either direction, each pair once per direction). Holes, several
  components, non-manifold or missing faces and uneven sampling change nothing: only point
  positions enter, and every vertex has at least min(k, V − 1) neighbours.
- coarse nodes: farthest-point sampling of the rest vertices (a subset of the garment vertices),
  each fine vertex tied to its `interpolation_k` nearest coarse nodes by inverse-distance weights.
- body edges: for each garment vertex its nearest body vertices within a radius.
- push_out_of_body: the collision projection applied after each predicted step.

All index arrays are int64; edges are (2, E) rows (source, target), messages flow source → target.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree


def knn_edges(positions: np.ndarray, k: int = 8) -> np.ndarray:
    """Symmetric K-nearest-neighbour edges (2, E) of points (V, 3), no self loops, no duplicates.

    Each vertex gets its min(k, V − 1) nearest other vertices; the union with the reversed
    pairs makes the graph symmetric (E between V·k and 2·V·k).
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (V, 3), got {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions must be finite")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    count = len(positions)
    neighbours = min(k, count - 1)
    if neighbours < 1:
        return np.zeros((2, 0), np.int64)
    _, index = cKDTree(positions).query(positions, k=neighbours + 1)
    index = index.reshape(count, neighbours + 1)
    source = np.repeat(np.arange(count), neighbours + 1)
    target = index.reshape(-1)
    keep = source != target
    source, target = source[keep], target[keep]
    pairs = np.sort(np.concatenate([source * count + target, target * count + source]))
    pairs = pairs[np.concatenate([[True], pairs[1:] != pairs[:-1]])]  # = np.unique (which hashes: 30x slower at 50k)
    return np.stack([pairs // count, pairs % count]).astype(np.int64)


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices (count,) of `count` points (V, 3) chosen greedily, each farthest from those chosen."""
    points = np.asarray(points, np.float64)
    total = len(points)
    count = max(1, min(int(count), total))
    chosen = np.empty(count, np.int64)
    chosen[0] = start
    distance = np.full(total, np.inf)
    for slot in range(1, count):
        offset = points - points[chosen[slot - 1]]
        distance = np.minimum(distance, np.einsum("ij,ij->i", offset, offset))
        chosen[slot] = int(np.argmax(distance))
    return chosen


@dataclass(frozen=True)
class CoarseLevel:
    """The coarse layer of one garment (fixed per garment, from its rest shape).

    nodes (C,): garment vertex index of each coarse node;
    interpolation_index (V, m), interpolation_weight (V, m): each fine vertex's m nearest coarse
        nodes (rows into `nodes`) and inverse-distance weights summing to 1.
    """

    nodes: np.ndarray
    interpolation_index: np.ndarray
    interpolation_weight: np.ndarray


def coarse_level(rest_vertices: np.ndarray, ratio: float = 0.1, interpolation_k: int = 3,
                 min_nodes: int = 8) -> CoarseLevel:
    """Farthest-point-sample ⌈ratio·V⌉ (at least min_nodes) coarse nodes of rest_vertices (V, 3)."""
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"coarse ratio must lie in (0, 1], got {ratio}")
    rest = np.asarray(rest_vertices, np.float64)
    count = min(len(rest), max(min_nodes, int(np.ceil(ratio * len(rest)))))
    nodes = farthest_point_sampling(rest, count)
    neighbours = min(interpolation_k, count)
    distance, index = cKDTree(rest[nodes]).query(rest, k=neighbours)
    distance, index = distance.reshape(len(rest), neighbours), index.reshape(len(rest), neighbours)
    # a vertex that is itself a coarse node (distance 0) takes that node's value exactly
    inverse = 1.0 / np.maximum(distance, 1e-9)
    weight = inverse / inverse.sum(1, keepdims=True)
    return CoarseLevel(nodes, index.astype(np.int64), weight.astype(np.float32))


@dataclass(frozen=True)
class BodyEdges:
    """Body → garment edges: body vertex `body` (E,) to garment vertex `garment` (E,)."""

    body: np.ndarray
    garment: np.ndarray


@dataclass(frozen=True)
class BodyProximity:
    """Per garment vertex: nearest body vertex (V,) (−1 where none lies within the search radius),
    its outward unit normal (V, 3) (zero where none), the signed distance along it (V,) m
    (negative inside; the search radius where none), plus the body edges within the edge radius."""

    nearest: np.ndarray
    normal: np.ndarray
    signed_distance: np.ndarray
    edges: BodyEdges

    @property
    def near(self) -> np.ndarray:
        """(V,) bool: a body vertex lies within the search radius."""
        return self.nearest >= 0


def body_proximity(points: np.ndarray, body_tree: cKDTree, body_vertices: np.ndarray,
                   body_normals: np.ndarray, radius: float, k: int = 3, search_radius: float | None = None,
                   workers: int = 1) -> BodyProximity:
    """Nearest body vertices of garment points (V, 3) from a cKDTree of body_vertices (N, 3).

    The signed distance (p − b)·n to the nearest body vertex b's tangent plane approximates the
    body's signed distance function (exact to O(edge length²) near the surface); edges join each
    point to its k nearest body vertices closer than `radius`. The search stops at
    `search_radius` (default: radius), which keeps the KD-tree query cheap: points with no body
    vertex that close get nearest −1, a zero normal and signed distance = search_radius.
    workers: threads of the KD-tree query.
    """
    search = radius if search_radius is None else max(search_radius, radius)
    distance, index = body_tree.query(points, k=k, distance_upper_bound=search, workers=workers)
    distance, index = distance.reshape(len(points), k), index.reshape(len(points), k)
    near = np.isfinite(distance[:, 0])
    nearest = np.where(near, index[:, 0], -1)
    normal = np.zeros((len(points), 3))
    normal[near] = body_normals[nearest[near]]
    signed = np.full(len(points), float(search))
    signed[near] = np.einsum("ij,ij->i", points[near] - body_vertices[nearest[near]], normal[near])
    within = distance < radius
    garment = np.nonzero(within)[0]
    return BodyProximity(nearest.astype(np.int64), normal, signed,
                         BodyEdges(index[within].astype(np.int64), garment.astype(np.int64)))


def tether_to_anchor(points: np.ndarray, anchors: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Long-range attachment: points (V, 3) farther than radius (V,) m from their anchors (V, 3)
    (the skinned garment) moved onto that sphere, towards the anchor; the others unchanged (new array)."""
    offset = points - anchors
    distance = np.linalg.norm(offset, axis=1)
    beyond = distance > radius
    tethered = np.array(points, copy=True)
    scale = radius[beyond] / np.maximum(distance[beyond], 1e-12)
    tethered[beyond] = anchors[beyond] + offset[beyond] * scale[:, None]
    return tethered


def push_out_of_body(points: np.ndarray, proximity: BodyProximity, body_vertices: np.ndarray,
                     clearance: float) -> np.ndarray:
    """points (V, 3) with each one closer than `clearance` to the tangent plane of its nearest body
    vertex (from `proximity`, found for nearby positions) moved out along that vertex's normal
    to the clearance; vertices with no body near stay. Returns a new (V, 3) array."""
    near = proximity.near
    pushed = np.array(points, dtype=np.float64)
    nearest = proximity.nearest[near]
    distance = np.einsum("ij,ij->i", pushed[near] - body_vertices[nearest], proximity.normal[near])
    depth = np.maximum(clearance - distance, 0.0)
    pushed[near] += depth[:, None] * proximity.normal[near]
    return pushed


def without_inward_motion(moved: np.ndarray, before: np.ndarray, proximity: BodyProximity,
                          body_vertices: np.ndarray, margin: float) -> np.ndarray:
    """moved (V, 3) with the part of (moved − before) that points into the body removed for every
    vertex whose `before` position (V, 3) lies within `margin` m of its nearest body vertex's tangent
    plane (from `proximity`); other vertices keep their motion. Returns a new (V, 3) array."""
    near = proximity.near
    result = np.array(moved, dtype=np.float64)
    nearest, normal = proximity.nearest[near], proximity.normal[near]
    distance = np.einsum("ij,ij->i", before[near] - body_vertices[nearest], normal)
    inward = np.minimum(np.einsum("ij,ij->i", result[near] - before[near], normal), 0.0) * (distance < margin)
    result[near] -= inward[:, None] * normal
    return result


@dataclass(frozen=True)
class StrainLimiter:
    """Strain limiting on the rest-space KNN graph (topology-free), as one global projection.

    incidence (E, V) sparse: +1 at each undirected rest-neighbour pair's second vertex, −1 at its
    first, so incidence @ x gives the edge vectors; rest_length (E,) m; anchor: weight of staying
    at the given points against the edge targets (dimensionless: each edge term weighs 1).

    `apply` is a local–global projection (projective-dynamics style): the local step clamps every
    edge's length to [(1 − max_compression), (1 + max_stretch)] × rest length along its current
    direction, the global step moves all points at once to
        argmin_x Σ_e ‖(incidence x)_e − target_e‖² + anchor ‖x − points‖²,
    a sparse SPD system (incidence^T incidence + anchor I) factorised once per garment. One global
    step spreads a correction over the whole garment; the Jacobi edge averaging it replaces moved
    it one edge per pass, and with 4 passes per frame the held-out T-shirt's edges were still
    30 % (p90) over their rest length after 45 frames (docs/dynamics.md).
    """

    incidence: sparse.csr_matrix
    rest_length: np.ndarray
    anchor: float = 0.1

    @classmethod
    def build(cls, rest_vertices: np.ndarray, k: int = 6, anchor: float = 0.1) -> "StrainLimiter":
        if not anchor > 0:
            raise ValueError(f"anchor must be > 0, got {anchor}")
        rest = np.asarray(rest_vertices, np.float64)
        edges = knn_edges(rest, k)
        first, second = edges[:, edges[0] < edges[1]]  # each undirected pair once
        count = len(first)
        incidence = sparse.csr_matrix((np.concatenate([np.ones(count), -np.ones(count)]),
                                       (np.tile(np.arange(count), 2), np.concatenate([second, first]))),
                                      shape=(count, len(rest)))
        return cls(incidence, np.linalg.norm(rest[second] - rest[first], axis=1), float(anchor))

    @cached_property
    def _system(self):
        """(the LU factors of the global matrix (scipy SuperLU), incidence^T as CSR)."""
        transpose = self.incidence.T.tocsr()
        matrix = (transpose @ self.incidence + self.anchor * sparse.identity(self.incidence.shape[1])).tocsc()
        return splu(matrix), transpose

    def factorise(self) -> None:
        """Factorise the global matrix now (else on the first `apply`): ~25 ms at 4k vertices."""
        self._system  # a cached_property: computed on first access

    def apply(self, points: np.ndarray, max_stretch: float, iterations: int, max_compression: float | None = None
              ) -> np.ndarray:
        """(V, 3) new float64 array: points (V, 3) m after `iterations` local–global passes
        (stops early once no edge is outside its limits); max_compression None: edges may shorten freely."""
        x = np.array(points, dtype=np.float64)
        if self.incidence.shape[0] == 0 or iterations <= 0:
            return x
        upper = (1.0 + max_stretch) * self.rest_length
        lower = np.zeros_like(upper) if max_compression is None else (1.0 - max_compression) * self.rest_length
        factors, transpose = self._system
        anchored = self.anchor * x
        for _ in range(iterations):
            offset = self.incidence @ x
            length = np.sqrt(np.einsum("ij,ij->i", offset, offset))
            clamped = np.clip(length, lower, upper)
            if np.array_equal(clamped, length):
                break
            target = offset * (clamped / np.maximum(length, 1e-12))[:, None]
            right = transpose @ target + anchored
            x = factors.solve(right)
        return x
