"""Two-way multi-garment solve (Eq. 20): layered garments minimise one joint incremental potential

    E(x₁, …, x_G) = Σ_g E_g(x_g) + Σ_(outer, inner) E_sep(x_outer, x_inner)

(E_g each garment's own potential against the body, E_sep the separation hinge of
cha_core.physics.separation) with one Newton iteration over all garments' coordinates at once:
the Newton matrix is block diagonal in the garments (each ClothSolver's own matrix) plus the
Gauss–Newton blocks of every active separation pair, which couple an outer vertex to the three
corners of its inner face; the same line search, exact-if-definite Hessian, contact rounds and
tolerance as ClothSolver (the residual is the largest of the garments' residuals), so the
result is the exact joint minimiser: the inner garment feels the outer one pressing on it.

Which outer vertices are kept outside an inner garment is decided once per frame at the start
positions: those closer to the inner surface than overlap_distance_m and closer to it than to
the body (as in cha_core.effects.analysis.layer_overlap); their inner faces and barycentrics are
found at the start of the frame and re-found with every contact round. Only garments linked by a
pair that keeps vertices this frame are solved jointly; the others are independent and each is
solved by its own ClothSolver.step, so a pair of garments that are apart gets exactly the answer
of separate solves. One shared Newton solve of independent garments takes another path (one
line search, one definiteness test, one refactorisation schedule and contact rounds for all),
and on a buckling garment with several local minima it lands in another one: 14.8 mm on the
effects bench's two_layers_apart scene (docs/physics.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import sparse

from cha_core.garments.geometry import SurfaceQuery
from cha_core.physics.checks import check_finite
from cha_core.physics.separation import DEFAULT_LAYER_MARGIN_M, LayerTerm, inner_correspondence
from cha_core.physics.smoothness import safe_unit
from cha_core.physics.solver import ClothSolver, ClothState, newton_minimise


@dataclass(frozen=True)
class LayerPair:
    """`outer` is kept outside `inner` (garment names)."""

    outer: str
    inner: str


@dataclass
class LayeredStats:
    """One joint step: Newton iterations and contact rounds, whether the joint residual met the
    tolerance, the final residual (m/s², largest over garments), the smallest outer-to-inner
    distance along the inner normal over all kept vertices (m; negative: an outer vertex behind
    the inner surface), kept vertices per (outer, inner) pair, wall time (ms)."""

    iterations: int
    contact_rounds: int
    converged: bool
    residual: float
    min_layer_distance: float
    kept_vertices: dict[tuple[str, str], int]
    ms: float
    line_search_failures: int = 0
    min_signed_distance: dict[str, float] = field(default_factory=dict)
    """Per garment, its deepest vertex's signed distance to the body (m, negative inside)."""


