"""Scenes and the solver sweep: our ClothSolver at several settings and newton against one reference.

A ClothScene is one garment (rest mesh, initial positions, material) and a body sequence.
`garment_scene` builds one from cha_core.garments on the anny body driven by a motion clip
(AvatarPoser, linear blend skinning); `drape_scene` is the small analytic case (a square cloth
dropped on a sphere). `run_sweep` simulates every setting and scores it against a reference
trajectory (our solver at a tight tolerance):
    ε_g   mean over frames of the Chamfer distance to the reference (mm),
    mean/max vertex distance to the reference (same vertices, mm), averaged / maxed over frames,
    ε_c   GAPS collision rate (% of vertices inside the body), mean over frames,
    penetration: deepest vertex inside the body over all frames (mm),
    ε_e   mean frame energy (J, cha_core.metrics.frame_energy),
    ms/frame wall time of the simulation.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from cha_core.avatar.materials import MATERIAL_PRESETS, Material
from cha_core.metrics import chamfer_distance, collision_rate_gaps, frame_energy, max_penetration_depth
from cha_core.physics import ClothParameters, ClothSolver, ClothState, ClothTopology, SolverConfig
from cha_core.physics.scenes import grid_cloth, sphere_body
from cha_bench.physics.newton_reference import NewtonConfig, NewtonReference

DEFAULT_DT = 1.0 / 30.0


@dataclass(frozen=True)
class ClothScene:
    """rest_vertices (V, 3), faces (F, 3), initial_positions (V, 3), body_vertices (T, N, 3),
    body_faces (M, 3), all metres; dt s; material."""

    name: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    initial_positions: np.ndarray
    material: Material
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float = DEFAULT_DT

    @property
    def frame_count(self) -> int:
        return int(self.body_vertices.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.rest_vertices.shape[0])


def drape_scene(cells: int = 12, size: float = 0.4, frames: int = 10, material: str = "cotton") -> ClothScene:
    """A flat square cloth 2 cm above a static sphere of radius 0.15 m, falling onto it."""
    vertices, faces = grid_cloth(cells, size, 0.17)
    body_vertices, body_faces = sphere_body(0.15)
    return ClothScene(f"drape{cells}", vertices, faces, vertices.copy(), MATERIAL_PRESETS[material],
                      np.repeat(body_vertices[None], frames, axis=0), body_faces)


def resample_garment(vertices: np.ndarray, faces: np.ndarray, vertex_budget: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh of a garment surface to about vertex_budget vertices (same surface)."""
    from cha_core.garments import geometry

    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    # an equilateral mesh has about two triangles of area √3/4 L² per vertex
    edge_length = float(np.sqrt(area / (vertex_budget * np.sqrt(3.0) / 2.0)))
    return geometry.isotropic_remesh(vertices, faces, edge_length)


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


def garment_scene(garment_type: str = "tshirt", clip: str = "deepmimic_walk", frames: int = 30,
                  vertex_budget: int | None = None, material: str = "cotton", first_frame: int = 0,
                  lead_in: int = 6) -> ClothScene:
    """A garment on the default anny body, the body posed by a motion clip.

    The garment rest shape is its canonical template (resampled to vertex_budget vertices when
    given) and the simulation starts there, at rest, on the canonical body: skinning the garment
    straight to a clip pose leaves vertices up to ~5 mm inside the body (LBS), which no solver
    starts cleanly from. The body then moves to the clip's first pose over `lead_in` frames
    (vertex-space blend with a smoothstep) and plays `frames` clip frames; the scene has
    1 + lead_in + frames frames in all.
    """
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.motion.library import load_clip
    from cha_core.drive.poser import AvatarPoser
    from cha_core.garments import GarmentBody, make_garment

    avatar = make_body_avatar(None, "crosscheck")
    body = GarmentBody.from_avatar(avatar)
    garment = make_garment(garment_type, body, material=material)
    if vertex_budget is not None:
        garment = resampled_garment(garment, body, vertex_budget)
    avatar.garments = [garment]
    poser = AvatarPoser(avatar)
    motion = load_clip(clip)
    last = min(first_frame + frames, motion.frame_count)
    # the clip's pelvis path relative to its first frame, so the body starts where the canonical one is
    origin = motion.transl[first_frame].astype(np.float32)
    clip_bodies = [poser.pose(replace(motion.params(frame), transl=motion.params(frame).transl - origin))[0]
                   .astype(np.float64) for frame in range(first_frame, last)]
    canonical = avatar.body.vertices.astype(np.float64)
    blends = [(k / (lead_in + 1)) ** 2 * (3.0 - 2.0 * k / (lead_in + 1)) for k in range(1, lead_in + 1)]
    bodies = [canonical] + [(1.0 - s) * canonical + s * clip_bodies[0] for s in blends] + clip_bodies
    rest = garment.mesh.vertices.astype(np.float64)
    return ClothScene(f"{garment_type}{len(rest)}", rest, np.asarray(garment.mesh.faces, np.int64), rest.copy(),
                      garment.material(),
                      np.stack(bodies), np.asarray(avatar.body.faces, np.int64), 1.0 / motion.fps)


