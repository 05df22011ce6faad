"""`cha bench dynamics`: the cloth dynamics network against its baselines, measured in one run.

Held-out data: subjects (body shapes) and motion clips that the checkpoint's training recipe did
not use (its `held_out` entry: clips and the first held-out subject seed; for older
checkpoints, the complement of the recipe's clips and seeds). The T-shirt and pants are worn
together by one subject (the T-shirt over the pants); the dress and the tank top each by
another; every garment is resampled to `vertex_budget` vertices so the reference solver stays
affordable, starts at its skinned first frame pushed clear of the body (4 mm), at rest.

Tables (ε_g: Chamfer distance to the reference solver's rollout, mean over frames, mm; ε_e:
mean frame energy, J (cha_core.metrics.frame_energy); ε_c: GAPS collision rate, % of garment
vertices inside the body, mean over frames; ms/frame: wall time of the method on this machine):
- Table I: skinning only, SNUG-like pose MLP, HOOD-like topology graph, ours trained with the
  same short budget, ours (the checkpoint) without / with global optimisation, newton Style3D
  1×5 and the reference solver (cha_core.physics.ClothSolver) itself.
- Table VI: global optimisation without E_spat / E_temp / E_sep / all, on the T-shirt + pants
  (layer crossings: % of T-shirt vertices over the pants that are inside the pants).
- Generalisation: the checkpoint on unseen garment sizes and body shapes (T-shirt).
- Speed: T-shirt + pants together at 2k–16k garment vertices: ours vs newton Style3D 1×5.
- Accuracy vs time: inference knobs of the checkpoint (K, coarse ratio, graph rebuild interval,
  global-optimisation iterations, tether slack) and small variants trained with the short budget
  (message-passing steps, latent size); table and Pareto PNG.
Reference rollouts and the short trainings are cached under OUT/cache, keyed by their inputs.

    cha bench dynamics [--quick] [--checkpoint PATH] [--out out/bench] [--no-newton] [--no-cache]
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cha_bench.dynamics.baselines import (PoseMLPBaseline, PoseMLPConfig, SkinnedMotion, skinned_motion,
                                          start_on_topology, train_graph_model)
from cha_core.dynamics.features import BodyFrame, BodySurface, FeatureConfig
from cha_core.dynamics.global_opt import GlobalOptConfig, GlobalOptimizer
from cha_core.dynamics.inference import DEFAULT_CHECKPOINT, ClothDynamics, Projection
from cha_core.dynamics.model import LevelConfig, ModelConfig
from cha_core.dynamics.train import TrainConfig
from cha_core.garments import GarmentSize
from cha_core.metrics import signed_distances
from cha_core.physics import ClothSolver, ClothState, ClothTopology, SolverConfig
from cha_bench.physics.sweep import ClothScene, SweepRow, describe, resample_garment, score

PREFERRED_CLIPS = ("deepmimic_dance_b", "cmu_131_01", "deepmimic_spin", "deepmimic_punch", "deepmimic_spinkick",
                   "deepmimic_walk")
"""Held-out clips are taken in this order first (moderate motion), then any other held-out clip."""
FIRST_HELD_OUT_SEED = 1000


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of the run (defaults: the full run; QUICK: the smoke test).

    frames: clip frames per held-out sequence; vertex_budget: Table I garment resolution;
    reference: the reference solver's settings; generalisation_*: the size / shape study;
    speed_budgets: total garment vertices (T-shirt + pants) of the speed test, speed_frames timed
    frames each; snug: the SNUG-like budget per garment, trained on snug_frames frames of each
    training clip; graph_steps / graph_minutes: the short training budget of the HOOD-like model,
    of ours-short and of each trained sweep variant, on training_sequences sequences of
    training_frames frames from the checkpoint's recipe; sweep_*: the accuracy-vs-time knobs.
    """

    garments: tuple[str, ...] = ("tshirt", "pants", "dress", "tanktop")
    frames: int = 10
    vertex_budget: int = 1000
    reference: SolverConfig = SolverConfig(tolerance=1.0, max_iterations=20)
    generalisation_budget: int = 600
    generalisation_frames: int = 8
    sizes: tuple[tuple[str, GarmentSize], ...] = (
        ("tight", GarmentSize(ease_m=0.004)), ("loose", GarmentSize(ease_m=0.05)),
        ("long", GarmentSize(length=1.4, sleeve_length=1.4)))
    shapes: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = (
        ("heavy", (("weight", 1.0), ("muscle", 0.2))), ("slim tall", (("weight", 0.0), ("height", 1.0))))
    speed_budgets: tuple[int, ...] = (2000, 4000, 8000, 16000)
    speed_frames: int = 12
    snug: PoseMLPConfig = PoseMLPConfig(steps=400, minutes=0.75)
    snug_frames: int = 40
    graph_steps: int = 600
    graph_minutes: float = 2.0
    training_sequences: int = 6
    training_frames: int = 40
    sweep_k: tuple[int, ...] = (4, 6, 8, 12)
    sweep_coarse_ratio: tuple[float, ...] = (0.05, 0.1, 0.2)
    sweep_rebuild: tuple[int, ...] = (1, 10)
    sweep_global_iterations: tuple[int, ...] = (1, 3, 10)
    sweep_tether_slack: tuple[float, ...] = (0.0, 0.015, 0.03, 0.06)
    sweep_variants: tuple[tuple[str, ModelConfig], ...] = (
        ("mp steps 2/1", ModelConfig(LevelConfig(48, 2), LevelConfig(24, 1))),
        ("latent 16/8", ModelConfig(LevelConfig(16, 4), LevelConfig(8, 1))))
    variant_minutes: float = 1.0
    global_opt: GlobalOptConfig = field(default_factory=GlobalOptConfig)

    def validate(self) -> None:
        if not self.garments or self.frames < 2 or self.generalisation_frames < 2 or self.speed_frames < 2:
            raise ValueError(f"need garments and >= 2 frames everywhere: {self}")
        if min(self.vertex_budget, self.generalisation_budget, *self.speed_budgets) < 50:
            raise ValueError("vertex budgets must be >= 50")
        if self.training_sequences < 1 or self.training_frames < 3 or self.snug_frames < 3:
            raise ValueError("need >= 1 training sequence of >= 3 frames")