class LayeredClothSolver:
    """Joint time integrator of several garments with two-way separation.

    Args:
        solvers: {name: ClothSolver} one per garment. The first garment's config (in solver order,
            inner layers first) sets the tolerance, iterations and contact rounds of a joint solve
            and whether separation counts (config.terms.separation); a garment solved alone uses
            its own config. All solvers must share one dtype.
        pairs: the layer pairs (LayerPair or (outer, inner) tuples).
        margin: separation margin, m; stiffness: separation stiffness, J/m³.
        overlap_distance_m: outer vertices closer than this to the inner surface are kept outside.
    """

    def __init__(self, solvers: dict[str, ClothSolver], pairs: list[LayerPair | tuple[str, str]],
                 margin: float = DEFAULT_LAYER_MARGIN_M, stiffness: float = 1e6,
                 overlap_distance_m: float = 0.03) -> None:
        self.solvers = dict(solvers)
        if not self.solvers:
            raise ValueError("need at least one garment")
        self.pairs = [pair if isinstance(pair, LayerPair) else LayerPair(*pair) for pair in pairs]
        for pair in self.pairs:
            if pair.outer not in self.solvers or pair.inner not in self.solvers or pair.outer == pair.inner:
                raise ValueError(f"layer pair {pair} must name two different garments of {sorted(self.solvers)}")
        if len({solver.config.dtype for solver in self.solvers.values()}) != 1:
            raise ValueError("all garments' solvers must use one dtype")
        if not margin >= 0 or not stiffness >= 0 or not overlap_distance_m > 0:
            raise ValueError("need margin >= 0, stiffness >= 0 and overlap_distance_m > 0")
        self.margin, self.stiffness, self.overlap_distance_m = margin, stiffness, overlap_distance_m
        self.order = _inner_first(list(self.solvers), self.pairs)
        self.config = self.solvers[self.order[0]].config

    def _faces(self, name: str) -> torch.Tensor:
        return self.solvers[name].topology.faces

    def kept_vertices(self, pair: LayerPair, positions: dict[str, np.ndarray], body: SurfaceQuery) -> np.ndarray:
        """Indices of pair.outer's vertices kept outside pair.inner (see module docstring)."""
        outer = positions[pair.outer]
        inner = SurfaceQuery(positions[pair.inner], self._faces(pair.inner).numpy())
        to_inner = np.abs(inner.signed_distance(outer))
        to_body = np.abs(body.signed_distance(outer))
        return np.flatnonzero((to_inner < self.overlap_distance_m) & (to_inner < to_body))

    def step(self, states: dict[str, ClothState], body_vertices_next: np.ndarray, body_faces: np.ndarray,
             dt: float) -> tuple[dict[str, ClothState], LayeredStats]:
        """Advance every garment one frame against the body at t + dt (shapes as ClothSolver.step).

        Garments are solved jointly only where a layer pair keeps outer vertices this frame: the
        joint potential of garments with no active pair between them is a sum of independent
        potentials, so each such group (a garment alone: its own ClothSolver.step) is minimised on
        its own, exactly as a run without separation does (a shared Newton solve would change
        each garment's path and, on non-convex potentials, its answer: see the module docstring).
        Returns the new states by name and LayeredStats (summed iterations, the worst residual
        and convergence, total time).
        """
        started = time.perf_counter()
        if set(states) != set(self.solvers):
            raise ValueError(f"states for {sorted(states)} differ from the garments {sorted(self.solvers)}")
        for name in self.order:
            check_finite(f"{name} state.x_current", states[name].x_current)
            check_finite(f"{name} state.x_previous", states[name].x_previous)
        check_finite("body_vertices_next", np.asarray(body_vertices_next, np.float64))
        body = SurfaceQuery(np.asarray(body_vertices_next, np.float64), np.asarray(body_faces, np.int64))
        start = {name: states[name].x_current.double().numpy() for name in self.order}
        separation = self.config.terms.separation
        kept = {pair: self.kept_vertices(pair, start, body) for pair in self.pairs} if separation else {}
        new_states: dict[str, ClothState] = {}
        totals = dict(iterations=0, rounds=0, converged=True, residual=0.0, failures=0)
        deepest: dict[str, float] = {}
        for group in coupled_groups(self.order, [pair for pair, vertices in kept.items() if len(vertices)]):
            if len(group) == 1:
                name = group[0]
                new_states[name], stats = self.solvers[name].step(states[name], body_vertices_next, body_faces, dt)
                part = dict(iterations=stats.iterations, rounds=stats.contact_rounds, converged=stats.converged,
                            residual=stats.residual, failures=stats.line_search_failures)
                deepest[name] = stats.min_signed_distance
            else:
                group_kept = {pair: vertices for pair, vertices in kept.items() if pair.outer in group}
                part = self._joint_step(group, group_kept, states, body_vertices_next, body_faces, dt,
                                        new_states, deepest)
            totals = dict(iterations=totals["iterations"] + part["iterations"],
                          rounds=max(totals["rounds"], part["rounds"]),
                          converged=totals["converged"] and part["converged"],
                          residual=max(totals["residual"], part["residual"]),
                          failures=totals["failures"] + part["failures"])
        parts = {name: new_states[name].x_current for name in self.order}
        distance = self._min_layer_distance(parts, kept)
        return {name: new_states[name] for name in self.order}, LayeredStats(
            totals["iterations"], totals["rounds"], totals["converged"], totals["residual"], distance,
            {(pair.outer, pair.inner): len(v) for pair, v in kept.items()}, 1e3 * (time.perf_counter() - started),
            totals["failures"], {name: deepest[name] for name in self.order})

    def _joint_step(self, group: tuple[str, ...], kept: dict[LayerPair, np.ndarray], states: dict[str, ClothState],
                    body_vertices_next: np.ndarray, body_faces: np.ndarray, dt: float,
                    new_states: dict[str, ClothState], deepest: dict[str, float]) -> dict:
        """One Newton solve of the joint potential of `group` (solver order) with the kept pairs;
        writes the group's new states and deepest body distances, returns its totals."""
        prepared = [self.solvers[name].prepare(states[name], body_vertices_next, body_faces, dt) for name in group]
        problems = [problem for problem, _, _ in prepared]
        x = torch.cat([start for _, start, _ in prepared], dim=1)
        system = _JointSystem(self, group, problems, kept)

        def minimise(x_start: torch.Tensor, tolerance: float):
            system.correspond(x_start)
            return newton_minimise(system, x_start, tolerance, self.config)

        driver = self.solvers[group[0]]
        x, iterations, converged, failures, rounds, contacts = driver.contact_rounds(
            minimise, x, problems, body_vertices_next, body_faces, [contact for _, _, contact in prepared])
        _, gradient = system.energy_and_gradient(x)
        residual = system.residual(gradient)
        parts = dict(zip(group, torch.split(x[0].detach(), system.counts)))
        for name, problem, contact in zip(group, problems, contacts):
            new_states[name] = ClothState(parts[name].clone(), problem.x_current[0].detach(), contact.face)
            deepest[name] = float(contact.signed_distance.min())
        return dict(iterations=iterations, rounds=rounds, converged=converged and residual <= self.config.tolerance,
                    residual=residual, failures=failures)

    def _min_layer_distance(self, positions: dict[str, torch.Tensor], kept: dict[LayerPair, np.ndarray]) -> float:
        distances = [np.inf]
        for pair, vertices in kept.items():
            if len(vertices):
                inner = SurfaceQuery(positions[pair.inner].double().numpy(), self._faces(pair.inner).numpy())
                distances.append(float(inner.signed_distance(positions[pair.outer].double().numpy()[vertices]).min()))
        return min(distances)