def simulate_ours(scene: ClothScene, config: SolverConfig, progress: bool = False
                  ) -> tuple[np.ndarray, float, float]:
    """Our solver over the scene: positions (T, V, 3) (frame 0 = start), mean ms/frame and the
    fraction of steps that reached the tolerance."""
    solver = ClothSolver(ClothTopology.from_mesh(scene.rest_vertices, scene.faces), scene.material, config)
    state = ClothState.at_rest(scene.initial_positions, config.dtype)
    out = [scene.initial_positions.copy()]
    frames = range(1, scene.frame_count)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"ours tol={config.tolerance:g}", leave=False)
    started = time.perf_counter()
    converged = 0
    for frame in frames:
        state, stats = solver.step(state, scene.body_vertices[frame], scene.body_faces, scene.dt)
        converged += stats.converged
        out.append(state.x_current.double().numpy())
    steps = max(scene.frame_count - 1, 1)
    return np.stack(out), 1e3 * (time.perf_counter() - started) / steps, converged / steps


def simulate_newton(scene: ClothScene, config: NewtonConfig, progress: bool = False) -> tuple[np.ndarray, float]:
    """newton over the scene: positions (T, V, 3) and mean ms/frame (model building excluded)."""
    reference = NewtonReference(scene.rest_vertices, scene.faces, scene.material, scene.body_vertices,
                                scene.body_faces, config, initial_positions=scene.initial_positions)
    started = time.perf_counter()
    positions = reference.run(scene.dt, progress=progress)
    return positions, 1e3 * (time.perf_counter() - started) / max(scene.frame_count - 1, 1)


@dataclass
class SweepRow:
    """One setting's scores against the reference (see module docstring); lengths in mm."""

    solver: str
    setting: str
    vertices: int
    chamfer_mm: float
    mean_distance_mm: float
    max_distance_mm: float
    collision_rate: float
    penetration_mm: float
    energy_j: float
    ms_per_frame: float
    converged_fraction: float
    """Share of our solver's steps that met its tolerance (nan for newton: fixed iteration counts)."""
    per_frame_chamfer_mm: list[float] = field(default_factory=list, repr=False)


def score(scene: ClothScene, positions: np.ndarray, reference: np.ndarray, solver: str, setting: str,
          ms_per_frame: float, converged_fraction: float = float("nan")) -> SweepRow:
    """Scores of one trajectory (T, V, 3) against the reference (T, V, 3), frames 1..T−1."""
    if positions.shape != reference.shape:
        raise ValueError(f"trajectories differ in shape: {positions.shape} vs {reference.shape}")
    topology = ClothTopology.from_mesh(scene.rest_vertices, scene.faces)
    params = ClothParameters.from_materials(scene.material)
    frames = range(1, scene.frame_count)
    chamfer = [1e3 * chamfer_distance(positions[t], reference[t]) for t in frames]
    distance = np.linalg.norm(positions[1:] - reference[1:], axis=2)
    collisions = [collision_rate_gaps(positions[t], scene.body_vertices[t], scene.body_faces) for t in frames]
    depth = max(max_penetration_depth(positions[t], scene.body_vertices[t], scene.body_faces) for t in frames)
    x = torch.as_tensor(positions, dtype=torch.float64)
    previous = torch.cat([x[:1], x[:-2]])    # x_{t−1} with zero initial velocity
    energy = frame_energy(x[1:], x[:-1], previous, topology, params, scene.dt)
    return SweepRow(solver, setting, scene.vertex_count, float(np.mean(chamfer)), 1e3 * float(distance.mean()),
                    1e3 * float(distance.max()), float(np.mean(collisions)), 1e3 * depth,
                    float(energy.mean()), ms_per_frame, converged_fraction, chamfer)


REFERENCE_CONFIG = SolverConfig(tolerance=1e-2, max_iterations=200)


def run_sweep(scene: ClothScene, ours: list[SolverConfig], newton: list[NewtonConfig],
              reference: SolverConfig | NewtonConfig = REFERENCE_CONFIG, progress: bool = False) -> list[SweepRow]:
    """Simulate the reference (our solver at a tight tolerance, or a newton setting where ours
    is too slow), every own-solver setting and every newton setting on one scene; returns one
    SweepRow each (the reference first, scored against itself)."""
    if isinstance(reference, NewtonConfig):
        reference_positions, reference_ms = simulate_newton(scene, reference, progress)
        reference_solver, reference_converged = f"newton-{reference.solver}", float("nan")
    else:
        reference_positions, reference_ms, reference_converged = simulate_ours(scene, reference, progress)
        reference_solver = "ours"
    rows = [score(scene, reference_positions, reference_positions, reference_solver,
                  "reference " + describe(reference), reference_ms, reference_converged)]
    for config in ours:
        positions, ms, converged = simulate_ours(scene, config, progress)
        rows.append(score(scene, positions, reference_positions, "ours", describe(config), ms, converged))
    for config in newton:
        positions, ms = simulate_newton(scene, config, progress)
        rows.append(score(scene, positions, reference_positions, f"newton-{config.solver}", describe(config), ms))
    return rows


def describe(config: SolverConfig | NewtonConfig) -> str:
    """Short label of a setting for tables and plots."""
    if isinstance(config, NewtonConfig):
        linear = "" if config.linear_iterations == NewtonConfig.linear_iterations else f" pcg{config.linear_iterations}"
        return f"{config.substeps}x{config.iterations}{linear}"
    precision = "f32" if config.dtype == torch.float32 else "f64"
    hessian = " projected" if config.hessian == "projected" else ""
    linear = " superlu" if config.linear_solver == "superlu" else ""
    return (f"{config.method} tol={config.tolerance:g} it<={config.max_iterations} {precision}{hessian}{linear}"
            f" mu={config.friction_coefficient:g}")
