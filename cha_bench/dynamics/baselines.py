"""Baselines of `cha bench dynamics` (Table I): a SNUG-like per-garment pose MLP and a HOOD-like
hierarchical topology-graph network, both trained self-supervised with the same physics loss
as the dynamics network (cha_core.dynamics.loss, Eq. 14).

SNUG-like (Santesteban et al. 2022, simplified): one MLP per garment maps the body pose of a
frame (SMPL-X body joint rotations, their change since the last frame, gravity and the root
velocity in the root frame) to canonical per-vertex displacements d; the garment is then
skinned, x_t = LBS_t(r + d_t). Training minimises the incremental potential of x_{t+1} with
(x_t, x_{t−1}) the model's own (detached) predictions at the previous frames; body contacts are
linearised once per frame at the skinned garment (closest body point), as SNUG's
nearest-body-vertex collision term. No dynamics state: the output depends on the pose
(and its first difference) only, so it cannot produce free swinging.

HOOD-like (Grigorev et al. 2023, simplified to two levels): the same ClothDynamicsNet
(GraphLevel message passing, identical parameter count) on graphs built from the mesh
topology instead of 3-D KNN: the fine graph is the mesh edges, the coarse graph joins the
coarse nodes whose geodesic Voronoi cells on the mesh touch (multi-source Dijkstra over the
edges), so messages only travel along the cloth. The graphs never change (no rebuild); they
are handed to the existing trainer and inference through a GraphCache that never expires.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial.transform import Rotation
from torch import nn
from tqdm import tqdm

from cha_core.dynamics.features import FeatureConfig, GarmentGraph, GraphCache
from cha_core.dynamics.inference import ClothDynamics, GarmentState
from cha_core.dynamics.loss import GarmentPhysics
from cha_core.dynamics.sequences import TrainingSequence
from cha_core.dynamics.train import Trainer, TrainConfig
from cha_core.dynamics.model import ModelConfig
from cha_core.garments import Material
from cha_core.garments.geometry import adjacency
from cha_core.physics import ClothTopology, StepProblem, body_contacts, incremental_potential

NEVER_REBUILD = 2 ** 62
"""FeatureConfig.rebuild_every of the topology graphs: the cache age never reaches it."""
POSE_FEATURES = 21 * 3 * 2 + 3 + 3


# ---------------------------------------------------------------- SNUG-like pose MLP

@dataclass
class SkinnedMotion:
    """A garment skinned through a body motion (float32 unless noted).

    transforms (T, V, 3, 4): per-vertex blended LBS transform, x = A r + b;
    features (T, POSE_FEATURES): pose features (see pose_features);
    body_vertices (T, N, 3) float64; body_faces (M, 3); dt s.
    """

    transforms: np.ndarray
    features: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float

    @property
    def frame_count(self) -> int:
        return int(self.transforms.shape[0])

    def skin(self, rest: np.ndarray) -> np.ndarray:
        """(T, V, 3) positions of canonical rest (V, 3) or per-frame canonical (T, V, 3) points."""
        points = np.broadcast_to(rest, (self.frame_count,) + np.shape(rest)[-2:])
        return (np.einsum("tvij,tvj->tvi", self.transforms[..., :3], points) + self.transforms[..., 3])


def pose_features(global_orient: np.ndarray, body_pose: np.ndarray, transl: np.ndarray, dt: float) -> np.ndarray:
    """(T, POSE_FEATURES) float32 from SMPL-X axis-angles global_orient (T, 3), body_pose (T, 21, 3)
    and root translation (T, 3) m: body_pose, its change since the previous frame (0 at frame 0),
    gravity's direction and the root velocity (m/s) in the root frame."""
    body = np.asarray(body_pose, np.float64).reshape(len(body_pose), -1)
    change = np.diff(body, axis=0, prepend=body[:1])
    root = Rotation.from_rotvec(np.asarray(global_orient, np.float64))
    gravity = root.inv().apply(np.array([0.0, -1.0, 0.0]))
    velocity = np.diff(np.asarray(transl, np.float64), axis=0, prepend=np.asarray(transl[:1], np.float64)) / dt
    features = np.concatenate([body, change, gravity, root.inv().apply(velocity)], 1)
    if features.shape[1] != POSE_FEATURES or not np.all(np.isfinite(features)):
        raise ValueError(f"pose features must be finite with {POSE_FEATURES} columns, got {features.shape}")
    return features.astype(np.float32)


