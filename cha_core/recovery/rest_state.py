"""Static cloth recovery (paper Sec. III-C, Eq. 9–13): from a reconstructed garment to its rest state.

The reconstructed garment carries the dynamic wrinkles of the frames it was seen in. Its rest
template is the static equilibrium of the same cloth on the inner body:

    x* = argmin_x  E_bend(x) + E_gravity(x) + E_collision(x) + w_n E_normal(x) + s_m E_membrane(x)

- E_bend (Eq. 10, cha_core.physics.bending): dihedral angles (atan2) against a flat rest angle 0,
  the material's bending stiffness × `bending_scale` — wrinkles cost bending energy, a smooth
  drape little;
- E_gravity (Eq. 11): vertex masses from the material density and the rest areas;
- E_collision (Eq. 12): the cubic hinge against the inner body (contacts re-found every
  `contact_refresh` iterations), which also pushes out vertices that start inside it;
- E_normal (Eq. 13): ‖n̂₁ − n̂₂‖² over neighbouring faces, weight `smoothness_weight` J — it also
  covers hinges whose bending weight is zero because a rest triangle is degenerate;
- E_friction: static friction, ½ Σ k_v ‖(I − n nᵀ)(x_v − x̂_v)‖² over the vertices within
  `friction_distance` of the body (n the body normal there, x̂ the reconstructed position,
  k_v = m_v × `friction_stiffness`): a garment rests on a person by friction. Without it the
  body is frictionless and gravity slides the cloth down, stretching it (a template T-shirt
  moved 31 mm in 25 iterations); with it the contact regions stay where they were reconstructed
  and the hanging parts relax;
- E_membrane: StVK (Eq. 16) with the reconstructed mesh as the rest metric, × `membrane_scale`.
  Eq. 9 lists no stretching term; without one, gravity and flat bending have no minimum that
  keeps the garment's size (it slides down the body and balloons outwards), so the reconstructed
  edge lengths are kept by the membrane (set membrane_scale 0 for the four terms alone).

All energies are the project's physics modules (float64, torch autograd); the minimiser is
damped projected Newton (the reference solver's PSD element Hessians, cha_core.physics.potential)
with a backtracking line search. Noisy reconstructions are cleaned first (clean_mesh):
merged duplicate vertices, duplicate / zero-area faces removed, non-manifold edges and vertices
repaired, tiny components dropped, needle edges collapsed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import pymeshlab
import torch
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from cha_core.avatar.model import Avatar, GarmentData, MeshData
from cha_core.recovery.edge_collapse import EdgeCollapseConfig, check_mesh, collapse_edges
from cha_core.garments.geometry import SurfaceQuery, collapse_short_edges, edges_with_counts, vertex_normals
from cha_core.avatar.materials import Material, resolve_material
from cha_core.garments.templates import GarmentBody, push_out_of_body, reskin_garment
from cha_core.physics.bending import bending_energy
from cha_core.physics.collision import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS,
                                        body_contacts, collision_energy)
from cha_core.physics.gravity import STANDARD_GRAVITY, gravity_energy
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.potential import StepProblem, bending_gauss_newton, element_hessians
from cha_core.physics.smoothness import normal_smoothness_energy
from cha_core.physics.solver import HessianPattern
from cha_core.physics.strain import strain_energy
from cha_core.physics.topology import ClothTopology
from cha_core.config import setting
from cha_core.progress import Progress, report, within


@dataclass(frozen=True)
class RecoveryConfig:
    """Knobs of the static recovery (SI units).

    material: cloth preset name (cha_core.garments MATERIAL_PRESETS) or a Material, giving
        density, bending stiffness and Lamé parameters.
    bending_scale, membrane_scale: multipliers on the material's bending stiffness and Lamé
        parameters (membrane_scale 0: Eq. 9's terms only, see the module docstring).
    smoothness_weight: J per unit of Σ‖n̂₁ − n̂₂‖² (Eq. 13).
    collision_margin m, collision_stiffness J/m³: the body hinge (Eq. 12).
    friction_stiffness 1/s², friction_distance m: static friction (module docstring; 0: frictionless).
    max_iterations: projected-Newton iterations (body contacts are re-found before each).
    damping_time: s; the Newton matrix gets M/τ² on its diagonal (a proximal step of an implicit
        Euler step of length τ), which keeps it definite where the garment's sliding along the
        body costs no energy; larger τ: closer to plain Newton.
    tolerance: stop when the largest per-vertex force over max(vertex mass, mean mass), the
        residual acceleration, is below this (m/s²) ...
    energy_rtol: ... or when the last Newton step lowered the energy (at fixed contacts) by less
        than this fraction of it (the stiff contact hinge keeps the residual of vertices resting
        on the body high long after the shape has stopped changing); either only once no vertex
        is inside the body.
    clean: run clean_mesh first; merge_distance m, short_edge_fraction (of the median edge
        length) and min_component_faces are its knobs.
    """

    material: str | Material = setting("cotton", "cloth preset (cha_core.garments MATERIAL_PRESETS) or Material")
    bending_scale: float = setting(1.0, "multiplier on the material's bending stiffness")
    membrane_scale: float = setting(1.0, "multiplier on the material's Lamé parameters (keeps the reconstructed "
                                         "size; 0: Eq. 9's terms only)")
    smoothness_weight: float = setting(1e-6, "weight of Eq. 13's normal smoothness, J")
    collision_margin: float = setting(DEFAULT_COLLISION_MARGIN_M, "body hinge margin (Eq. 12), m")
    collision_stiffness: float = setting(DEFAULT_COLLISION_STIFFNESS, "body hinge stiffness (Eq. 12), J/m³")
    friction_stiffness: float = setting(1e5, "static friction stiffness, 1/s² (0: frictionless)")
    friction_distance: float = setting(0.01, "body distance within which static friction acts, m")
    gravity: tuple[float, float, float] = setting(STANDARD_GRAVITY, "gravity in the canonical frame, m/s²")
    max_iterations: int = setting(30, "projected-Newton iterations (20 already remove as much wrinkle excess as "
                                      "60 in `cha bench cloth --part recovery`)")
    damping_time: float = setting(0.5, "proximal step length τ: M/τ² on the Newton matrix's diagonal, s")
    max_step: float = setting(0.005, "largest vertex move of one Newton step, m")
    tolerance: float = setting(0.05, "residual acceleration that counts as static, m/s²")
    energy_rtol: float = setting(1e-5, "... or the last step's relative energy decrease below which it stops")
    clean: bool = setting(True, "run clean_mesh on the reconstructed garment first")
    merge_distance: float = setting(1e-6, "clean_mesh: vertices closer than this merge, m")
    short_edge_fraction: float = setting(0.1, "clean_mesh: edges shorter than this fraction of the median collapse")
    min_component_faces: int = setting(20, "clean_mesh: pieces with fewer faces are dropped")

    def validate(self) -> None:
        resolve_material(self.material)
        for name in ("bending_scale", "membrane_scale", "smoothness_weight", "collision_margin", "energy_rtol",
                     "collision_stiffness", "friction_stiffness", "friction_distance", "merge_distance",
                     "short_edge_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.max_iterations < 0 or self.min_component_faces < 1:
            raise ValueError("max_iterations must be >= 0 and min_component_faces >= 1")
        for name in ("damping_time", "max_step"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"tolerance must be finite and > 0, got {self.tolerance}")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"gravity must be 3 finite numbers, got {self.gravity}")


@dataclass(frozen=True)
class RecoveryResult:
    """Recovered rest state. vertices (N, 3) float64 m, faces (M, 3) int64 (the cleaned mesh);
    source_vertex (N,): the nearest input vertex of each output vertex (to carry skin weights);
    wrinkle energy = flat-rest bending energy (J, the material's stiffness) before and after;
    min_signed_distance m to the body before and after (negative inside); Newton iterations,
    residual acceleration m/s² at the end, converged (see RecoveryConfig.tolerance), wall time ms."""

    vertices: np.ndarray
    faces: np.ndarray
    source_vertex: np.ndarray
    wrinkle_energy_before: float
    wrinkle_energy_after: float
    min_signed_distance_before: float
    min_signed_distance_after: float
    iterations: int
    residual: float
    converged: bool
    ms: float


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, merge_distance: float = 1e-6,
               short_edge_fraction: float = 0.1, min_component_faces: int = 20
               ) -> tuple[np.ndarray, np.ndarray]:
    """Repair a reconstructed mesh for simulation (pymeshlab filters, then needle collapse).

    Merges vertices closer than merge_distance m, removes duplicate and zero-area faces, repairs
    non-manifold edges (removing the fewest faces) and vertices (splitting them), drops
    components with fewer than min_component_faces faces, then collapses edges shorter than
    short_edge_fraction × the median edge length (needles; cha_core.garments.geometry).
    Returns (vertices (N, 3) float64, faces (M, 3) int64). Raises ValueError when nothing is left.
    """
    vertices, faces = check_mesh(vertices, faces)
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertices, faces.astype(np.int32)))
    mesh_set.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(merge_distance))
    mesh_set.meshing_remove_duplicate_faces()
    mesh_set.meshing_remove_null_faces()
    mesh_set.meshing_repair_non_manifold_edges(method=0)
    mesh_set.meshing_repair_non_manifold_vertices()
    mesh_set.meshing_remove_connected_component_by_face_number(mincomponentsize=min_component_faces)
    mesh_set.meshing_remove_unreferenced_vertices()
    mesh = mesh_set.current_mesh()
    vertices, faces = np.asarray(mesh.vertex_matrix(), np.float64), np.asarray(mesh.face_matrix(), np.int64)
    if len(faces) == 0:
        raise ValueError("nothing is left of the mesh after cleaning (all faces degenerate or tiny components)")
    if short_edge_fraction > 0:
        edges, _ = edges_with_counts(faces)
        lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
        vertices, faces = collapse_short_edges(vertices, faces, short_edge_fraction * float(np.median(lengths)))
    return vertices, faces


def flat_rest_topology(topology: ClothTopology) -> ClothTopology:
    """The same garment with every rest dihedral angle 0: bending energy then measures all
    curvature of the current shape, the wrinkle energy recovery removes."""
    return replace(topology, rest_angle=torch.zeros_like(topology.rest_angle))


def wrinkle_energy(vertices: np.ndarray | torch.Tensor, topology: ClothTopology, bending_stiffness: float) -> float:
    """Flat-rest bending energy (J) of positions (V, 3) on `topology`, stiffness N m."""
    params = ClothParameters(*(torch.tensor([value], dtype=torch.float64) for value in
                               (0.0, 0.0, bending_stiffness, 0.0, 0.0)))
    x = torch.as_tensor(np.asarray(vertices, np.float64) if not isinstance(vertices, torch.Tensor)
                        else vertices.double())[None]
    return float(bending_energy(x, flat_rest_topology(topology.to(torch.float64)), params)[0])


class _StaticProblem:
    """E(x) for x (1, V, 3) at the contacts of the current iterate, and its damped
    projected-Newton step; `free` (1, V, 1) is 0 at pinned vertices (no gradient, no step)."""

    def __init__(self, topology: ClothTopology, config: RecoveryConfig) -> None:
        material = resolve_material(config.material)
        self.config = config
        self.topology = topology
        self.flat = flat_rest_topology(topology)
        self.params = ClothParameters.from_materials(replace(
            material, lame_mu=material.lame_mu * config.membrane_scale,
            lame_lambda=material.lame_lambda * config.membrane_scale,
            bending_stiffness=material.bending_stiffness * config.bending_scale))
        self.masses = topology.vertex_masses(self.params.density)
        self.residual_masses = self.masses[0].clamp(min=float(self.masses[0].mean()))
        self.damping_diagonal = (self.masses[0] / config.damping_time ** 2).repeat_interleave(3).numpy()
        self.active_faces = torch.nonzero(topology.rest_area > 0).flatten()
        self.all_hinges = torch.arange(topology.hinges.shape[0])
        self.pattern = HessianPattern(topology, self.active_faces, self.all_hinges)
        self.contact_points = self.contact_normals = None
        self.free = torch.ones(1, topology.vertex_count, 1, dtype=torch.float64)
        self.anchor: torch.Tensor | None = None
        self.friction_weight = torch.zeros(topology.vertex_count, dtype=torch.float64)

    def set_anchor(self, positions: torch.Tensor) -> None:
        """The reconstructed positions (1, V, 3) static friction holds contact vertices at."""
        self.anchor = positions.detach().clone()

    def set_contacts(self, contact) -> None:
        self.contact_points = torch.as_tensor(contact.point)[None]
        self.contact_normals = torch.as_tensor(contact.normal)[None]
        touching = torch.as_tensor(contact.signed_distance < self.config.friction_distance, dtype=torch.float64)
        self.friction_weight = self.config.friction_stiffness * self.masses[0] * touching

    def friction_energy(self, x: torch.Tensor) -> torch.Tensor:
        """(1,) ½ Σ k_v ‖(I − n nᵀ)(x_v − x̂_v)‖² (static friction, module docstring)."""
        offset = x - self.anchor
        normal_part = (offset * self.contact_normals).sum(dim=-1)
        tangential_squared = (offset * offset).sum(dim=-1) - normal_part ** 2
        return 0.5 * (self.friction_weight[None] * tangential_squared).sum(dim=-1)

    def friction_hessian(self) -> torch.Tensor:
        """(V, 3, 3) k_v (I − n nᵀ) blocks of the friction term."""
        normals = self.contact_normals[0]
        projector = torch.eye(3, dtype=normals.dtype)[None] - normals[:, :, None] * normals[:, None, :]
        return self.friction_weight[:, None, None] * projector

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        config = self.config
        total = (bending_energy(x, self.flat, self.params)
                 + gravity_energy(x, self.masses, config.gravity)
                 + collision_energy(x, self.contact_points, self.contact_normals,
                                    config.collision_margin, config.collision_stiffness)
                 + normal_smoothness_energy(x, self.topology, config.smoothness_weight))
        if config.membrane_scale > 0:
            total = total + strain_energy(x, self.topology, self.params)
        if config.friction_stiffness > 0:
            total = total + self.friction_energy(x)
        return total[0]

    def energy_and_gradient(self, x: torch.Tensor) -> tuple[float, torch.Tensor]:
        x = x.detach().requires_grad_(True)
        energy = self.energy(x)
        (gradient,) = torch.autograd.grad(energy, x)
        return float(energy.detach()), gradient * self.free

    def residual(self, gradient: torch.Tensor) -> float:
        return float((torch.linalg.norm(gradient[0], dim=-1) / self.residual_masses).max())

    def newton_direction(self, x: torch.Tensor, gradient: torch.Tensor) -> torch.Tensor:
        """−(H₊ + M/τ²)⁻¹ ∇E, shortened to max_step. H₊: PSD element blocks (StVK projected,
        Gauss–Newton bending, exact collision; the smoothness term by its small-angle equivalent,
        Gauss–Newton on 2 w_n θ²); M/τ² the mass damping of `damping_time` τ."""
        config = self.config
        step = StepProblem(self.flat, self.params, x, x, self.masses, self.contact_points, self.contact_normals,
                           config.damping_time, config.collision_margin, config.collision_stiffness,
                           config.gravity)
        membrane, bending, collision = element_hessians(x, step, self.active_faces, self.all_hinges)
        hinges = self.topology.hinges
        smoothing = bending_gauss_newton(x[0].detach()[hinges], torch.zeros(len(hinges), dtype=x.dtype),
                                         torch.ones(len(hinges), dtype=x.dtype),
                                         torch.tensor(2.0 * config.smoothness_weight, dtype=x.dtype))
        pinned_diagonal = 1e12 * (1.0 - self.free[0, :, 0]).repeat_interleave(3).numpy()
        if config.friction_stiffness > 0:
            collision = collision + self.friction_hessian().to(collision.dtype)
        matrix = self.pattern.assemble(membrane, bending + smoothing, collision,
                                       self.damping_diagonal + pinned_diagonal)
        factor = splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        direction = torch.as_tensor(-factor.solve(gradient[0].reshape(-1).numpy())).reshape(1, -1, 3) * self.free
        longest = float(torch.linalg.norm(direction[0], dim=-1).max())
        return direction * min(1.0, config.max_step / longest) if longest > 0 else direction


def recover_rest_state(vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray,
                       body_faces: np.ndarray, config: RecoveryConfig | None = None,
                       pinned: np.ndarray | None = None, progress: Progress | None = None) -> RecoveryResult:
    """Static recovery of one reconstructed garment against its inner body.

    Args:
        vertices: (V, 3) reconstructed garment vertices, m (canonical frame, y up).
        faces: (F, 3) garment faces.
        body_vertices: (N, 3) inner body vertices, m; body_faces (M, 3), wound outward.
        config: RecoveryConfig (validated here).
        pinned: (V,) bool, input vertices held where they are (e.g. the rim of a garment cut out
            of a scan, which nothing else would hold up); cleaning keeps a vertex pinned when its
            nearest input vertex was.
        progress: cha_core.progress callback, step "recovery", after each Newton iteration (as a
            share of max_iterations; 100 when the iterations end).
    Returns:
        RecoveryResult on the cleaned mesh.
    Raises:
        ValueError: NaN/inf positions, bad shapes or indices, a bad config, nothing left after cleaning.
    """
    config = config or RecoveryConfig()
    config.validate()
    started = time.perf_counter()
    input_vertices, input_faces = check_mesh(vertices, faces, "garment")
    body_vertices, body_faces = check_mesh(body_vertices, body_faces, "body")
    if config.clean:
        garment_vertices, garment_faces = clean_mesh(input_vertices, input_faces, config.merge_distance,
                                                     config.short_edge_fraction, config.min_component_faces)
    else:
        garment_vertices, garment_faces = input_vertices, input_faces
    source = cKDTree(input_vertices).query(garment_vertices)[1].astype(np.int64)
    topology = ClothTopology.from_mesh(garment_vertices, garment_faces)
    problem = _StaticProblem(topology, config)
    if pinned is not None:
        pinned = np.asarray(pinned, bool)
        if pinned.shape != (len(input_vertices),):
            raise ValueError(f"pinned must have shape ({len(input_vertices)},), got {pinned.shape}")
        problem.free = torch.as_tensor(~pinned[source], dtype=torch.float64)[None, :, None]
    surface = SurfaceQuery(body_vertices, body_faces)
    bending_stiffness = float(problem.params.bending_stiffness[0])
    before = wrinkle_energy(garment_vertices, topology, bending_stiffness)
    x = torch.as_tensor(garment_vertices)[None].clone()
    problem.set_anchor(x)
    iterations, stalled = 0, False
    while True:
        contact = body_contacts(x[0].numpy(), body_vertices, body_faces, surface=surface)
        if iterations == 0:
            min_before = float(contact.signed_distance.min())
        problem.set_contacts(contact)
        energy, gradient = problem.energy_and_gradient(x)
        residual = problem.residual(gradient)
        outside = contact.signed_distance.min() >= 0
        if (outside and (residual <= config.tolerance or stalled)) or iterations >= config.max_iterations:
            break
        step = _line_search(problem, x, problem.newton_direction(x, gradient), energy, gradient)
        iterations += 1
        report(progress, "recovery", 100.0 * iterations / config.max_iterations)
        if step is None:
            break
        x, new_energy = step
        stalled = energy - new_energy <= config.energy_rtol * abs(energy)
    report(progress, "recovery", 100.0)
    recovered = x[0].numpy()
    if not np.isfinite(recovered).all():
        raise FloatingPointError("static recovery produced non-finite positions")
    after = wrinkle_energy(recovered, topology, bending_stiffness)
    converged = bool(contact.signed_distance.min() >= 0) and (residual <= config.tolerance or stalled)
    return RecoveryResult(recovered, garment_faces, source, before, after, min_before,
                          float(contact.signed_distance.min()), iterations, residual, converged,
                          1e3 * (time.perf_counter() - started))


def recover_garment(garment: GarmentData, body_vertices: np.ndarray, body_faces: np.ndarray,
                    config: RecoveryConfig | None = None, remesh: EdgeCollapseConfig | None = None,
                    pinned: np.ndarray | None = None, progress: Progress | None = None
                    ) -> tuple[GarmentData, RecoveryResult]:
    """Recover a garment's rest state with its own material, then optionally remesh it by
    C = L × K edge collapse (uniform density for the dynamics stage).

    The returned GarmentData keeps the name, type, layer and material; its mesh is the recovered
    (and remeshed) rest state with fresh normals, and skin weights and labels carried over from
    each output vertex's source input vertex. Shapes, errors and progress as recover_rest_state.
    """
    config = replace(config or RecoveryConfig(), material=garment.material())
    result = recover_rest_state(garment.mesh.vertices, garment.mesh.faces, body_vertices, body_faces,
                                config, pinned, progress)
    vertices, faces, source = result.vertices, result.faces, result.source_vertex
    if remesh is not None:
        collapsed = collapse_edges(vertices, faces, remesh)
        vertices, faces, source = collapsed.vertices, collapsed.faces, source[collapsed.source_vertex]
    mesh = garment.mesh
    recovered = MeshData(vertices=vertices.astype(np.float32), faces=faces,
                         normals=vertex_normals(vertices, faces).astype(np.float32),
                         labels=None if mesh.labels is None else mesh.labels[source],
                         class_names=list(mesh.class_names),
                         skin_bones=None if mesh.skin_bones is None else mesh.skin_bones[source],
                         skin_weights=None if mesh.skin_weights is None else mesh.skin_weights[source])
    return replace(garment, mesh=recovered), result


def _line_search(problem: _StaticProblem, x: torch.Tensor, direction: torch.Tensor, energy: float,
                 gradient: torch.Tensor) -> tuple[torch.Tensor, float] | None:
    """Backtracking Armijo search: (new x, its energy), None when the direction does not descend
    or no step does."""
    slope = float((gradient * direction).sum())
    if not slope < 0:
        return None
    step = 1.0
    with torch.no_grad():
        for _ in range(30):
            candidate = x + step * direction
            value = float(problem.energy(candidate))
            if math.isfinite(value) and value <= energy + 1e-4 * step * slope:
                return candidate, value
            step *= 0.5
    return None


@dataclass(frozen=True)
class AvatarRecoveryConfig:
    """Knobs of the recovery stage over a whole avatar.

    recovery: the static recovery of each garment (its material replaces recovery.material).
    target_vertex_count: garments with more vertices are remeshed by C = L × K edge collapse to
        this many (0: keep the reconstructed density).
    remesh_first: collapse before the recovery (default) rather than after it as the paper
        orders the two: the recovery's Newton solves grow faster than linearly with the vertex
        count, so remeshing a 10k-vertex reconstructed garment to 3k first makes the stage
        several times faster, and the recovery then also evens out the collapsed triangles.
    """

    recovery: RecoveryConfig = setting(factory=RecoveryConfig, description="static recovery of each garment")
    target_vertex_count: int = setting(3000, "garments with more vertices are edge-collapsed to this many (0: keep; "
                                             "the dynamics stage costs ~20 ms per frame per 2k garment vertices)")
    remesh_first: bool = setting(True, "collapse before the recovery (faster) instead of after it (the paper's "
                                       "order)")

    def validate(self) -> None:
        self.recovery.validate()
        if self.target_vertex_count != 0 and self.target_vertex_count < 16:
            raise ValueError(f"target_vertex_count must be 0 or >= 16, got {self.target_vertex_count}")


@dataclass(frozen=True)
class GarmentRecoveryReport:
    """What the recovery did to one garment: vertex counts before/after, wrinkle energy J
    before/after, the RecoveryResult's convergence, seconds of remeshing and of recovery."""

    name: str
    vertices_before: int
    vertices_after: int
    wrinkle_energy_before: float
    wrinkle_energy_after: float
    iterations: int
    converged: bool
    remesh_seconds: float
    recovery_seconds: float


GARMENT_PROGRESS = {"remesh": 12.0, "recovery": 92.0, "push_out": 100.0}
"""Percent of a garment's share of recover_avatar's progress done after each of its steps (each
garment an equal share): the demo T-shirt and pants took 1.5 s remeshing, 7-10 s of recovery and
about 1 s pushing out and re-skinning each."""


def recover_avatar(avatar: Avatar, config: AvatarRecoveryConfig = AvatarRecoveryConfig(),
                   progress: Progress | None = None) -> tuple[Avatar, list[GarmentRecoveryReport]]:
    """Rest-state templates of every garment of a separated avatar (inner layers first).

    Each garment is remeshed (AvatarRecoveryConfig), recovered against the avatar's inner body
    with its own material, pushed out to the template clearance from the body and the layers
    under it, and re-skinned from the inner body. Returns a new Avatar (same id and version,
    the body unchanged) and one report per garment, in the avatar's garment order.
    progress: cha_core.progress callback, steps "<garment>: remesh|recovery|push_out" (GARMENT_PROGRESS),
    during the recovery after each Newton iteration.
    """
    config.validate()
    avatar.validate()
    body = GarmentBody.from_avatar(avatar)
    body_vertices, body_faces = body.vertices, body.faces
    remesh = (EdgeCollapseConfig(target_vertex_count=config.target_vertex_count)
              if config.target_vertex_count else None)
    recovered_garments: list[GarmentData] = []
    reports = []
    share = 100.0 / len(avatar.garments) if avatar.garments else 100.0
    for done, garment in enumerate(sorted(avatar.garments, key=lambda item: item.layer)):
        garment_progress = within(progress, done * share, (done + 1) * share)
        count = len(garment.mesh.vertices)
        needs_remesh = remesh is not None and count > config.target_vertex_count
        started = time.perf_counter()
        if needs_remesh and config.remesh_first:
            collapsed = collapse_edges(garment.mesh.vertices, garment.mesh.faces, remesh)
            garment = reskin_garment(garment, body, collapsed.vertices, collapsed.faces)
        remesh_seconds = time.perf_counter() - started
        report(garment_progress, f"{garment.name}: remesh", GARMENT_PROGRESS["remesh"])
        rested, result = recover_garment(garment, body_vertices, body_faces, config.recovery,
                                         remesh if needs_remesh and not config.remesh_first else None,
                                         progress=within(garment_progress, GARMENT_PROGRESS["remesh"],
                                                         GARMENT_PROGRESS["recovery"], f"{garment.name}: recovery"))
        inner = [item for item in recovered_garments if item.layer < garment.layer]
        vertices = push_out_of_body(body, rested.mesh.vertices, rested.mesh.faces, inner)
        recovered_garments.append(reskin_garment(rested, body, vertices, rested.mesh.faces))
        report(garment_progress, f"{garment.name}: push_out", GARMENT_PROGRESS["push_out"])
        reports.append(GarmentRecoveryReport(garment.name, count, len(vertices), result.wrinkle_energy_before,
                                             result.wrinkle_energy_after, result.iterations, result.converged,
                                             remesh_seconds, 1e-3 * result.ms))
    order = {garment.name: index for index, garment in enumerate(avatar.garments)}
    recovered_garments.sort(key=lambda item: order[item.name])
    reports.sort(key=lambda report: order[report.name])
    rested_avatar = replace(avatar, garments=recovered_garments)
    rested_avatar.validate()
    return rested_avatar, reports
