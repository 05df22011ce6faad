"""Inputs of the dynamics network for one garment and one frame (float32 torch, CPU).

Everything the network sees is local or relative, so one model covers garment types, sizes and
resolutions: per vertex its velocity, the body's proximity (signed distance and normal of the
nearest body vertex, that vertex's velocity relative to the garment; zeros and the search radius when no body vertex lies
within `proximity_radius`) and the normalised material; per edge the current and rest offsets to the neighbour (and their lengths) and the
relative velocity; per body edge the offset to the body vertex, its length, the relative
velocity and the body normal. Lengths are divided by the layer's length scale, velocities by a
velocity scale, and every feature is clipped to ±`feature_clip` so teleporting bodies or huge
velocities give finite, bounded inputs.

Proximity is measured at the inertial prediction x̃ = x_t + v Δt against the body at t + 1.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy import sparse
from scipy.spatial import cKDTree

from cha_core.dynamics.graph import BodyProximity, CoarseLevel, body_proximity, coarse_level, knn_edges
from cha_core.garments import HOOD_RANGES, Material

NODE_FEATURES = 14
EDGE_FEATURES = 11
BODY_EDGE_FEATURES = 10
MATERIAL_KEYS = ("lame_mu", "lame_lambda", "bending_stiffness", "density")


@dataclass(frozen=True)
class FeatureConfig:
    """Graph and feature settings shared by training and inference.

    k: garment KNN neighbours (fine and coarse graphs); coarse_ratio: coarse nodes per vertex;
    interpolation_k: coarse nodes blended into each fine vertex; body_radius m and body_k: body
    edges per vertex; proximity_radius m: how far the nearest body vertex is searched (node
    features of farther vertices say "no body near"); fine/coarse_length_scale m, velocity_scale
    m/s: feature normalisation; feature_clip: bound of every normalised feature; rebuild_every:
    frames between rebuilds of the KNN graphs on the current positions (1: every frame).
    """

    k: int = 6
    coarse_ratio: float = 0.1
    interpolation_k: int = 3
    body_radius: float = 0.05
    body_k: int = 3
    proximity_radius: float = 0.1
    fine_length_scale: float = 0.02
    coarse_length_scale: float = 0.06
    velocity_scale: float = 1.0
    feature_clip: float = 10.0
    rebuild_every: int = 10

    def validate(self) -> None:
        if self.k < 1 or self.body_k < 1 or self.interpolation_k < 1 or self.rebuild_every < 1:
            raise ValueError(f"k, body_k, interpolation_k, rebuild_every must be >= 1: {self}")
        if not 0.0 < self.coarse_ratio <= 1.0:
            raise ValueError(f"coarse_ratio must lie in (0, 1]: {self.coarse_ratio}")
        if self.proximity_radius < self.body_radius:
            raise ValueError(f"proximity_radius must be >= body_radius: {self}")
        for name in ("body_radius", "proximity_radius", "fine_length_scale", "coarse_length_scale", "velocity_scale", "feature_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0: {self}")


def normalised_material(material: Material) -> np.ndarray:
    """(4,) float32 in [−1, 1] over the HOOD ranges: log μ, log λ, log bending, density
    (values outside the ranges extrapolate linearly; bending 0 is floored at 1e-12 N m)."""
    values = []
    for key in MATERIAL_KEYS:
        bounds, value = HOOD_RANGES[key], float(getattr(material, key))
        if key == "density":
            low, high, value = bounds.low, bounds.high, value
        else:
            low, high, value = np.log(bounds.low), np.log(bounds.high), np.log(max(value, 1e-12))
        values.append(2.0 * (value - low) / (high - low) - 1.0)
    return np.asarray(values, np.float32)


@dataclass(frozen=True)
class GarmentGraph:
    """Per-garment constants: rest vertices (V, 3) float32, normalised material (4,), coarse level."""

    rest_vertices: np.ndarray
    material: np.ndarray
    coarse: CoarseLevel

    @classmethod
    def build(cls, rest_vertices: np.ndarray, material: Material, config: FeatureConfig) -> "GarmentGraph":
        rest = np.asarray(rest_vertices, np.float32)
        if rest.ndim != 2 or rest.shape[1] != 3 or len(rest) < 2:
            raise ValueError(f"rest_vertices must have shape (V >= 2, 3), got {rest.shape}")
        if not np.all(np.isfinite(rest)):
            raise ValueError("rest_vertices must be finite")
        return cls(rest, normalised_material(material),
                   coarse_level(rest, config.coarse_ratio, config.interpolation_k))


@dataclass
class FrameInputs:
    """Network inputs of one frame (torch float32 / int64). V fine vertices, C coarse nodes.

    node (V, NODE_FEATURES); edges (2, E) and edge (E, EDGE_FEATURES) on the fine graph;
    body_edges (2, Eb) rows (body vertex, garment vertex), body_edge (Eb, BODY_EDGE_FEATURES);
    coarse_nodes (C,) fine indices; coarse_edges (2, Ec) over coarse rows, coarse_edge (Ec, EDGE_FEATURES);
    coarse_body_target (Ec_b,) coarse rows of the body edges that end at coarse nodes and
    coarse_body_edge (Ec_b, BODY_EDGE_FEATURES); interpolation_index / _weight (V, m);
    proximity: the body proximity of the inertial prediction (numpy; the training loss takes its
    collision contacts from it).
    """

    node: torch.Tensor
    edges: torch.Tensor
    edge: torch.Tensor
    body_target: torch.Tensor
    body_edge: torch.Tensor
    coarse_nodes: torch.Tensor
    coarse_edges: torch.Tensor
    coarse_edge: torch.Tensor
    coarse_body_target: torch.Tensor
    coarse_body_edge: torch.Tensor
    interpolation_index: torch.Tensor
    interpolation_weight: torch.Tensor
    proximity: BodyProximity | None = None


def concatenate_inputs(inputs: list[FrameInputs]) -> tuple[FrameInputs, list[int]]:
    """Several garments' inputs as one graph of disjoint parts (indices offset by the rows before):
    (FrameInputs, row offsets [0, V_0, V_0 + V_1, ...]). The network's outputs split at the offsets are
    each garment's own (message passing never crosses parts); proximity is left out (per garment)."""
    if not inputs:
        raise ValueError("need at least one garment's inputs")
    rows, coarse_rows = [0], [0]
    for part in inputs:
        rows.append(rows[-1] + part.node.shape[0])
        coarse_rows.append(coarse_rows[-1] + part.coarse_nodes.shape[0])
    fine_offset = {"edges", "body_target", "coarse_nodes"}
    coarse_offset = {"coarse_edges", "coarse_body_target", "interpolation_index"}
    columns = {int(part.interpolation_index.shape[1]) for part in inputs}
    if len(columns) != 1:
        raise ValueError(f"garments need one interpolation width to be joined, got {sorted(columns)}")
    joined = {}
    for item in fields(FrameInputs):
        if item.name == "proximity":
            continue
        values = []
        for index, part in enumerate(inputs):
            value = getattr(part, item.name)
            if item.name in fine_offset:
                value = value + rows[index]
            elif item.name in coarse_offset:
                value = value + coarse_rows[index]
            values.append(value)
        joined[item.name] = torch.cat(values, dim=1 if item.name in ("edges", "coarse_edges") else 0)
    return FrameInputs(**joined), rows