class _JointSystem:
    """Some garments' problems plus their separation pairs as one system for newton_minimise;
    x (1, ΣV, 3) holds the garments `names` in that (solver) order."""

    def __init__(self, layered: LayeredClothSolver, names: tuple[str, ...], problems: list,
                 kept: dict[LayerPair, np.ndarray]) -> None:
        self.layered, self.problems = layered, problems
        self.solvers = [layered.solvers[name] for name in names]
        self.counts = [problem.x_current.shape[1] for problem in problems]
        self.offsets = dict(zip(names, np.cumsum([0] + self.counts[:-1])))
        self.index = {name: i for i, name in enumerate(names)}
        self.kept = {pair: torch.as_tensor(v, dtype=torch.int64) for pair, v in kept.items() if len(v)}
        self.terms: dict[LayerPair, LayerTerm] = {}
        self.factorisations = [0, 0]

    def _split(self, x: torch.Tensor) -> list[torch.Tensor]:
        return list(torch.split(x, self.counts, dim=1))

    def correspond(self, x: torch.Tensor) -> None:
        """(Re)linearise every pair at x: each kept outer vertex's inner face, barycentrics and
        that face's normal (held fixed, like the body contacts' tangent planes)."""
        parts = self._split(x.detach())
        self.terms = {}
        for pair, vertices in self.kept.items():
            outer, inner = parts[self.index[pair.outer]][0], parts[self.index[pair.inner]][0]
            inner_faces = self.layered._faces(pair.inner)
            face, bary = inner_correspondence(outer.double().numpy()[vertices.numpy()], inner.double().numpy(),
                                              inner_faces.numpy())
            face = torch.as_tensor(face, dtype=torch.int64)
            corners = inner.double()[inner_faces[face]]
            normal = safe_unit(torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
            self.terms[pair] = LayerTerm("outer", inner, inner_faces, vertices, face, torch.as_tensor(bary),
                                         self.layered.margin, self.layered.stiffness, normal)

    def _energy(self, x: torch.Tensor, accurate: bool) -> torch.Tensor:
        parts = self._split(x)
        energy = sum(solver.potential(part, problem, accurate)
                     for solver, part, problem in zip(self.solvers, parts, self.problems))
        for pair, term in self.terms.items():
            energy = energy + term.pair_energy(parts[self.index[pair.outer]], parts[self.index[pair.inner]])[0]
        return energy

    def energy_and_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.detach().requires_grad_(True)
        energy = self._energy(x, accurate=False)
        (gradient,) = torch.autograd.grad(energy, x)
        return energy.detach(), gradient

    def residual(self, gradient: torch.Tensor) -> float:
        return max(solver.residual(part) for solver, part in zip(self.solvers, self._split(gradient)))

    def accurate_energy(self, x: torch.Tensor) -> float:
        with torch.no_grad():
            return float(self._energy(x.double(), accurate=True))

    def matrix(self, x: torch.Tensor, exact: bool) -> sparse.csc_matrix:
        parts = self._split(x.detach())
        blocks = sparse.block_diag([solver.newton_matrix(part, problem, exact) for solver, part, problem
                                    in zip(self.solvers, parts, self.problems)], format="csc")
        if not self.terms:
            return blocks
        entries = [term.pair_hessian_entries(parts[self.index[pair.outer]][0], parts[self.index[pair.inner]][0],
                                             self.offsets[pair.outer], self.offsets[pair.inner])
                   for pair, term in self.terms.items()]
        rows, cols, values = (np.concatenate(part) for part in zip(*entries))
        coupling = sparse.csc_matrix((values, (rows, cols)), shape=blocks.shape)
        return (blocks + coupling).tocsc()


def coupled_groups(order: list[str], pairs: list[LayerPair]) -> list[tuple[str, ...]]:
    """Garments connected through the given pairs (connected components), each in `order`,
    groups ordered by their first garment; a garment in no pair is a group of its own."""
    group_of = {name: {name} for name in order}
    for pair in pairs:
        merged = group_of[pair.outer] | group_of[pair.inner]
        for name in merged:
            group_of[name] = merged
    groups, seen = [], set()
    for name in order:
        if name not in seen:
            members = tuple(member for member in order if member in group_of[name])
            seen.update(members)
            groups.append(members)
    return groups


def _inner_first(names: list[str], pairs: list[LayerPair]) -> list[str]:
    """Garment names ordered so every inner layer comes before its outer ones (ValueError on a cycle)."""
    remaining, ordered = list(names), []
    while remaining:
        ready = [name for name in remaining
                 if not any(pair.outer == name and pair.inner in remaining for pair in pairs)]
        if not ready:
            raise ValueError(f"layer pairs form a cycle among {remaining}")
        ordered.extend(ready)
        remaining = [name for name in remaining if name not in ready]
    return ordered
