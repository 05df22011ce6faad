"""Runs a FramePlan: ClothSolver for simulated garments, the cheap paths for the others.

Cheap paths carry the garment's current state by its skinning delta, x_{t+1} = x_t + S_{t+1} − S_t
(S = the garment skinned by AvatarPoser), so a drape (gravity sag, the simulated shape when a
garment switches from simulation) is kept instead of snapping back to the rest offset surface;
from a skinned start this is plain skinning. 'skin_and_project' and 'static_update' then push
vertices out of the body (project_out_of_body); 'static_update' also zeroes the velocity (no
inertia); 'skip' does no projection.

Drape check (the cloth_dynamics rule): after each simulated step of a tight garment the stepper
measures how far the solution lies from the cheap path from the same state (largest vertex
distance; its cost is in the garment's ms); a tight
garment within EffectsConfig.drape_tolerance_m is carried cheaply for at most
revalidate_frames frames, then simulated once more to measure again.

Separation: the planner's posed check (layer_gaps, every frame) measures how close each outer
garment that does not overlap its inner one in the canonical pose comes to it. Simulated
garments joined by separation pairs (an outer garment and the inner
garments it is kept outside of, both simulated) are solved jointly with two-way coupling
(cha_core.physics.layered.LayeredClothSolver: one Newton solve of the joint potential with the
separation term, Eq. 20). An inner garment on a cheap path is kinematic this frame, so it is
a collider: the outer garment is solved against the body merged with that inner garment's
positions at t + dt (the collision hinge, Eq. 12, on the inner surface: same cubic hinge and
margin as the layer term). Without separation a garment collides with the body only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from cha_core.avatar.model import GarmentData
from cha_core.effects.analysis import AvatarAnalysis, LayerGap, body_motion, layer_gaps, max_vertex_speed
from cha_core.effects.cheap import cheap_path_deviation, project_out_of_body
from cha_core.effects.config import EffectsConfig
from cha_core.effects.planner import FramePlan, plan_frame
from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.layered import LayeredClothSolver, LayerPair, coupled_groups
from cha_core.physics.scenes import merge_meshes
from cha_core.physics.solver import ClothSolver, ClothState, SolverConfig, StepStats
from cha_core.physics.topology import ClothTopology
from cha_core.render.camera import Camera


@dataclass
class FrameResult:
    """One planned frame: garment positions (V, 3) float64 by name, the plan, per-garment
    wall time (ms) and solver stats of the simulated garments (garments planned with separation
    share the LayeredClothSolver step's totals: iterations, worst residual, convergence and time;
    their gradient_norm and energy are NaN, the joint potential is not split by garment);
    kept_vertices: {(outer, inner): outer vertices the joint solver kept outside the inner
    garment this frame} for every separation pair solved jointly (0: the term did not engage)."""

    positions: dict[str, np.ndarray]
    plan: FramePlan
    ms: dict[str, float]
    stats: dict[str, StepStats] = field(default_factory=dict)
    kept_vertices: dict[tuple[str, str], int] = field(default_factory=dict)


class PlannedStepper:
    """Advances all garments of an avatar one frame at a time under the planner.

    Args:
        garments: the avatar's garments (rest meshes and materials).
        body_faces: (M, 3) body faces (outward winding).
        analysis: analyze_avatar() of the same avatar.
        config: planner settings.
        solver_config: the full solver settings (its max_iterations/tolerance are the full budget).
        dt: frame time, s.
    """

    def __init__(self, garments: list[GarmentData], body_faces: np.ndarray, analysis: AvatarAnalysis,
                 config: EffectsConfig, solver_config: SolverConfig, dt: float) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.garments = {garment.name: garment for garment in garments}
        if set(self.garments) != set(analysis.order):
            raise ValueError(f"garments {sorted(self.garments)} differ from the analysis {analysis.order}")
        self.body_faces = np.asarray(body_faces, np.int64)
        self.analysis, self.config, self.solver_config, self.dt = analysis, config, solver_config, dt
        self.solvers = {name: ClothSolver(ClothTopology.from_mesh(g.mesh.vertices, g.mesh.faces),
                                          g.material(), solver_config)
                        for name, g in self.garments.items()}
        self.states: dict[str, ClothState] = {}
        self._colliders: dict[str, tuple[str, ...]] = {}
        self._layered: dict[tuple, LayeredClothSolver] = {}
        self._body_frames: list[np.ndarray] = []
        self._skinned: dict[str, np.ndarray] = {}
        self._deviation: dict[str, float] = {}
        self._frames_since_measured: dict[str, int] = {}

    def reset(self, body_vertices: np.ndarray, garment_positions: dict[str, np.ndarray],
              skinned: dict[str, np.ndarray] | None = None, previous: dict[str, np.ndarray] | None = None,
              previous_body: np.ndarray | None = None) -> None:
        """Start from the first frame: body (N, 3) and every garment's positions (V, 3).

        skinned: the garments skinned to that body (default: garment_positions), from which
        static updates take the skinning delta; previous, previous_body: garment and body
        positions one frame earlier, giving the initial velocity (default: at rest).
        """
        self._body_frames = [np.asarray(body_vertices, np.float64)]
        if previous_body is not None:
            self._body_frames.insert(0, np.asarray(previous_body, np.float64))
        skinned = garment_positions if skinned is None else skinned
        self._skinned = {name: np.asarray(skinned[name], np.float64) for name in self.garments}
        self._deviation, self._frames_since_measured = {}, {}
        dtype = self.solver_config.dtype
        self.states = {}
        for name in self.garments:
            current = torch.as_tensor(np.asarray(garment_positions[name], np.float64), dtype=dtype)
            before = current if previous is None else torch.as_tensor(np.asarray(previous[name], np.float64),
                                                                      dtype=dtype)
            if before.shape != current.shape:
                raise ValueError(f"previous positions of {name!r} must have shape {tuple(current.shape)}")
            self.states[name] = ClothState(current.clone(), before.clone())
        self._colliders = {}

    def plan(self, body_next: np.ndarray, skinned_next: dict[str, np.ndarray], camera: Camera | None = None,
             config: EffectsConfig | None = None) -> FramePlan:
        """The plan for the step to body_next (without running it), under `config` (default:
        the stepper's own)."""
        motion = body_motion(self._body_frames[-2:] + [np.asarray(body_next, np.float64)], self.dt)
        speeds = {name: max_vertex_speed(state.x_current.double().numpy(), state.x_previous.double().numpy(),
                                         self.dt) for name, state in self.states.items()}
        config = config or self.config
        return plan_frame(self.analysis, config, motion, self.solver_config.max_iterations,
                          self.solver_config.tolerance, speeds, skinned_next, camera,
                          self.drape_deviation(config.revalidate_frames),
                          self.layer_gaps(body_next, speeds, motion.max_speed if motion else float("inf")))

    def layer_gaps(self, body_next: np.ndarray, speeds: dict[str, float], body_speed: float
                   ) -> dict[tuple[str, str], LayerGap]:
        """LayerGap of every layered pair at the current states against the body at t + dt; the
        reach is 2 Δt × the largest of the two garments' and the body's max vertex speeds (m/s)."""
        body = SurfaceQuery(np.asarray(body_next, np.float64), self.body_faces)
        positions = {name: state.x_current.double().numpy() for name, state in self.states.items()}
        return layer_gaps(self.analysis, positions, {name: g.mesh.faces for name, g in self.garments.items()}, body,
                          speeds, body_speed, self.dt)

    def drape_deviation(self, revalidate_frames: int) -> dict[str, float]:
        """{name: m} the measured deviation of each garment's last simulated step from the cheap
        path, for garments measured fewer than revalidate_frames frames ago."""
        return {name: deviation for name, deviation in self._deviation.items()
                if self._frames_since_measured[name] < revalidate_frames}

    def step(self, body_next: np.ndarray, skinned_next: dict[str, np.ndarray], camera: Camera | None = None
             ) -> FrameResult:
        """Advance every garment to the next frame.

        Args:
            body_next: (N, 3) body vertices at t + dt, m.
            skinned_next: {name: (V, 3)} garments skinned to the body at t + dt (AvatarPoser).
            camera: the viewer's camera, or None.
        """
        if not self.states:
            raise RuntimeError("call reset() before step()")
        body_next = np.asarray(body_next, np.float64)
        plan = self.plan(body_next, skinned_next, camera)
        surface = SurfaceQuery(body_next, self.body_faces)
        positions, ms, stats, kept = {}, {}, {}, {}
        margin = self.config.projection_margin_m
        dtype = self.solver_config.dtype
        simulated = [name for name, garment_plan in plan.garments.items() if garment_plan.mode == "simulate"]
        carried = {name: self.states[name].x_current.double().numpy()
                   + (np.asarray(skinned_next[name], np.float64) - self._skinned[name]) for name in plan.garments}
        for name, garment_plan in plan.garments.items():
            if garment_plan.mode == "simulate":
                continue
            started = time.perf_counter()
            state = self.states[name]
            if garment_plan.mode == "skip":
                x = carried[name]
            else:
                x, _ = project_out_of_body(carried[name], body_next, self.body_faces, margin, surface)
            moving = garment_plan.mode == "skin_and_project"
            self.states[name] = ClothState(torch.as_tensor(x, dtype=dtype),
                                           state.x_current if moving else torch.as_tensor(x, dtype=dtype))
            positions[name] = x
            ms[name] = 1e3 * (time.perf_counter() - started)
            if name in self._frames_since_measured:
                self._frames_since_measured[name] += 1
        for group, pairs in _layer_groups(plan, simulated):
            started = time.perf_counter()
            kinematic = tuple(sorted({inner for name in group for inner in plan.garments[name].separation_from
                                      if inner not in group}))
            budget = plan.garments[group[0]]
            if pairs:
                kept.update(self._simulate_jointly(group, pairs, kinematic, budget.max_iterations,
                                                   budget.tolerance, body_next, positions, stats))
            else:
                self._simulate(group[0], kinematic, budget.max_iterations, budget.tolerance, body_next, positions,
                               stats)
            for name in group:
                positions[name] = self.states[name].x_current.double().numpy()
                if self.analysis.fits[name].max_m < self.config.tight_fit_m:
                    self._measure_drape(name, positions[name], carried[name], body_next, surface)
            for name in group:
                ms[name] = 1e3 * (time.perf_counter() - started) / len(group)
        positions = {name: positions[name] for name in plan.garments}
        self._body_frames = (self._body_frames + [body_next])[-2:]
        self._skinned = {name: np.asarray(skinned_next[name], np.float64) for name in self.garments}
        return FrameResult(positions, plan, ms, stats, kept)

    def _measure_drape(self, name: str, simulated: np.ndarray, carried: np.ndarray, body_next: np.ndarray,
                       surface: SurfaceQuery) -> None:
        """Record how far a tight garment's simulated step lies from its cheap path (largest
        vertex distance, m): the planner's evidence for carrying it cheaply."""
        self._deviation[name] = cheap_path_deviation(simulated, carried, body_next, self.body_faces,
                                                     self.config.projection_margin_m, surface)
        self._frames_since_measured[name] = 0

    def _collider(self, kinematic: tuple[str, ...], body_next: np.ndarray, positions: dict[str, np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The body merged with the kinematic (cheap-path) inner garments' positions at t + dt."""
        if not kinematic:
            return body_next, self.body_faces
        return merge_meshes((body_next, self.body_faces),
                            *[(positions[inner], self.garments[inner].mesh.faces) for inner in kinematic])

    def _fresh_states(self, names: tuple[str, ...], kinematic: tuple[str, ...]) -> None:
        """Drop body-face correspondences of garments whose collider changed (they index it)."""
        for name in names:
            if self._colliders.get(name) != kinematic:
                self.states[name] = ClothState(self.states[name].x_current, self.states[name].x_previous)
                self._colliders[name] = kinematic

    def _simulate(self, name: str, kinematic: tuple[str, ...], max_iterations: int, tolerance: float,
                  body_next: np.ndarray, positions: dict[str, np.ndarray], stats: dict[str, StepStats]) -> None:
        solver = self.solvers[name]
        solver.config = replace(self.solver_config, max_iterations=max_iterations, tolerance=tolerance)
        self._fresh_states((name,), kinematic)
        self.states[name], stats[name] = solver.step(self.states[name], *self._collider(kinematic, body_next, positions),
                                                     self.dt)

    def _simulate_jointly(self, group: tuple[str, ...], pairs: tuple[LayerPair, ...], kinematic: tuple[str, ...],
                          max_iterations: int, tolerance: float, body_next: np.ndarray,
                          positions: dict[str, np.ndarray], stats: dict[str, StepStats]
                          ) -> dict[tuple[str, str], int]:
        """One LayeredClothSolver step of `group`; returns its kept vertices per (outer, inner) pair."""
        config = replace(self.solver_config, max_iterations=max_iterations, tolerance=tolerance)
        for name in group:
            self.solvers[name].config = config
        key = (group, pairs)
        if key not in self._layered:
            self._layered[key] = LayeredClothSolver({name: self.solvers[name] for name in group}, list(pairs),
                                                    overlap_distance_m=self.config.overlap_distance_m)
        layered = self._layered[key]
        layered.config = config
        self._fresh_states(group, kinematic)
        new_states, joint = layered.step({name: self.states[name] for name in group},
                                         *self._collider(kinematic, body_next, positions), self.dt)
        for name in group:
            self.states[name] = new_states[name]
            stats[name] = StepStats(joint.iterations, joint.residual, float("nan"), float("nan"), joint.ms,
                                    joint.converged, joint.contact_rounds, joint.line_search_failures,
                                    joint.min_signed_distance[name])
        return dict(joint.kept_vertices)


def _layer_groups(plan: FramePlan, simulated: list[str]) -> list[tuple[tuple[str, ...], tuple[LayerPair, ...]]]:
    """Simulated garments grouped by separation pairs between simulated garments (connected
    components, in plan order), each with its pairs; a garment without such pairs is alone."""
    pairs = [LayerPair(name, inner) for name in simulated for inner in plan.garments[name].separation_from
             if inner in simulated]
    return [(members, tuple(pair for pair in pairs if pair.outer in members))
            for members in coupled_groups(simulated, pairs)]