def skinned_motion(avatar, garment_index: int, params: list, dt: float) -> SkinnedMotion:
    """Skin garment `garment_index` of the avatar through SMPL-X params (T SmplxParams)."""
    from cha_core.drive.poser import AvatarPoser

    class _Recorder(AvatarPoser):
        """An AvatarPoser that keeps the bone transforms of the last pose() call."""

        def skin(self, rotations, translation=None):
            skeleton = self.avatar.skeleton
            with torch.inference_mode():
                rotations_t = torch.as_tensor(rotations, dtype=torch.float32)
                rotations_t = rotations_t[None] if rotations_t.ndim == 3 else rotations_t
                translation_t = None if translation is None else torch.as_tensor(translation, dtype=torch.float32
                                                                                ).reshape(1, 3)
                self.last_affine = skeleton.skinning_matrices(skeleton.forward(rotations_t, translation_t)
                                                              )[0, :, :3, :].numpy().reshape(-1, 12)
            return super().skin(rotations, translation)

    poser = _Recorder(avatar)
    mesh = avatar.garments[garment_index].mesh
    rows = np.repeat(np.arange(len(mesh.vertices)), mesh.skin_bones.shape[1])
    weights = sparse.csr_matrix((mesh.skin_weights.reshape(-1).astype(np.float32),
                                 (rows, mesh.skin_bones.reshape(-1))),
                                shape=(len(mesh.vertices), avatar.skeleton.bone_count))
    transforms, bodies = [], []
    for frame_params in params:
        body, _ = poser.pose(frame_params)
        transforms.append((weights @ poser.last_affine).reshape(-1, 3, 4))
        bodies.append(body)
    features = pose_features(np.stack([p.global_orient for p in params]), np.stack([p.body_pose for p in params]),
                             np.stack([p.transl for p in params]), dt)
    return SkinnedMotion(np.stack(transforms).astype(np.float32), features, np.stack(bodies).astype(np.float64),
                         np.asarray(avatar.body.faces, np.int64), float(dt))


@dataclass(frozen=True)
class PoseMLPConfig:
    """SNUG-like baseline: MLP width / hidden layers, displacement_scale m (output × scale),
    training budget (steps and minutes, whichever ends first), frames per step, learning rate."""

    hidden: int = 256
    layers: int = 2
    displacement_scale: float = 0.02
    steps: int = 600
    minutes: float = 1.5
    batch: int = 8
    learning_rate: float = 1e-3
    seed: int = 0

    def validate(self) -> None:
        if self.hidden < 4 or self.layers < 1 or self.steps < 1 or self.batch < 1:
            raise ValueError(f"need hidden >= 4, layers >= 1, steps >= 1, batch >= 1: {self}")
        if not (self.displacement_scale > 0 and self.minutes > 0 and self.learning_rate > 0):
            raise ValueError(f"displacement_scale, minutes and learning_rate must be > 0: {self}")


class PoseDisplacementMLP(nn.Module):
    """features (B, POSE_FEATURES) -> canonical displacements (B, V, 3) m (zero at initialisation)."""

    def __init__(self, vertex_count: int, config: PoseMLPConfig):
        super().__init__()
        config.validate()
        layers: list[nn.Module] = []
        width = POSE_FEATURES
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.SiLU()]
            width = config.hidden
        output = nn.Linear(width, 3 * vertex_count)
        nn.init.zeros_(output.weight)
        nn.init.zeros_(output.bias)
        self.network = nn.Sequential(*layers, output)
        self.vertex_count = vertex_count
        self.scale = config.displacement_scale

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim != 2 or features.shape[1] != POSE_FEATURES:
            raise ValueError(f"features must be (B, {POSE_FEATURES}), got {tuple(features.shape)}")
        return self.scale * self.network(features).reshape(len(features), self.vertex_count, 3)