@dataclass
class GraphCache:
    """KNN graphs reused between rebuilds: fine edges (2, E) and coarse edges (2, Ec) numpy, with
    their rest-offset features (E, 4) / (Ec, 4) float32 (constant while the graph is; None: filled
    in by the first frame_inputs that uses the cache)."""

    fine: np.ndarray
    coarse: np.ndarray
    age: int = 0
    fine_rest: np.ndarray | None = None
    coarse_rest: np.ndarray | None = None

    @classmethod
    def build(cls, garment: "GarmentGraph", x: np.ndarray, config: FeatureConfig) -> "GraphCache":
        """KNN graphs of the garment at positions x (V, 3)."""
        nodes = garment.coarse.nodes
        cache = cls(knn_edges(x, config.k), knn_edges(x[nodes], config.k))
        cache.fill_rest_features(garment, config)
        return cache

    def fill_rest_features(self, garment: "GarmentGraph", config: FeatureConfig) -> None:
        rest = garment.rest_vertices
        if self.fine_rest is None:
            self.fine_rest = _offset_features(self.fine, rest, config.fine_length_scale, config.feature_clip)
        if self.coarse_rest is None:
            self.coarse_rest = _offset_features(self.coarse, rest[garment.coarse.nodes], config.coarse_length_scale,
                                                config.feature_clip)


