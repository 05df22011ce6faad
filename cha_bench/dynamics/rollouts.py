"""The methods of `cha bench dynamics` as rollouts of a held-out sequence: the reference solver,
the network (with or without global optimisation, on its own graphs or the HOOD-like topology
graphs), skinning alone and newton Style3D."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from cha_bench.dynamics.baselines import start_on_topology
from cha_bench.dynamics.cases import GarmentCase, OutfitCase
from cha_core.dynamics.features import BodyFrame, BodySurface
from cha_core.dynamics.global_opt import GlobalOptConfig, GlobalOptimizer
from cha_core.dynamics.inference import ClothDynamics, Projection
from cha_core.physics import ClothSolver, ClothState, ClothTopology, SolverConfig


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