QUICK = BenchConfig(
    garments=("tshirt", "pants"), frames=3, vertex_budget=250, generalisation_budget=200, generalisation_frames=3,
    sizes=(("loose", GarmentSize(ease_m=0.05)),), shapes=(("heavy", (("weight", 1.0),)),),
    speed_budgets=(500, 1000), speed_frames=3, snug=PoseMLPConfig(hidden=32, steps=15, minutes=0.2, batch=2),
    snug_frames=8, graph_steps=6, graph_minutes=0.2, training_sequences=1, training_frames=6,
    sweep_k=(4, 8), sweep_coarse_ratio=(0.2,), sweep_rebuild=(1,), sweep_global_iterations=(1,),
    sweep_tether_slack=(0.0,), sweep_variants=(("latent 8/4", ModelConfig(LevelConfig(8, 1), LevelConfig(4, 1))),), variant_minutes=0.1)


# ---------------------------------------------------------------- held-out data

@dataclass(frozen=True)
class HeldOut:
    """Clips and subject seeds unseen in training, and the training clips (for the SNUG-like fit)."""

    clips: tuple[str, ...]
    seeds: tuple[int, ...]
    training_clips: tuple[str, ...]
    source: str


def held_out_split(checkpoint: dict, available: list[str], count: int = 16) -> HeldOut:
    """The held-out clips and `count` subject seeds of a checkpoint (see the module docstring)."""
    recipe = checkpoint.get("recipe") or []
    training_clips = tuple(dict.fromkeys(item["clip"] for item in recipe))
    training_seeds = {int(item["seed"]) for item in recipe}
    stored = checkpoint.get("held_out")
    if stored:
        clips = [clip for clip in stored.get("clips", []) if clip in available]
        first = int(stored.get("subject_seeds_from", FIRST_HELD_OUT_SEED))
        source = "checkpoint held_out"
    else:
        clips = [clip for clip in available if clip not in training_clips]
        first = max([FIRST_HELD_OUT_SEED - 1, *training_seeds]) + 1
        source = "complement of the checkpoint recipe"
    clips = sorted(clips, key=lambda clip: (PREFERRED_CLIPS.index(clip) if clip in PREFERRED_CLIPS
                                            else len(PREFERRED_CLIPS), clip))
    if not clips:
        raise ValueError("the checkpoint leaves no motion clip held out")
    seeds = tuple(seed for seed in range(first, first + count + len(training_seeds)) if seed not in training_seeds
                  )[:count]
    usable_training = tuple(clip for clip in training_clips if clip in available and clip not in clips)
    return HeldOut(tuple(clips), seeds, usable_training or tuple(c for c in available if c not in clips)[:2], source)


@dataclass
class GarmentCase:
    """One garment of a held-out sequence: its ClothScene (start = skinned frame 0 pushed clear of
    the body), skinned positions (T, V, 3), the SkinnedMotion (SNUG-like input), the garment's
    index in the outfit's avatar and `previous` (V, 3): the start minus the skinned motion of the
    first frame, which gives every method the body's initial velocity."""

    garment_type: str
    scene: ClothScene
    skinned: np.ndarray
    motion: SkinnedMotion
    index: int
    previous: np.ndarray


@dataclass
class OutfitCase:
    """A held-out sequence: a subject wearing one or more garments, body (T, N, 3) per frame;
    avatar: with the resampled garments; source: the avatar as given (full-resolution garments)."""

    label: str
    clip: str
    avatar: object
    garments: list[GarmentCase]
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float
    skin_ms: float
    layers: list[tuple[str, str]]
    source: object

    def garment(self, garment_type: str) -> GarmentCase:
        return next(case for case in self.garments if case.garment_type == garment_type)


def resampled_garment(garment, body, vertex_budget: int):
    """GarmentData with its mesh resampled to about vertex_budget vertices and skin weights re-transferred."""
    from cha_core.avatar.model import MeshData
    from cha_core.garments import transfer_skin_weights
    from cha_core.garments.geometry import vertex_normals

    vertices, faces = resample_garment(garment.mesh.vertices.astype(np.float64), garment.mesh.faces, vertex_budget)
    bones, weights = transfer_skin_weights(body, vertices, faces)
    return replace(garment, mesh=MeshData(vertices=vertices.astype(np.float32), faces=faces,
                                          normals=vertex_normals(vertices, faces).astype(np.float32),
                                          skin_bones=bones, skin_weights=weights))


def outfit_case(label: str, avatar, clip_name: str, frames: int, vertex_budget: int) -> OutfitCase:
    """Resample the avatar's garments, retarget the clip and skin everything through `frames` + 1 frames."""
    from copy import copy

    from cha_core.motion.library import load_clip
    from cha_core.data.subjects import tpose_joints
    from cha_core.drive.poser import AvatarPoser
    from cha_core.dynamics.sequences import clear_of_body
    from cha_core.garments import GarmentBody

    body = GarmentBody.from_avatar(avatar)
    resampled = copy(avatar)
    resampled.garments = [resampled_garment(garment, body, vertex_budget) for garment in avatar.garments]
    clip = load_clip(clip_name, target_rest_joints=tpose_joints(resampled))
    count = min(frames + 1, clip.frame_count)
    params = [clip.params(frame) for frame in range(count)]
    poser = AvatarPoser(resampled)
    started = time.perf_counter()
    posed = [poser.pose(frame_params) for frame_params in params]
    skin_ms = 1e3 * (time.perf_counter() - started) / count
    bodies = np.stack([body_vertices for body_vertices, _ in posed]).astype(np.float64)
    faces = np.asarray(resampled.body.faces, np.int64)
    dt = 1.0 / float(clip.fps)
    cases = []
    for index, garment in enumerate(resampled.garments):
        skinned = np.stack([parts[index] for _, parts in posed]).astype(np.float64)
        start = clear_of_body(skinned[0], bodies[0], faces)
        scene = ClothScene(f"{label}/{garment.garment_type}", garment.mesh.vertices.astype(np.float64),
                           np.asarray(garment.mesh.faces, np.int64), start, garment.material(), bodies, faces, dt)
        cases.append(GarmentCase(garment.garment_type, scene, skinned, skinned_motion(resampled, index, params, dt),
                                 index, start - (skinned[1] - skinned[0])))
    types = [garment.garment_type for garment in resampled.garments]
    layers = [(types[outer], types[inner]) for outer in range(len(types)) for inner in range(outer)
              if resampled.garments[outer].layer > resampled.garments[inner].layer]
    return OutfitCase(label, clip_name, resampled, cases, bodies, faces, dt, skin_ms, layers, avatar)