def _skin_torch(transforms: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """x = A p + b: transforms (B, V, 3, 4), points (B, V, 3) -> (B, V, 3)."""
    return torch.einsum("bvij,bvj->bvi", transforms[..., :3], points) + transforms[..., 3]


@dataclass
class _MotionTensors:
    transforms: torch.Tensor
    features: torch.Tensor
    contact_points: torch.Tensor
    contact_normals: torch.Tensor
    dt: float


class PoseMLPBaseline:
    """SNUG-like per-garment baseline (module docstring): train(motions), then rollout(motion).

    Args:
        rest_vertices (V, 3), faces (F, 3): the garment's canonical rest mesh; material: its cloth.
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, material: Material,
                 config: PoseMLPConfig | None = None):
        self.config = config or PoseMLPConfig()
        self.config.validate()
        self.rest = np.asarray(rest_vertices, np.float32)
        if self.rest.ndim != 2 or self.rest.shape[1] != 3 or not np.all(np.isfinite(self.rest)):
            raise ValueError(f"rest_vertices must be finite (V, 3), got {self.rest.shape}")
        torch.manual_seed(self.config.seed)
        self.model = PoseDisplacementMLP(len(self.rest), self.config)
        self.physics = GarmentPhysics.build(ClothTopology.from_mesh(self.rest, faces), material)
        self.history: list[float] = []
        self.seconds = 0.0

    def _prepare(self, motion: SkinnedMotion) -> _MotionTensors:
        if motion.transforms.shape[1] != len(self.rest):
            raise ValueError(f"motion has {motion.transforms.shape[1]} vertices, the garment {len(self.rest)}")
        skinned = motion.skin(self.rest)
        points, normals = [], []
        for frame in range(motion.frame_count):
            contact = body_contacts(skinned[frame], motion.body_vertices[frame], motion.body_faces)
            points.append(contact.point)
            normals.append(contact.normal)
        return _MotionTensors(torch.from_numpy(motion.transforms), torch.from_numpy(motion.features),
                              torch.as_tensor(np.stack(points), dtype=torch.float32),
                              torch.as_tensor(np.stack(normals), dtype=torch.float32), motion.dt)

    def _positions(self, motion: _MotionTensors, frames: torch.Tensor) -> torch.Tensor:
        rest = torch.from_numpy(self.rest)[None]
        return _skin_torch(motion.transforms[frames], rest + self.model(motion.features[frames]))

    def batch_loss(self, motion: _MotionTensors, frames: torch.Tensor) -> torch.Tensor:
        """Mean physics loss (J/kg) of x_{t+1} for target frames t + 1 = `frames` (B,) (all >= 2),
        with x_t, x_{t−1} the model's detached predictions."""
        with torch.no_grad():
            x_current = self._positions(motion, frames - 1)
            x_previous = self._positions(motion, frames - 2)
        x_next = self._positions(motion, frames)
        physics = self.physics
        problem = StepProblem(physics.topology, physics.params, x_current, x_previous, physics.masses,
                              motion.contact_points[frames], motion.contact_normals[frames], motion.dt,
                              2e-3, 1e6)
        return (incremental_potential(x_next, problem) / physics.masses.sum()).mean()

    def train(self, motions: list[SkinnedMotion], progress: bool = False) -> list[float]:
        """Train on the motions (each >= 3 frames) within the step / minute budget; returns the
        per-step losses (J/kg)."""
        motions = [motion for motion in motions if motion.frame_count >= 3]
        if not motions:
            raise ValueError("need at least one motion of >= 3 frames")
        prepared = [self._prepare(motion) for motion in motions]
        config = self.config
        optimiser = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)
        rng = np.random.default_rng(config.seed)
        bar = tqdm(range(config.steps), desc="train SNUG-like", unit="step", disable=not progress, leave=False)
        for _ in bar:
            if self.seconds >= 60.0 * config.minutes:
                break
            started = time.perf_counter()
            motion = prepared[int(rng.integers(len(prepared)))]
            frames = torch.as_tensor(rng.integers(2, len(motion.features), config.batch), dtype=torch.int64)
            loss = self.batch_loss(motion, frames)
            optimiser.zero_grad(set_to_none=True)
            if torch.isfinite(loss):
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
                optimiser.step()
            self.history.append(float(loss.detach()))
            self.seconds += time.perf_counter() - started
        return self.history

    def rollout(self, motion: SkinnedMotion, start: np.ndarray) -> tuple[np.ndarray, float]:
        """Positions (T, V, 3) float64 (frame 0 = `start` (V, 3)) and mean ms per predicted frame
        (MLP + skinning)."""
        tensors_transforms = torch.from_numpy(motion.transforms)
        rest = torch.from_numpy(self.rest)
        out = [np.asarray(start, np.float64)]
        started = time.perf_counter()
        with torch.inference_mode():
            for frame in range(1, motion.frame_count):
                displaced = rest + self.model(torch.from_numpy(motion.features[frame:frame + 1]))[0]
                out.append(_skin_torch(tensors_transforms[frame:frame + 1], displaced[None])[0].double().numpy())
        elapsed = 1e3 * (time.perf_counter() - started) / max(motion.frame_count - 1, 1)
        return np.stack(out), elapsed


# ---------------------------------------------------------------- HOOD-like topology graph

def mesh_edges(vertex_count: int, faces: np.ndarray) -> np.ndarray:
    """(2, E) int64 directed mesh edges, both directions, each once (messages source → target)."""
    matrix = adjacency(vertex_count, np.asarray(faces, np.int64)).tocoo()
    order = np.lexsort((matrix.col, matrix.row))
    return np.stack([matrix.row[order], matrix.col[order]]).astype(np.int64)