class BodySurface:
    """The fixed triangulation of a body (faces (M, 3)) with its sparse vertex–face incidence, so
    per-frame area-weighted vertex normals cost one sparse product."""

    def __init__(self, faces: np.ndarray, vertex_count: int):
        self.faces = np.asarray(faces, np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.size == 0:
            raise ValueError(f"body faces must have shape (M >= 1, 3), got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= vertex_count:
            raise ValueError(f"body faces index outside the {vertex_count} body vertices")
        rows = self.faces.reshape(-1)
        columns = np.repeat(np.arange(len(self.faces)), 3)
        self.vertex_count = vertex_count
        self.incidence = sparse.csr_matrix((np.ones(len(rows)), (rows, columns)),
                                           shape=(vertex_count, len(self.faces)))

    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        """(N, 3) unit area-weighted vertex normals of vertices (N, 3)."""
        first = vertices[self.faces[:, 0]]
        u, v = vertices[self.faces[:, 1]] - first, vertices[self.faces[:, 2]] - first
        cross = np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                          u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], 1)
        normals = self.incidence @ cross
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)


class BodyFrame:
    """A body at one frame prepared for proximity queries: vertices (N, 3), per-vertex normals, KD-tree.

    faces: (M, 3) array, or a BodySurface of the same body to reuse between frames (faster).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray | BodySurface):
        self.vertices = np.asarray(vertices, np.float64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or not np.all(np.isfinite(self.vertices)):
            raise ValueError(f"body vertices must be finite (N, 3), got {self.vertices.shape}")
        surface = faces if isinstance(faces, BodySurface) else BodySurface(faces, len(self.vertices))
        if surface.vertex_count != len(self.vertices):
            raise ValueError(f"body surface has {surface.vertex_count} vertices, the frame {len(self.vertices)}")
        self.surface = surface
        self.normals = surface.vertex_normals(self.vertices)
        self.tree = cKDTree(self.vertices, balanced_tree=False, compact_nodes=False)  # 2x faster to build, same queries


def _clip(values: np.ndarray, bound: float) -> np.ndarray:
    return np.clip(values, -bound, bound)


def _offset_features(edges: np.ndarray, points: np.ndarray, length_scale: float, clip: float) -> np.ndarray:
    """(E, 4) float32: clipped source − target offsets / length_scale and their lengths."""
    offset = (points[edges[0]] - points[edges[1]]).astype(np.float32) / np.float32(length_scale)
    length = np.sqrt(np.einsum("ij,ij->i", offset, offset))[:, None]
    return np.clip(np.concatenate([offset, length], 1), -clip, clip)


def _edge_features(edges: np.ndarray, rest_features: np.ndarray, x: np.ndarray, velocity: np.ndarray,
                   length_scale: float, config: FeatureConfig) -> np.ndarray:
    """(E, EDGE_FEATURES) float32: current offset and length, rest offset and length, relative velocity."""
    source, target = edges
    features = np.empty((len(source), EDGE_FEATURES), np.float32)
    features[:, :4] = _offset_features(edges, x, length_scale, config.feature_clip)
    features[:, 4:8] = rest_features
    relative = (velocity[source] - velocity[target]).astype(np.float32) / np.float32(config.velocity_scale)
    features[:, 8:] = np.clip(relative, -config.feature_clip, config.feature_clip)
    return features


def frame_inputs(garment: GarmentGraph, x_current: np.ndarray, x_previous: np.ndarray, body_next: BodyFrame,
                 body_velocity: np.ndarray, dt: float, config: FeatureConfig,
                 cache: GraphCache | None = None) -> tuple[FrameInputs, GraphCache]:
    """Features of one frame.

    Args:
        garment: the garment's constants; x_current, x_previous (V, 3) m: garment at t and t − 1;
        body_next: the body at t + 1; body_velocity (N, 3) m/s: (body_{t+1} − body_t) / Δt;
        dt: s; cache: graphs from an earlier frame, rebuilt once `rebuild_every` frames old.
    Returns:
        (FrameInputs, the cache to pass next frame).
    """
    x = np.asarray(x_current, np.float64)
    velocity = (x - np.asarray(x_previous, np.float64)) / dt
    if x.shape != garment.rest_vertices.shape:
        raise ValueError(f"garment positions must have shape {garment.rest_vertices.shape}, got {x.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(velocity))):
        raise ValueError("garment positions must be finite")
    coarse = garment.coarse
    if cache is None or cache.age >= config.rebuild_every:
        cache = GraphCache.build(garment, x, config)
    cache.fill_rest_features(garment, config)
    cache.age += 1
    predicted = x + velocity * dt
    proximity = body_proximity(predicted, body_next.tree, body_next.vertices, body_next.normals,
                               config.body_radius, config.body_k, config.proximity_radius,
                               workers=torch.get_num_threads())
    clip, vs, ls = config.feature_clip, config.velocity_scale, config.fine_length_scale
    near = proximity.near
    body_relative_velocity = np.zeros_like(velocity)
    body_relative_velocity[near] = (body_velocity[proximity.nearest[near]] - velocity[near]) / vs
    node = np.concatenate([_clip(velocity / vs, clip), _clip(proximity.signed_distance[:, None] / ls, clip),
                           proximity.normal, _clip(body_relative_velocity, clip),
                           np.broadcast_to(garment.material, (len(x), 4))], 1)
    edges = proximity.edges
    body_offset = (body_next.vertices[edges.body] - predicted[edges.garment]) / ls
    body_edge = np.concatenate([_clip(body_offset, clip), np.linalg.norm(body_offset, axis=1, keepdims=True),
                                _clip((body_velocity[edges.body] - velocity[edges.garment]) / vs, clip),
                                body_next.normals[edges.body]], 1)
    coarse_row = np.full(len(x), -1, np.int64)
    coarse_row[coarse.nodes] = np.arange(len(coarse.nodes))
    at_coarse = coarse_row[edges.garment] >= 0
    coarse_x, coarse_velocity = x[coarse.nodes], velocity[coarse.nodes]

    def tensor(values: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))

    def index(values: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(values, dtype=np.int64))

    inputs = FrameInputs(
        node=tensor(node), edges=index(cache.fine),
        edge=tensor(_edge_features(cache.fine, cache.fine_rest, x, velocity, ls, config)),
        body_target=index(edges.garment), body_edge=tensor(body_edge.reshape(-1, BODY_EDGE_FEATURES)),
        coarse_nodes=index(coarse.nodes), coarse_edges=index(cache.coarse),
        coarse_edge=tensor(_edge_features(cache.coarse, cache.coarse_rest, coarse_x, coarse_velocity,
                                          config.coarse_length_scale, config)),
        coarse_body_target=index(coarse_row[edges.garment[at_coarse]]),
        coarse_body_edge=tensor(body_edge[at_coarse].reshape(-1, BODY_EDGE_FEATURES)),
        interpolation_index=index(coarse.interpolation_index),
        interpolation_weight=torch.from_numpy(coarse.interpolation_weight), proximity=proximity)
    return inputs, cache