def custom_avatar(anny, label: str, garment_type: str, phenotype: dict | None = None,
                  size: GarmentSize | None = None, material=None):
    """A body (phenotype, default mean) wearing one garment of the given size and material."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.garments import GarmentBody, make_garment

    avatar = make_body_avatar(phenotype, label, anny)
    avatar.garments = [make_garment(garment_type, GarmentBody.from_avatar(avatar), size or GarmentSize(),
                                    material=material or "cotton")]
    return avatar


# ---------------------------------------------------------------- caching

def reference_rollout(case: GarmentCase, config: SolverConfig, progress: bool = False) -> tuple[np.ndarray, float]:
    """The reference solver from the case's start with its initial velocity: (T, V, 3), ms/frame."""
    scene = case.scene
    solver = ClothSolver(ClothTopology.from_mesh(scene.rest_vertices, scene.faces), scene.material, config)
    state = ClothState(torch.as_tensor(scene.initial_positions, dtype=config.dtype),
                       torch.as_tensor(case.previous, dtype=config.dtype))
    out = [scene.initial_positions.copy()]
    started = time.perf_counter()
    for frame in tqdm(range(1, scene.frame_count), desc=f"reference {scene.name}", leave=False, disable=not progress):
        state, _ = solver.step(state, scene.body_vertices[frame], scene.body_faces, scene.dt)
        out.append(state.x_current.double().numpy())
    return np.stack(out), 1e3 * (time.perf_counter() - started) / max(scene.frame_count - 1, 1)


def _digest(*parts) -> str:
    hasher = hashlib.sha256()
    for part in parts:
        hasher.update(np.ascontiguousarray(part).tobytes() if isinstance(part, np.ndarray) else repr(part).encode())
    return hasher.hexdigest()[:20]


class Cache:
    """npz / torch files under a folder keyed by a digest of their inputs (None: no caching)."""

    def __init__(self, folder: Path | None):
        self.folder = folder
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)
        self.computed_s = self.cached_s = 0.0  # reference solver seconds run now / saved by the cache

    def reference(self, case: GarmentCase, config: SolverConfig, progress: bool) -> tuple[np.ndarray, float]:
        """The reference rollout (T, V, 3) of a garment and its ms/frame (measured when it was computed)."""
        scene = case.scene
        key = _digest(scene.rest_vertices, scene.faces, scene.initial_positions, case.previous, scene.body_vertices,
                      asdict(scene.material), repr(config), scene.dt)
        path = None if self.folder is None else self.folder / f"reference_{key}.npz"
        steps = 1e-3 * (scene.frame_count - 1)
        if path is not None and path.exists():
            stored = np.load(path)
            self.cached_s += steps * float(stored["ms"])
            return stored["positions"], float(stored["ms"])
        positions, ms = reference_rollout(case, config, progress)
        self.computed_s += steps * ms
        if path is not None:
            np.savez(path, positions=positions, ms=ms)
        return positions, ms

    def model(self, kind: str, key_parts: tuple, train) -> dict:
        """A trained model's state (dict) from the cache, or train() and store it."""
        path = None if self.folder is None else self.folder / f"{kind}_{_digest(*key_parts)}.pt"
        if path is not None and path.exists():
            return torch.load(path, map_location="cpu", weights_only=False)
        state = train()
        if path is not None:
            torch.save(state, path)
        return state


# ---------------------------------------------------------------- methods

@dataclass
class Rollout:
    """Positions (T, V, 3) per garment type and the method's mean ms per frame (all garments)."""

    positions: dict[str, np.ndarray]
    ms: float
    optimiser_ms: float = 0.0


def shared_body_frames(outfit: OutfitCase) -> BodySurface:
    return BodySurface(outfit.body_faces, outfit.body_vertices.shape[1])