def topology_coarse_edges(rest_vertices: np.ndarray, faces: np.ndarray, coarse_nodes: np.ndarray) -> np.ndarray:
    """(2, Ec) int64 edges between coarse rows whose geodesic Voronoi cells on the mesh touch.

    Each vertex belongs to its nearest coarse node along the mesh edges (multi-source Dijkstra,
    edge-length weights); a mesh edge between cells of nodes a ≠ b joins a and b (both
    directions). Vertices unreachable from any coarse node (a component without one) join no cell.
    """
    rest = np.asarray(rest_vertices, np.float64)
    edges = mesh_edges(len(rest), faces)
    lengths = np.maximum(np.linalg.norm(rest[edges[0]] - rest[edges[1]], axis=1), 1e-12)
    graph = sparse.csr_matrix((lengths, (edges[0], edges[1])), shape=(len(rest), len(rest)))
    nodes = np.asarray(coarse_nodes, np.int64)
    _, _, sources = csgraph.dijkstra(graph, indices=nodes, min_only=True, return_predecessors=True)
    row_of = np.full(len(rest), -1, np.int64)
    row_of[nodes] = np.arange(len(nodes))
    cell = np.where(sources >= 0, row_of[np.clip(sources, 0, None)], -1)
    a, b = cell[edges[0]], cell[edges[1]]
    keep = (a >= 0) & (b >= 0) & (a != b)
    count = len(nodes)
    pairs = np.unique(a[keep] * count + b[keep])
    return np.stack([pairs // count, pairs % count]).astype(np.int64)


def topology_cache(graph: GarmentGraph, faces: np.ndarray) -> GraphCache:
    """The fixed topology graphs of a garment as a GraphCache (with NEVER_REBUILD it is never replaced;
    frame_inputs fills in its rest features)."""
    rest = graph.rest_vertices
    return GraphCache(mesh_edges(len(rest), faces), topology_coarse_edges(rest, faces, graph.coarse.nodes))


def topology_feature_config(base: FeatureConfig | None = None) -> FeatureConfig:
    """base (default FeatureConfig()) with the graphs never rebuilt."""
    return replace(base or FeatureConfig(), rebuild_every=NEVER_REBUILD)


class TopologyTrainer(Trainer):
    """The dynamics Trainer on topology graphs: each rollout starts with its garment's fixed
    mesh-topology cache (feature_config must never rebuild: topology_feature_config)."""

    def __init__(self, sequences: list[TrainingSequence], model_config: ModelConfig | None = None,
                 feature_config: FeatureConfig | None = None, train_config: TrainConfig | None = None,
                 recipe: list[dict] | None = None):
        feature_config = feature_config or topology_feature_config()
        if feature_config.rebuild_every != NEVER_REBUILD:
            raise ValueError("the topology trainer needs feature_config.rebuild_every == NEVER_REBUILD")
        super().__init__(sequences, model_config, feature_config, train_config, recipe)
        self._topology: dict[int, GraphCache] = {}

    def _start_rollout(self, index: int):
        rollout = super()._start_rollout(index)
        if index not in self._topology:
            self._topology[index] = topology_cache(rollout.graph, self.sequences[index].faces)
        rollout.cache = replace(self._topology[index], age=0)
        return rollout


def start_on_topology(dynamics: ClothDynamics, faces: np.ndarray, *args, **kwargs) -> GarmentState:
    """dynamics.start(*args, **kwargs) with the garment's topology graphs (faces (F, 3)) in the
    state's cache; `dynamics` must come from a topology-trained checkpoint (never rebuilds)."""
    if dynamics.feature_config.rebuild_every != NEVER_REBUILD:
        raise ValueError("this ClothDynamics rebuilds KNN graphs; load a topology-trained checkpoint")
    state = dynamics.start(*args, **kwargs)
    state.cache = topology_cache(state.graph, faces)
    return state


def train_graph_model(sequences: list[TrainingSequence], model_config: ModelConfig, feature_config: FeatureConfig,
                      steps: int, minutes: float, topology: bool, seed: int = 0, recipe: list[dict] | None = None,
                      progress: bool = False) -> dict:
    """A short two-stage training of ClothDynamicsNet (KNN graphs, or topology graphs when
    `topology`) with the dynamics Trainer; returns the checkpoint dict (ClothDynamics loads it)."""
    train_config = TrainConfig(steps=steps, minutes=minutes, seed=seed, checkpoint_every=max(steps, 1))
    if topology:
        trainer = TopologyTrainer(sequences, model_config, topology_feature_config(feature_config), train_config,
                                  recipe)
    else:
        trainer = Trainer(sequences, model_config, feature_config, train_config, recipe)
    trainer.run(progress=progress)
    return trainer.checkpoint()