def rollout_network(dynamics: ClothDynamics, outfit: OutfitCase, garment_types: list[str],
                    optimizer: GlobalOptimizer | None = None, topology: bool = False, frames: int | None = None
                    ) -> Rollout:
    """Step the garments together frame by frame (one BodyFrame per frame shared by all garments);
    with an optimizer, its refined positions replace the network's x_{t+1} in the state. ms/frame
    leaves out the first step, which builds the graph caches (set-up, like newton's precompute)."""
    cases = [outfit.garment(name) for name in garment_types]
    total = outfit.body_vertices.shape[0] if frames is None else min(frames, outfit.body_vertices.shape[0])
    states = []
    for case in cases:
        arguments = (case.scene.rest_vertices, case.scene.material, case.scene.initial_positions,
                     outfit.body_vertices[0], outfit.body_faces, outfit.dt, case.previous)
        states.append(start_on_topology(dynamics, case.scene.faces, *arguments) if topology
                      else dynamics.start(*arguments))
    out = {case.garment_type: [case.scene.initial_positions.astype(np.float32)] for case in cases}
    surface = shared_body_frames(outfit)
    elapsed = optimiser_elapsed = 0.0
    for frame in range(1, total):
        started = time.perf_counter()
        body = BodyFrame(outfit.body_vertices[frame], surface)
        anchors = [case.skinned[frame] for case in cases]
        predicted = dict(zip((case.garment_type for case in cases), dynamics.step_garments(states, body, anchors)))
        if optimizer is not None:
            optimiser_started = time.perf_counter()
            history = {name: out[name][::-1][:3] for name in predicted}
            reference = {case.garment_type: case.skinned[frame] for case in cases}
            result = optimizer.refine(predicted, history=history, body=body, reference=reference)
            for case, state in zip(cases, states):
                state.x_current = np.ascontiguousarray(result.positions[case.garment_type], np.float32)
                predicted[case.garment_type] = state.x_current
            if frame > 1:
                optimiser_elapsed += time.perf_counter() - optimiser_started
        if frame > 1:
            elapsed += time.perf_counter() - started
        for name, positions in predicted.items():
            out[name].append(np.asarray(positions, np.float32))
    steps = max(total - 2, 1)
    return Rollout({name: np.stack(values).astype(np.float64) for name, values in out.items()},
                   1e3 * elapsed / steps, 1e3 * optimiser_elapsed / steps)


def make_optimizer(config: GlobalOptConfig, outfit: OutfitCase, garment_types: list[str]) -> GlobalOptimizer:
    meshes = {name: (outfit.garment(name).scene.rest_vertices, outfit.garment(name).scene.faces)
              for name in garment_types}
    layers = [pair for pair in outfit.layers if pair[0] in meshes and pair[1] in meshes]
    return GlobalOptimizer(config, meshes, layers)


def skinning_rollout(outfit: OutfitCase, garment_type: str) -> Rollout:
    case = outfit.garment(garment_type)
    positions = case.skinned.copy()
    positions[0] = case.scene.initial_positions
    return Rollout({garment_type: positions}, outfit.skin_ms)


def newton_rollout(outfit: OutfitCase, garment_types: list[str], frames: int | None = None) -> Rollout:
    """newton Style3D 1 substep × 5 iterations, each garment its own model (built outside the
    timing), started with the case's initial velocity; ms summed over the garments."""
    import warp as wp

    from cha_bench.physics.newton_reference import NewtonConfig, NewtonReference

    positions, ms = {}, 0.0
    for name in garment_types:
        case = outfit.garment(name)
        scene = case.scene
        bodies = scene.body_vertices if frames is None else scene.body_vertices[:frames]
        simulator = NewtonReference(scene.rest_vertices, scene.faces, scene.material, bodies, scene.body_faces,
                                    NewtonConfig(solver="style3d", substeps=1, iterations=5),
                                    initial_positions=scene.initial_positions)
        velocity = (scene.initial_positions - case.previous) / scene.dt
        simulator.state_0.particle_qd.assign(wp.array(velocity.astype(np.float32), dtype=wp.vec3, device="cpu"))
        started = time.perf_counter()
        positions[name] = simulator.run(scene.dt)
        ms += 1e3 * (time.perf_counter() - started) / max(len(bodies) - 1, 1)
    return Rollout(positions, ms)


def load_dynamics(checkpoint: dict, garment_threads: int = 1, projection: Projection | None = None,
                  **feature_overrides) -> ClothDynamics:
    """ClothDynamics of a checkpoint dict with some FeatureConfig fields replaced."""
    if feature_overrides:
        checkpoint = {**checkpoint, "feature_config": {**checkpoint["feature_config"], **feature_overrides}}
    return ClothDynamics(checkpoint, garment_threads=garment_threads, projection=projection)


# ---------------------------------------------------------------- scoring and tables

@dataclass
class Row:
    """One method on one garment (lengths mm, energy J, collision % GAPS, time ms/frame)."""

    method: str
    garment: str
    vertices: int
    eps_g: float
    eps_e: float
    eps_c: float
    penetration: float
    ms: float
    extra: dict = field(default_factory=dict)


def score_rollout(case: GarmentCase, positions: np.ndarray, reference: np.ndarray, method: str, ms: float) -> Row:
    frames = min(len(positions), len(reference))
    scene = replace(case.scene, body_vertices=case.scene.body_vertices[:frames])
    scored: SweepRow = score(scene, positions[:frames], reference[:frames], method, "", ms)
    return Row(method, case.garment_type, scene.vertex_count, scored.chamfer_mm, scored.energy_j,
               scored.collision_rate, scored.penetration_mm, ms)


def format_rows(rows: list[Row], title: str, extra_columns: tuple[str, ...] = ()) -> str:
    header = (f"{'method':<34} {'garment':<14} {'verts':>6} {'eps_g mm':>9} {'eps_e J':>9} {'eps_c %':>8} "
              f"{'pen mm':>7} {'ms/frame':>9}" + "".join(f" {name:>12}" for name in extra_columns))
    lines = [title, header, "-" * len(header)]
    for row in rows:
        lines.append(f"{row.method:<34} {row.garment:<14} {row.vertices:>6} {row.eps_g:>9.2f} {row.eps_e:>9.4f} "
                     f"{row.eps_c:>8.2f} {row.penetration:>7.2f} {row.ms:>9.1f}"
                     + "".join(f" {row.extra.get(name, float('nan')):>12.2f}" for name in extra_columns))
    return "\n".join(lines)


def mean_rows(rows: list[Row]) -> list[Row]:
    """One row per method: the mean over its garments (vertices summed, ms per garment averaged)."""
    means = []
    for method in dict.fromkeys(row.method for row in rows):
        group = [row for row in rows if row.method == method]
        means.append(Row(method, "mean", int(np.mean([row.vertices for row in group])),
                         *(float(np.mean([getattr(row, key) for row in group]))
                           for key in ("eps_g", "eps_e", "eps_c", "penetration", "ms"))))
    return means


def layer_crossing(outer: np.ndarray, inner: np.ndarray, inner_faces: np.ndarray, rows: np.ndarray) -> float:
    """% of outer-garment vertices `rows` (those over the inner garment) inside the inner garment,
    mean over frames 1..T−1 (outer, inner (T, V, 3))."""
    if len(rows) == 0:
        return float("nan")
    return float(np.mean([100.0 * np.mean(signed_distances(outer[t][rows], inner[t], inner_faces) < 0.0)
                          for t in range(1, len(outer))]))


def plot_pareto(points: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(12, 5))
    families = list(dict.fromkeys(point["knob"] for point in points))
    for axis, metric, label in ((axes[0], "eps_g", "ε_g vs reference (mm)"), (axes[1], "eps_c", "ε_c GAPS (%)")):
        for index, family in enumerate(families):
            group = [point for point in points if point["knob"] == family]
            axis.scatter([p["ms"] for p in group], [p[metric] for p in group], color=f"C{index % 10}", label=family)
            for point in group:
                axis.annotate(point["value"], (point["ms"], point[metric]), fontsize=7, xytext=(3, 3),
                              textcoords="offset points")
        ordered = sorted(points, key=lambda point: point["ms"])
        front, best = [], float("inf")
        for point in ordered:
            if point[metric] < best:
                front.append(point)
                best = point[metric]
        axis.plot([p["ms"] for p in front], [p[metric] for p in front], "k--", linewidth=0.8, label="Pareto front")
        axis.set_xlabel("ms / frame (this machine)")
        axis.set_ylabel(label)
        axis.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def plot_table(rows: list[Row], speed: list[dict], path: Path) -> Path:
    """ε_g vs ms per method (Table I means) and ms/frame vs vertices (speed test)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(12, 5))
    for index, row in enumerate(mean_rows(rows)):
        axes[0].scatter(max(row.ms, 1e-2), max(row.eps_g, 1e-3), color=f"C{index % 10}", label=row.method)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("ms / frame per garment")
    axes[0].set_ylabel("ε_g (mm), mean over garments")
    axes[0].set_title("Table I: accuracy vs cost", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[0].grid(True, alpha=0.3)
    vertices = [entry["vertices"] for entry in speed]
    for key, label in (("ours", "ours"), ("ours_global", "ours + global opt"), ("newton", "newton Style3D 1×5")):
        values = [entry.get(key, float("nan")) for entry in speed]
        if any(np.isfinite(values)):
            axes[1].plot(vertices, values, "o-", label=label)
    axes[1].axhline(1000.0 / 30.0, color="k", linestyle=":", label="30 fps")
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("garment vertices (T-shirt + pants)")
    axes[1].set_ylabel("ms / frame")
    axes[1].set_title("speed", fontsize=9)
    axes[1].legend(fontsize=7)
    axes[1].grid(True, which="both", alpha=0.3)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


# ---------------------------------------------------------------- the run

class DynamicsBench:
    """Builds the held-out cases, trains the baselines and fills the tables (see module docstring)."""

    def __init__(self, checkpoint: dict, config: BenchConfig, cache: Cache, newton: bool, progress: bool = True,
                 log=print, garment_threads: int = 1):
        from cha_core.body.anny_backend import AnnyBody
        from cha_core.motion.library import list_clips

        config.validate()
        self.checkpoint, self.config, self.cache, self.newton, self.progress, self.log = (
            checkpoint, config, cache, newton, progress, log)
        self.held_out = held_out_split(checkpoint, list_clips())
        self.anny = AnnyBody()
        self.ours = load_dynamics(checkpoint, garment_threads)
        self.outfits = self._table_outfits()
        self._references: dict[str, np.ndarray] = {}
        self._reference_ms: dict[str, float] = {}

    def _table_outfits(self) -> list[OutfitCase]:
        from cha_core.data import make_subject

        config, held = self.config, self.held_out
        groups: list[tuple[str, ...]] = []
        if "pants" in config.garments and "tshirt" in config.garments:
            groups.append(("pants", "tshirt"))
        groups += [(name,) for name in config.garments if not (groups and name in groups[0])]
        outfits = []
        for index, group in enumerate(tqdm(groups, desc="held-out subjects", disable=not self.progress)):
            seed, clip = held.seeds[index], held.clips[index % len(held.clips)]
            subject = make_subject(seed, f"bench-{seed}", outfit=group, anny=self.anny)
            outfits.append(outfit_case(f"subject {seed}", subject.avatar, clip, config.frames, config.vertex_budget))
        return outfits

    def reference(self, outfit: OutfitCase, garment_type: str) -> np.ndarray:
        case = outfit.garment(garment_type)
        key = case.scene.name
        if key not in self._references:
            self._references[key], self._reference_ms[key] = self.cache.reference(case, self.config.reference,
                                                                                  self.progress)
        return self._references[key]

    # --- trained baselines (short budget, cached)

    def training_sequences(self):
        from cha_core.dynamics.sequences import build_sequences, recipe_from_dicts

        if not hasattr(self, "_sequences"):
            recipe = recipe_from_dicts(self.checkpoint.get("recipe") or [])[: self.config.training_sequences]
            if not recipe:
                raise ValueError("the checkpoint has no training recipe to train the baselines on")
            recipe = [replace(item, frames=min(item.frames, self.config.training_frames)) for item in recipe]
            self._recipe = recipe
            self._sequences = build_sequences(recipe, progress=self.progress)
        return self._sequences

    def short_trained(self, label: str, model_config: ModelConfig, topology: bool, minutes: float) -> dict:
        feature_config = FeatureConfig(**self.checkpoint["feature_config"])
        config = self.config

        def train() -> dict:
            self.log(f"training {label}: <= {config.graph_steps} steps / {minutes:g} min")
            return train_graph_model(self.training_sequences(), model_config, feature_config, config.graph_steps,
                                     minutes, topology, progress=self.progress)

        key = (label, asdict(model_config), asdict(feature_config), asdict(TrainConfig()), topology, config.graph_steps,
               minutes, config.training_frames, (self.checkpoint.get("recipe") or [])[: config.training_sequences])
        return self.cache.model("graph", key, train)

    def snug(self, outfit: OutfitCase, garment_type: str) -> PoseMLPBaseline:
        from cha_core.motion.library import load_clip
        from cha_core.data.subjects import tpose_joints

        case, config = outfit.garment(garment_type), self.config
        scene = case.scene
        baseline = PoseMLPBaseline(scene.rest_vertices, scene.faces, scene.material, config.snug)
        key = (scene.rest_vertices, scene.faces, asdict(scene.material), asdict(config.snug), config.snug_frames,
               self.held_out.training_clips)

        def train() -> dict:
            motions = []
            for clip_name in self.held_out.training_clips:
                clip = load_clip(clip_name, target_rest_joints=tpose_joints(outfit.avatar))
                params = [clip.params(frame) for frame in range(min(clip.frame_count, config.snug_frames))]
                motions.append(skinned_motion(outfit.avatar, case.index, params, 1.0 / float(clip.fps)))
            history = baseline.train(motions, progress=self.progress)
            return {"model": baseline.model.state_dict(), "history": history, "seconds": baseline.seconds}

        state = self.cache.model("snug", key, train)
        baseline.model.load_state_dict(state["model"])
        baseline.history, baseline.seconds = state["history"], state["seconds"]
        return baseline

    # --- tables

    def table_one(self) -> tuple[list[Row], dict]:
        config = self.config
        hood_config = self.ours.model.config
        hood = ClothDynamics(self.short_trained("HOOD-like", hood_config, True, config.graph_minutes))
        ours_short = ClothDynamics(self.short_trained("ours-short", hood_config, False, config.graph_minutes))
        rows: list[Row] = []
        snug_notes = {}
        cases = [(outfit, case.garment_type) for outfit in self.outfits for case in outfit.garments]
        for outfit, garment_type in tqdm(cases, desc="Table I", disable=not self.progress):
            case = outfit.garment(garment_type)
            reference = self.reference(outfit, garment_type)
            snug = self.snug(outfit, garment_type)
            snug_notes[garment_type] = (len(snug.history), snug.seconds,
                                        float(np.mean(snug.history[:5])) if snug.history else float("nan"),
                                        float(np.mean(snug.history[-5:])) if snug.history else float("nan"))
            snug_positions, snug_ms = snug.rollout(case.motion, case.scene.initial_positions)
            methods = [
                ("skinning only", skinning_rollout(outfit, garment_type)),
                ("SNUG-like pose MLP", Rollout({garment_type: snug_positions}, snug_ms)),
                ("HOOD-like topology graph (short)", rollout_network(hood, outfit, [garment_type], topology=True)),
                ("ours, same short budget", rollout_network(ours_short, outfit, [garment_type])),
                ("ours (checkpoint)", rollout_network(self.ours, outfit, [garment_type])),
                ("ours + global opt", rollout_network(self.ours, outfit, [garment_type],
                                                      make_optimizer(config.global_opt, outfit, [garment_type]))),
            ]
            if self.newton:
                methods.append(("newton Style3D 1x5", newton_rollout(outfit, [garment_type])))
            methods.append(("reference solver", Rollout({garment_type: reference},
                                                        self._reference_ms[case.scene.name])))
            for method, rollout in methods:
                rows.append(score_rollout(case, rollout.positions[garment_type], reference, method, rollout.ms))
        return rows, snug_notes

    def pair_outfit(self) -> OutfitCase | None:
        return next((outfit for outfit in self.outfits if len(outfit.garments) > 1), None)

    def table_six(self) -> list[Row]:
        outfit = self.pair_outfit()
        if outfit is None:
            return []
        names = [case.garment_type for case in outfit.garments]
        references = {name: self.reference(outfit, name) for name in names}
        full = self.config.global_opt
        variants = [("full", full), ("w/o E_spat", full.without("spatial")), ("w/o E_temp", full.without("temporal")),
                    ("w/o E_sep", full.without("separation")), ("w/o all (network only)", full.without("all"))]
        rows = []
        for label, config in tqdm(variants, desc="Table VI", disable=not self.progress):
            optimizer = make_optimizer(config, outfit, names)
            rollout = rollout_network(self.ours, outfit, names, optimizer)
            scored = [score_rollout(outfit.garment(name), rollout.positions[name], references[name], label,
                                    rollout.ms) for name in names]
            crossing = {}
            for outer, inner in optimizer.layers:
                rows_over = optimizer.separation_vertices(outer, inner)
                crossing = {"cross %": layer_crossing(rollout.positions[outer], rollout.positions[inner],
                                                      outfit.garment(inner).scene.faces, rows_over),
                            "opt ms": rollout.optimiser_ms}
            mean = mean_rows(scored)[0]
            mean.garment, mean.extra, mean.ms = "+".join(names), crossing, rollout.ms
            mean.vertices = sum(row.vertices for row in scored)
            rows.append(mean)
        return rows

    def generalisation(self) -> list[Row]:
        config = self.config
        base = self.outfits[0]
        garment_type = "tshirt" if any(c.garment_type == "tshirt" for c in base.garments) else base.garments[0].garment_type
        material = base.garment(garment_type).scene.material
        clip = base.clip
        variants = [(f"size {name}", custom_avatar(self.anny, name, garment_type, size=size, material=material))
                    for name, size in config.sizes]
        variants += [(f"body {name}", custom_avatar(self.anny, name, garment_type, phenotype=dict(values),
                                                     material=material)) for name, values in config.shapes]
        rows = []
        for label, avatar in tqdm(variants, desc="generalisation", disable=not self.progress):
            outfit = outfit_case(label, avatar, clip, config.generalisation_frames, config.generalisation_budget)
            case = outfit.garment(garment_type)
            reference = self.reference(outfit, garment_type)
            for method, rollout in (("skinning only", skinning_rollout(outfit, garment_type)),
                                    ("ours (checkpoint)", rollout_network(self.ours, outfit, [garment_type])),
                                    ("reference solver", Rollout({garment_type: reference},
                                                                 self._reference_ms[case.scene.name]))):
                row = score_rollout(case, rollout.positions[garment_type], reference, method, rollout.ms)
                row.garment = label
                rows.append(row)
        return rows

    def speed(self) -> list[dict]:
        """ms/frame of T-shirt + pants at each total budget (ε_g where the budget matches Table I's)."""
        outfit = self.pair_outfit()
        if outfit is None:
            return []
        config = self.config
        names = [case.garment_type for case in outfit.garments]
        entries = []
        for budget in tqdm(config.speed_budgets, desc="speed", disable=not self.progress):
            same = budget == config.vertex_budget * len(names)
            case = outfit if same else outfit_case(outfit.label, outfit.source, outfit.clip, config.speed_frames,
                                                   budget // len(names))
            frames = None if same else config.speed_frames + 1
            entry = {"vertices": sum(c.scene.vertex_count for c in case.garments)}
            ours = rollout_network(self.ours, case, names, frames=frames)
            refined = rollout_network(self.ours, case, names, make_optimizer(config.global_opt, case, names),
                                      frames=frames)
            entry.update(ours=ours.ms, ours_global=refined.ms)
            rollouts = {"ours": ours, "ours_global": refined}
            if self.newton:
                rollouts["newton"] = newton_rollout(case, names, frames)
                entry["newton"] = rollouts["newton"].ms
            if same:
                for key, rollout in rollouts.items():
                    entry[f"eps_g {key}"] = float(np.mean([
                        score_rollout(case.garment(name), rollout.positions[name], self.reference(case, name), key,
                                      rollout.ms).eps_g for name in names]))
            entries.append(entry)
        return entries

    def sweep(self) -> list[dict]:
        """Accuracy vs time on the first Table I garment: checkpoint knobs and short-trained variants."""
        config = self.config
        outfit = self.outfits[0]
        garment_type = outfit.garments[-1].garment_type
        case = outfit.garment(garment_type)
        reference = self.reference(outfit, garment_type)
        features = self.checkpoint["feature_config"]
        runs = [("K", str(k), lambda k=k: rollout_network(load_dynamics(self.checkpoint, k=k), outfit, [garment_type]))
                for k in config.sweep_k]
        runs += [("coarse ratio", f"{ratio:g}", lambda ratio=ratio: rollout_network(
            load_dynamics(self.checkpoint, coarse_ratio=ratio), outfit, [garment_type]))
            for ratio in config.sweep_coarse_ratio]
        runs += [("rebuild every", str(every), lambda every=every: rollout_network(
            load_dynamics(self.checkpoint, rebuild_every=every), outfit, [garment_type]))
            for every in config.sweep_rebuild]
        runs += [("global-opt iterations", str(count), lambda count=count: rollout_network(
            self.ours, outfit, [garment_type],
            make_optimizer(replace(config.global_opt, iterations=count), outfit, [garment_type])))
            for count in config.sweep_global_iterations]
        runs += [("tether slack", f"{100 * slack:g} cm", lambda slack=slack: rollout_network(
            load_dynamics(self.checkpoint, projection=Projection(tether_slack=slack)), outfit, [garment_type]))
            for slack in config.sweep_tether_slack]
        shipped = self.ours.model.config
        runs += [("trained (short)", f"default {shipped.coarse.latent}/{shipped.fine.latent}",
                  lambda: rollout_network(ClothDynamics(self.short_trained(
                      "ours-short", shipped, False, config.graph_minutes)), outfit, [garment_type]))]
        runs += [("trained (short)", label, lambda model=model, label=label: rollout_network(ClothDynamics(
            self.short_trained(label, model, False, config.variant_minutes)), outfit, [garment_type]))
            for label, model in config.sweep_variants]
        points = []
        for knob, value, run in tqdm(runs, desc="sweep", disable=not self.progress):
            rollout = run()
            row = score_rollout(case, rollout.positions[garment_type], reference, knob, rollout.ms)
            points.append({"knob": knob, "value": value, "eps_g": row.eps_g, "eps_c": row.eps_c, "ms": row.ms,
                           "eps_e": row.eps_e})
        self.log(f"sweep garment: {case.scene.name} ({case.scene.vertex_count} vertices); checkpoint features "
                 f"k={features['k']} coarse_ratio={features['coarse_ratio']} rebuild_every={features['rebuild_every']}")
        return points


def format_speed(entries: list[dict]) -> str:
    header = (f"{'verts':>6} {'ours ms':>8} {'fps':>6} {'ours+global ms':>15} {'newton 1x5 ms':>14} "
              f"{'newton/ours':>12} {'eps_g ours':>11} {'eps_g +glob':>12} {'eps_g newton':>13}")
    lines = [header, "-" * len(header)]
    for entry in entries:
        newton = entry.get("newton", float("nan"))
        lines.append(f"{entry['vertices']:>6} {entry['ours']:>8.1f} {1000.0 / entry['ours']:>6.1f} "
                     f"{entry['ours_global']:>15.1f} {newton:>14.1f} {newton / entry['ours']:>12.2f} "
                     f"{entry.get('eps_g ours', float('nan')):>11.2f} "
                     f"{entry.get('eps_g ours_global', float('nan')):>12.2f} "
                     f"{entry.get('eps_g newton', float('nan')):>13.2f}")
    return "\n".join(lines)


def format_sweep(points: list[dict]) -> str:
    header = f"{'knob':<24} {'value':<18} {'eps_g mm':>9} {'eps_c %':>8} {'eps_e J':>9} {'ms/frame':>9}"
    lines = [header, "-" * len(header)]
    for point in points:
        lines.append(f"{point['knob']:<24} {point['value']:<18} {point['eps_g']:>9.2f} {point['eps_c']:>8.2f} "
                     f"{point['eps_e']:>9.4f} {point['ms']:>9.1f}")
    return "\n".join(lines)


def report(bench: DynamicsBench, out: Path, checkpoint_name: str = "") -> dict:
    """Run every table of a bench, print them, write the PNGs; returns the results (rows and points)."""
    started = time.perf_counter()
    checkpoint, config, held = bench.checkpoint, bench.config, bench.held_out
    print(f"checkpoint {checkpoint_name}: {checkpoint.get('parameters', '?')} parameters, stage "
          f"{checkpoint.get('stage', '?')}, step {checkpoint.get('step', '?')}; held out ({held.source}): clips "
          f"{', '.join(held.clips)}, subject seeds from {held.seeds[0]}")
    print(f"reference: ours {describe(config.reference)}; eps_c = GAPS (% of garment vertices inside the body); "
          f"garments at ~{config.vertex_budget} vertices, {config.frames} clip frames at 30 fps; "
          f"torch threads {torch.get_num_threads()}, garments stepped {bench.ours.garment_threads} at once")
    for outfit in bench.outfits:
        print(f"  {outfit.label} on {outfit.clip}: " + ", ".join(
            f"{case.garment_type} {case.scene.vertex_count} v ({case.scene.material.name})" for case in outfit.garments))
    rows, snug_notes = bench.table_one()
    print()
    print(format_rows(rows + mean_rows(rows), "Table I analogue (held-out sequences)"))
    print(f"budgets: SNUG-like per garment <= {config.snug.steps} steps / {config.snug.minutes:g} min on "
          f"{config.snug_frames} frames of each training clip ({', '.join(held.training_clips)}); HOOD-like and "
          f"ours-short: <= {config.graph_steps} steps / {config.graph_minutes:g} min on {config.training_sequences} "
          f"recipe sequences x {config.training_frames} frames; the checkpoint: {checkpoint.get('step', '?')} steps, "
          f"{float(checkpoint.get('seconds', float('nan'))) / 60:.0f} min")
    for garment, (steps, seconds, first, last) in snug_notes.items():
        print(f"  SNUG-like {garment}: {steps} steps in {seconds:.0f} s, loss {first:.3f} -> {last:.3f} J/kg")
    six = bench.table_six()
    if six:
        print()
        print(format_rows(six, "Table VI analogue: global optimisation ablation (T-shirt + pants together; "
                               "cross % = T-shirt vertices over the pants that are inside them)",
                          ("cross %", "opt ms")))
    general = bench.generalisation()
    print()
    print(format_rows(general, f"Generalisation: the checkpoint on unseen garment sizes and body shapes "
                               f"(~{config.generalisation_budget} vertices, {config.generalisation_frames} frames)"))
    speed = bench.speed()
    if speed:
        print()
        print("Speed: T-shirt + pants together (eps_g in mm where the reference exists; 30 fps = 33.3 ms)")
        print(format_speed(speed))
        scored = [entry for entry in speed if "eps_g newton" in entry]
        for entry in scored:
            verdict = "no worse than" if entry["eps_g ours"] <= entry["eps_g newton"] else "worse than"
            print(f"  at {entry['vertices']} vertices ours' eps_g {entry['eps_g ours']:.2f} mm is {verdict} newton's "
                  f"{entry['eps_g newton']:.2f} mm; ours is {entry['newton'] / entry['ours']:.2f}x newton's speed")
        closest = min(speed, key=lambda entry: abs(entry["vertices"] - 8000))
        print(f"  goal >= 30 fps at ~8k vertices: {1000.0 / closest['ours']:.1f} fps at {closest['vertices']} vertices "
              f"({'met' if closest['ours'] <= 1000.0 / 30.0 else 'not met'})")
    points = bench.sweep()
    print()
    print("Accuracy vs time (knobs of the checkpoint; 'trained (short)' = short-budget retrainings)")
    print(format_sweep(points))
    pareto = plot_pareto(points, out / "dynamics_pareto.png", "dynamics: accuracy vs time")
    table = plot_table(rows, speed, out / "dynamics.png")
    print(f"\nwrote {table} and {pareto}; tables took {(time.perf_counter() - started) / 60:.1f} min, of which the "
          f"reference solver {bench.cache.computed_s / 60:.1f} min (another {bench.cache.cached_s / 60:.1f} min of "
          f"reference rollouts came from the cache)")
    return {"table1": rows, "table6": six, "generalisation": general, "speed": speed, "sweep": points}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench dynamics", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test sizes (about a minute)")
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="dynamics checkpoint")
    parser.add_argument("--out", default="out/bench", help="PNG and cache folder")
    parser.add_argument("--no-newton", action="store_true", help="leave out the newton Style3D rows")
    parser.add_argument("--no-cache", action="store_true", help="recompute references and baselines")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--garment-threads", type=int, default=2,
                        help="garments the checkpoint steps at once, each on its own thread (2: the 2 cores)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    path = Path(args.checkpoint)
    if not path.exists():
        print(f"no checkpoint at {path}: train one with `cha train dynamics`", file=sys.stderr)
        return 2
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    newton = not args.no_newton
    if newton:
        import importlib.util

        newton = importlib.util.find_spec("newton") is not None
        if not newton:
            print("newton is not installed: no newton rows", file=sys.stderr)
    out = Path(args.out)
    cache = Cache(None if args.no_cache else out / "cache")
    started = time.perf_counter()
    bench = DynamicsBench(checkpoint, QUICK if args.quick else BenchConfig(), cache, newton, not args.no_progress,
                          garment_threads=args.garment_threads)
    report(bench, out, str(path))
    print(f"cha bench dynamics{' --quick' if args.quick else ''}: {(time.perf_counter() - started) / 60:.1f} min in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
