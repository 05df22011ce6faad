"""Reference implicit cloth solver: each frame minimises the incremental potential.

One step from state (x_t, x_{t−1}) to x_{t+1} = argmin_x E(x), E = inertia (Eq. 15) + StVK strain
(Eq. 16) + bending (Eq. 10) + gravity (Eq. 11) + body collision (Eq. 12) + lagged Coulomb friction
against the body (cha_core.physics.coulomb; μ = SolverConfig.friction_coefficient, 0 switches it
off and leaves the frictionless solve unchanged), solved to a stated tolerance:

    converged  <=>  max_i ‖∇_i E(x)‖ / max(m_i, m̄)  <=  tolerance   (residual acceleration, m/s²)

i.e. the largest per-vertex force imbalance divided by the vertex mass, where vertices lighter
than the mean vertex mass m̄ (slivers, mass-floor vertices) are measured against m̄ instead.
In float32 the residual has a floor set by position resolution times contact stiffness
(about 5e-3 m/s² for the small test scenes near the origin, about 0.5 m/s² for a 4.5k-vertex
T-shirt on the body, whose vertices lie up to 0.8 m from the origin): use float32 only with
tolerances above that floor. Methods:
- "newton": Newton with a backtracking Armijo line search. The Newton matrix is M/Δt² plus the
  exact StVK blocks, Gauss–Newton bending blocks and exact collision blocks, assembled into a
  fixed sparse pattern (one scatter per assembly) and factorised in float64 by sparse Cholesky
  (CHOLMOD through `cholespy`; linear_solver="superlu" or a missing cholespy uses SuperLU
  with symmetric, diagonal pivoting instead, whose U diagonal gives the matrix's inertia).
  When the factorisation shows the matrix indefinite (compressed triangles: Cholesky fails, or
  a SuperLU pivot is ≤ 0), or its direction fails the line search, the step falls back to
  projected Newton (∂P/∂F eigenvalues clamped to ≥ 0: SPD). Cholesky scales much better than
  SuperLU's LU (less fill; see docs/physics.md).
  Projecting every step (hessian="projected") converges only linearly on buckling cloth: the
  clamped model is much stiffer than the true one (on a walking T-shirt 2–4× more iterations).
  A factorisation is reused while each step shrinks the residual below refactor_ratio × the
  previous one;
- "lbfgs": torch.optim.LBFGS with strong-Wolfe line search on mass-scaled coordinates
  z = √m x / Δt (the inertia Hessian becomes the identity).
Contacts are linearised at the start of each contact round and re-found at the solution;
another round runs while some vertex is still inside the body (up to contact_rounds). Friction's
normal forces and tangent bases are lagged: the first from the contacts of x_t on the body it was
solved against (the previous step's equilibrium), then from each relinearisation (body stage,
contact round) at that minimisation's solution.
When the body moves far in one frame (the state carries the body it was solved against), the
step first follows the body in stages: the body is interpolated from its last position to the
new one so that no body vertex moves more than body_stage_m per stage, and each stage is
minimised (to round_tolerance) against contacts found on that stage's body. Without stages a
vertex that starts deep inside the moved body (a limb sweeping through a sleeve) gets its
closest point on the far side of a thin part and is pushed through it. The stages only move
the start: the step still ends with the usual contact rounds on the body at t + dt.
SolverConfig.terms switches terms of the potential off (cha_core.physics.terms); without
inertia the Newton matrix keeps M/Δt² as a regulariser, so the minimiser is still the static
equilibrium's. `step(..., layers=...)` adds separation terms against fixed partner garments
(used by cha_core.physics.layered for the joint multi-garment solve).
Energies, gradients and Hessian blocks use `dtype` (float64 by default for accuracy, float32
for speed); the sparse linear solve and the line-search energy comparisons always run in float64.
"""
from __future__ import annotations

import ctypes
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.linalg import splu

from cha_core.avatar.materials import Material
from cha_core.physics.checks import check_finite
from cha_core.physics.collision import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS,
                                        BodyContact, body_contacts)
from cha_core.physics.coulomb import DEFAULT_FRICTION_COEFFICIENT, DEFAULT_FRICTION_VELOCITY
from cha_core.physics.gravity import STANDARD_GRAVITY
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.potential import StepProblem, element_hessians, incremental_potential
from cha_core.physics.separation import LayerTerm
from cha_core.physics.terms import EnergyTerms
from cha_core.physics.topology import ClothTopology

METHODS = ("newton", "lbfgs")
CORRESPONDENCES = ("nearest", "previous")
HESSIANS = ("exact_if_definite", "projected")
LINEAR_SOLVERS = ("auto", "cholmod", "superlu")

try:
    import cholespy
except ImportError:  # SuperLU (scipy) still solves every system, only slower on large garments
    cholespy = None


@dataclass(frozen=True)
class SolverConfig:
    """Solver settings (sweep tolerance, max_iterations, dtype, method for benchmarks).

    tolerance: residual acceleration in m/s² (see module docstring).
    max_iterations: Newton iterations (or L-BFGS iterations) per contact round.
    correspondence: "nearest" (search the closest body face every contact round) or "previous"
        (keep each vertex's body face from the previous frame and only move the closest point
        on it; the first step, with no previous faces, searches).
    contact_rounds: contact linearisations per frame (≥ 1), after the body stages.
    body_stage_m: the largest body-vertex travel (m) per body stage (see module docstring); a
        step whose body moves less than this has one stage, as without staging.
    max_body_stages: cap on the body stages of one step (1 switches staging off).
    round_tolerance: residual (m/s²) at which a contact round that finds vertices inside the
        body stops early, to relinearise the contacts there; the last round (the reported
        solution) always runs to `tolerance`. Values ≤ tolerance converge every round fully.
    refactor_ratio: Newton reuses the Hessian factorisation while each step shrinks the residual
        below this fraction of the previous one (0 refactors every iteration: plain Newton).
    hessian: "exact_if_definite" (exact membrane blocks while the assembled matrix is positive
        definite, projected otherwise) or "projected" (always PSD-projected); see module docstring.
    terms: which terms of the potential are on (EnergyTerms; all by default).
    linear_solver: "cholmod" (sparse Cholesky by CHOLMOD via cholespy), "superlu" (scipy's
        SuperLU in symmetric mode) or "auto" (cholmod when cholespy is installed, else superlu).
        Both give the same Newton step; they differ in time and memory (fill).
    friction_coefficient: Coulomb μ of the cloth on the body (0: frictionless, exactly the solve
        without the friction term); friction_velocity: ε_v m/s, the slip speed below which
        friction holds (static) instead of sliding (cha_core.physics.coulomb).
    """

    method: str = "newton"
    tolerance: float = 1e-2
    max_iterations: int = 100
    dtype: torch.dtype = torch.float64
    collision_margin: float = DEFAULT_COLLISION_MARGIN_M
    collision_stiffness: float = DEFAULT_COLLISION_STIFFNESS
    correspondence: str = "nearest"
    contact_rounds: int = 3
    body_stage_m: float = 0.02
    max_body_stages: int = 16
    round_tolerance: float = 1.0
    refactor_ratio: float = 0.5
    gravity: tuple[float, float, float] = STANDARD_GRAVITY
    hessian: str = "exact_if_definite"
    terms: EnergyTerms = EnergyTerms()
    linear_solver: str = "auto"
    friction_coefficient: float = DEFAULT_FRICTION_COEFFICIENT
    friction_velocity: float = DEFAULT_FRICTION_VELOCITY

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.correspondence not in CORRESPONDENCES:
            raise ValueError(f"correspondence must be one of {CORRESPONDENCES}, got {self.correspondence!r}")
        if not self.tolerance > 0 or self.max_iterations < 1 or self.contact_rounds < 1:
            raise ValueError("tolerance must be > 0, max_iterations and contact_rounds >= 1")
        if not self.body_stage_m > 0 or self.max_body_stages < 1:
            raise ValueError(f"body_stage_m must be > 0 and max_body_stages >= 1, got {self.body_stage_m}, "
                             f"{self.max_body_stages}")
        if not self.round_tolerance > 0:
            raise ValueError(f"round_tolerance must be > 0, got {self.round_tolerance}")
        if not 0.0 <= self.refactor_ratio <= 1.0:
            raise ValueError(f"refactor_ratio must lie in [0, 1], got {self.refactor_ratio}")
        if self.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {self.dtype}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}")
        if self.linear_solver == "cholmod" and cholespy is None:
            raise ValueError("linear_solver='cholmod' needs the cholespy package (pip install cholespy)")
        if not (0.0 <= self.friction_coefficient < np.inf) or not (0.0 < self.friction_velocity < np.inf):
            raise ValueError(f"friction_coefficient must be finite and >= 0 and friction_velocity finite and > 0, "
                             f"got {self.friction_coefficient}, {self.friction_velocity}")
        if not isinstance(self.terms, EnergyTerms):
            raise ValueError(f"terms must be an EnergyTerms, got {type(self.terms).__name__}")
        self.terms.validate()


@dataclass
class ClothState:
    """Garment state: x_current (V, 3) = x_t and x_previous (V, 3) = x_{t−1} (m);
    contact_faces (V,) the body faces assigned in the last step (None before the first);
    body_vertices (N, 3) the body x_t was solved against (None before the first step: the next
    step then has a single body stage)."""

    x_current: torch.Tensor
    x_previous: torch.Tensor
    contact_faces: np.ndarray | None = None
    body_vertices: np.ndarray | None = None

    @classmethod
    def at_rest(cls, positions: np.ndarray | torch.Tensor, dtype: torch.dtype = torch.float64) -> "ClothState":
        """A state with zero velocity at positions (V, 3)."""
        x = torch.as_tensor(np.asarray(positions) if not isinstance(positions, torch.Tensor) else positions,
                            dtype=dtype)
        return cls(x.clone(), x.clone())

    def velocity(self, dt: float) -> torch.Tensor:
        return (self.x_current - self.x_previous) / dt


@dataclass
class StepStats:
    """What one step did: total iterations over all body stages and contact rounds, the final
    residual acceleration (m/s²) and gradient ∞-norm (N), the final potential (J), wall time
    (ms), the contact rounds of the last stage and the number of body stages."""

    iterations: int
    residual: float
    gradient_norm: float
    energy: float
    ms: float
    converged: bool
    contact_rounds: int
    line_search_failures: int = 0
    min_signed_distance: float = field(default=float("nan"))
    factorisations: int = 0
    projected_factorisations: int = 0
    body_stages: int = 1


class ClothSolver:
    """Implicit time integrator of one garment.

    Args:
        topology: rest-state constants (ClothTopology.from_mesh), any dtype.
        material: a Material or ClothParameters with B = 1.
        config: SolverConfig.
    """

    def __init__(self, topology: ClothTopology, material: Material | ClothParameters,
                 config: SolverConfig | None = None) -> None:
        self.config = config or SolverConfig()
        self.config.validate()
        dtype = self.config.dtype
        self.topology = topology.to(dtype)
        self._topology64 = topology.to(torch.float64)
        params = material if isinstance(material, ClothParameters) else ClothParameters.from_materials(material)
        if params.lame_mu.shape[0] != 1:
            raise ValueError("ClothSolver simulates one garment: material parameters need B = 1")
        self.params = params.to(dtype)
        self.masses = self.topology.vertex_masses(self.params.density)
        self._residual_masses = self.masses[0].clamp(min=float(self.masses[0].mean()))
        self._active_faces = torch.nonzero(self.topology.rest_area > 0).flatten()
        self._active_hinges = torch.nonzero((self.topology.hinge_weight > 0)
                                            & (self.params.bending_stiffness[0] > 0)).flatten()
        self._pattern = HessianPattern(self.topology, self._active_faces, self._active_hinges)
        self._factorisations = [0, 0]   # [all, projected] in the current step

    def step(self, state: ClothState, body_vertices_next: np.ndarray, body_faces: np.ndarray, dt: float,
             layers: Sequence[LayerTerm] = (), initial_guess: torch.Tensor | None = None
             ) -> tuple[ClothState, StepStats]:
        """Advance one frame against the body at the next frame.

        Args:
            state: ClothState at t (positions (V, 3)).
            body_vertices_next: (N, 3) body vertices at t + dt, m.
            body_faces: (M, 3) body faces (outward winding).
            dt: time step, s (> 0).
            layers: separation terms against other garments held fixed (LayerTerm); they count
                only while config.terms.separation is on.
            initial_guess: (V, 3) start of the minimisation (default: the better of the
                inertial prediction and x_t); body contacts are first linearised there.
        Returns:
            (state at t + dt, StepStats).
        Raises:
            ValueError: non-finite inputs (named), wrong shapes, dt ≤ 0.
        """
        started = time.perf_counter()
        config = self.config
        bodies = self.body_stages(state.body_vertices, body_vertices_next)
        problem, x, contact = self.prepare(state, body_vertices_next, body_faces, dt, layers, initial_guess,
                                           start_body=bodies[0])
        self._factorisations = [0, 0]
        minimise = self._newton if config.method == "newton" else self._lbfgs
        stage_iterations = stage_failures = 0
        for body in bodies[1:]:
            x, used, _, failed = minimise(x, problem, max(config.tolerance, config.round_tolerance))
            stage_iterations, stage_failures = stage_iterations + used, stage_failures + failed
            contact = body_contacts(x[0].detach().double().numpy(), body, body_faces,
                                    contact.face if config.correspondence == "previous" else None)
            problem.relinearise(contact, x, body_faces)
        x, iterations, converged, failures, rounds, contact = self.contact_rounds(
            lambda start, tolerance: minimise(start, problem, tolerance), x, [problem],
            body_vertices_next, body_faces, [contact])
        contact = contact[0]
        iterations, failures = iterations + stage_iterations, failures + stage_failures
        energy, gradient = self.energy_and_gradient(x, problem)
        residual = self.residual(gradient)
        x_next = x[0].detach()
        if not bool(torch.isfinite(x_next).all()):
            raise FloatingPointError("solver produced non-finite positions")
        stats = StepStats(iterations, residual, float(gradient.abs().max()), float(energy),
                          1e3 * (time.perf_counter() - started), converged and residual <= config.tolerance,
                          rounds, failures, float(contact.signed_distance.min()), *self._factorisations,
                          len(bodies))
        return ClothState(x_next, problem.x_current[0].detach(), contact.face,
                          np.array(body_vertices_next, np.float64)), stats

    def body_stages(self, body_vertices: np.ndarray | None, body_vertices_next: np.ndarray) -> list[np.ndarray]:
        """The bodies (N, 3) the step's stages are solved against, ending with body_vertices_next:
        evenly interpolated from body_vertices (the state's body at t) so that no vertex moves
        more than config.body_stage_m per stage, at most config.max_body_stages (one stage
        without a previous body, a changed vertex count or with collision off)."""
        config = self.config
        body_next = np.asarray(body_vertices_next, np.float64)
        check_finite("body_vertices_next", body_next)
        if (body_vertices is None or not config.terms.collision or config.max_body_stages == 1
                or np.shape(body_vertices) != body_next.shape):
            return [body_next]
        body = np.asarray(body_vertices, np.float64)
        travel = float(np.linalg.norm(body_next - body, axis=1).max(initial=0.0))
        count = int(min(config.max_body_stages, max(1, np.ceil(travel / config.body_stage_m))))
        return [body + (k / count) * (body_next - body) for k in range(1, count)] + [body_next]

    def prepare(self, state: ClothState, body_vertices_next: np.ndarray, body_faces: np.ndarray, dt: float,
                layers: Sequence[LayerTerm] = (), initial_guess: torch.Tensor | None = None,
                start_body: np.ndarray | None = None) -> tuple[StepProblem, torch.Tensor, BodyContact]:
        """The frame's StepProblem (contacts linearised at the start on start_body, default
        body_vertices_next; friction lagged at x_t on the state's body), the start x (1, V, 3)
        and the body contacts there; checks the inputs as step() documents."""
        config, dtype = self.config, self.config.dtype
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        check_finite("state.x_current", state.x_current)
        check_finite("state.x_previous", state.x_previous)
        body_vertices = np.asarray(body_vertices_next, np.float64)
        check_finite("body_vertices_next", body_vertices)
        vertex_count = self.topology.vertex_count
        for name, value in (("state.x_current", state.x_current), ("state.x_previous", state.x_previous)):
            if tuple(value.shape) != (vertex_count, 3):
                raise ValueError(f"{name} must have shape ({vertex_count}, 3), got {tuple(value.shape)}")
        x_current = state.x_current.to(dtype)[None]
        x_previous = state.x_previous.to(dtype)[None]
        if initial_guess is not None:
            if tuple(initial_guess.shape) != (vertex_count, 3):
                raise ValueError(f"initial_guess must have shape ({vertex_count}, 3), got {tuple(initial_guess.shape)}")
            check_finite("initial_guess", initial_guess)
        use_previous = config.correspondence == "previous" and state.contact_faces is not None
        start = x_current[0] if initial_guess is None else initial_guess
        previous_body = None if state.body_vertices is None else np.asarray(state.body_vertices, np.float64)
        if previous_body is not None and previous_body.shape != body_vertices.shape:
            previous_body = None
        contact = body_contacts(start.double().numpy(),
                                body_vertices if start_body is None else np.asarray(start_body, np.float64),
                                body_faces, state.contact_faces if use_previous else None)
        problem = StepProblem(self.topology, self.params, x_current, x_previous, self.masses,
                              torch.as_tensor(contact.point, dtype=dtype)[None],
                              torch.as_tensor(contact.normal, dtype=dtype)[None], float(dt),
                              config.collision_margin, config.collision_stiffness, config.gravity,
                              config.terms, tuple(layers), config.friction_coefficient, config.friction_velocity,
                              body_motion=None if previous_body is None else body_vertices - previous_body)
        if problem.has_friction:
            held = contact if previous_body is None else body_contacts(
                x_current[0].double().numpy(), previous_body, body_faces, state.contact_faces if use_previous else None)
            problem.friction = problem.lag_friction(held, x_current, body_faces)
        x = self._initial_guess(problem) if initial_guess is None else initial_guess.to(dtype)[None].clone()
        return problem, x, contact

    def contact_rounds(self, minimise, x: torch.Tensor, problems: list[StepProblem], body_vertices: np.ndarray,
                       body_faces: np.ndarray, contacts: list[BodyContact]):
        """Minimise with contacts relinearised at the solution while a vertex is inside the body.

        minimise(x, tolerance) -> (x, iterations, converged, failures) solves the problems'
        joint potential from x; x (1, ΣV, 3) holds the problems' garments one after another
        (one problem for a single garment). Rounds other than the last stop at round_tolerance
        (see SolverConfig). Returns (x, iterations, converged, failures, rounds, contacts).
        """
        config = self.config
        counts = [problem.x_current.shape[1] for problem in problems]

        def relinearise() -> list[BodyContact]:
            return [body_contacts(part[0].detach().double().numpy(), body_vertices, body_faces,
                                  contact.face if config.correspondence == "previous" else None)
                    for part, contact in zip(torch.split(x, counts, dim=1), contacts)]

        iterations = failures = rounds = 0
        converged = False
        collision = problems[0].terms.collision
        for rounds in range(1, config.contact_rounds + 1):
            final = rounds == config.contact_rounds or not collision
            tolerance = config.tolerance if final else max(config.tolerance, config.round_tolerance)
            x, used, converged, failed = minimise(x, tolerance)
            iterations, failures = iterations + used, failures + failed
            if collision:
                contacts = relinearise()
                final = final or min(contact.signed_distance.min() for contact in contacts) >= 0.0
            if final:
                if tolerance > config.tolerance:
                    x, used, converged, failed = minimise(x, config.tolerance)
                    iterations, failures = iterations + used, failures + failed
                    contacts = relinearise()
                break
            for problem, contact, part in zip(problems, contacts, torch.split(x, counts, dim=1)):
                problem.relinearise(contact, part, body_faces)
        return x, iterations, converged, failures, rounds, contacts

    def _initial_guess(self, problem: StepProblem) -> torch.Tensor:
        """The inertial prediction 2x_t − x_{t−1} or x_t, whichever has the lower potential
        (x_t alone without inertia: the static problem has no prediction)."""
        if not problem.terms.inertia:
            return problem.x_current.clone()
        candidates = [2.0 * problem.x_current - problem.x_previous, problem.x_current.clone()]
        with torch.no_grad():
            energies = [float(incremental_potential(c, problem)) for c in candidates]
        return candidates[int(np.argmin(energies))]

    def energy_and_gradient(self, x: torch.Tensor, problem: StepProblem) -> tuple[torch.Tensor, torch.Tensor]:
        """E(x) (0-d) and ∇E (1, V, 3) of the problem's potential."""
        x = x.detach().requires_grad_(True)
        energy = incremental_potential(x, problem)[0]
        (gradient,) = torch.autograd.grad(energy, x)
        return energy.detach(), gradient

    def residual(self, gradient: torch.Tensor) -> float:
        """Residual acceleration (m/s²) of a gradient (1, V, 3): see the module docstring."""
        return float((torch.linalg.norm(gradient[0], dim=-1) / self._residual_masses).max())

    def _newton(self, x: torch.Tensor, problem: StepProblem, tolerance: float
                ) -> tuple[torch.Tensor, int, bool, int]:
        system = _GarmentSystem(self, problem)
        result = newton_minimise(system, x, tolerance, self.config)
        self._factorisations[0] += system.factorisations[0]
        self._factorisations[1] += system.factorisations[1]
        return result

    def newton_matrix(self, x: torch.Tensor, problem: StepProblem, exact: bool) -> sparse.csc_matrix:
        """The Newton matrix at x (1, V, 3): M/Δt² (the energy's own, or the regulariser without
        inertia) + element blocks (membrane exact or projected) + layer blocks (3V × 3V, float64)."""
        inertia_diagonal = (self.masses[0] / problem.dt ** 2).double().repeat_interleave(3).numpy()
        membrane, bending, collision = element_hessians(x, problem, self._active_faces, self._active_hinges,
                                                        project_membrane=not exact)
        matrix = self._pattern.assemble(membrane, bending, collision, inertia_diagonal)
        if problem.terms.separation and problem.layers:
            entries = [layer.hessian_entries(x) for layer in problem.layers]
            rows, cols, values = (np.concatenate(parts) for parts in zip(*entries))
            matrix = matrix + sparse.csc_matrix((values, (rows, cols)), shape=matrix.shape)
        return matrix

    def accurate_energy(self, x: torch.Tensor, problem: StepProblem) -> float:
        """E(x) evaluated in float64 (line searches compare these)."""
        with torch.no_grad():
            return float(self.potential(x, problem, accurate=True))

    def potential(self, x: torch.Tensor, problem: StepProblem, accurate: bool = False) -> torch.Tensor:
        """E(x) (0-d) for x (1, V, 3); `accurate` evaluates it in float64."""
        if accurate:
            return incremental_potential(x.double(), self._double_problem(problem))[0]
        return incremental_potential(x, problem)[0]

    def _double_problem(self, problem: StepProblem) -> StepProblem:
        if problem.x_current.dtype == torch.float64:
            return problem
        return replace(problem, topology=self._topology64, params=self.params.to(torch.float64),
                       x_current=problem.x_current.double(), x_previous=problem.x_previous.double(),
                       masses=problem.masses.double(), contact_points=problem.contact_points.double(),
                       contact_normals=problem.contact_normals.double(),
                       friction=None if problem.friction is None else problem.friction.to(torch.float64))

    def _lbfgs(self, x: torch.Tensor, problem: StepProblem, tolerance: float
               ) -> tuple[torch.Tensor, int, bool, int]:
        config = self.config
        scale = (torch.sqrt(self.masses[0]) / problem.dt)[None, :, None]
        z = (x.detach() * scale).requires_grad_(True)
        optimiser = torch.optim.LBFGS([z], lr=1.0, max_iter=10, history_size=20, tolerance_grad=0.0,
                                      tolerance_change=0.0, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            optimiser.zero_grad()
            energy = incremental_potential(z / scale, problem)[0]
            energy.backward()
            return energy

        used = 0
        while used < config.max_iterations:
            _, gradient = self.energy_and_gradient(z.detach() / scale, problem)
            if self.residual(gradient) <= tolerance:
                return (z / scale).detach(), used, True, 0
            optimiser.param_groups[0]["max_iter"] = min(10, config.max_iterations - used)
            optimiser.step(closure)
            used += optimiser.param_groups[0]["max_iter"]
        x = (z / scale).detach()
        _, gradient = self.energy_and_gradient(x, problem)
        return x, used, self.residual(gradient) <= tolerance, 0


class _GarmentSystem:
    """One garment's problem as seen by newton_minimise."""

    def __init__(self, solver: ClothSolver, problem: StepProblem) -> None:
        self.solver, self.problem = solver, problem
        self.factorisations = [0, 0]

    def energy_and_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.solver.energy_and_gradient(x, self.problem)

    def residual(self, gradient: torch.Tensor) -> float:
        return self.solver.residual(gradient)

    def matrix(self, x: torch.Tensor, exact: bool) -> sparse.csc_matrix:
        return self.solver.newton_matrix(x, self.problem, exact)

    def accurate_energy(self, x: torch.Tensor) -> float:
        return self.solver.accurate_energy(x, self.problem)


def newton_minimise(system, x: torch.Tensor, tolerance: float, config: SolverConfig
                    ) -> tuple[torch.Tensor, int, bool, int]:
    """Newton with line search on `system` (energy_and_gradient(x), residual(gradient),
    matrix(x, exact) -> csc, accurate_energy(x), factorisations [all, projected]) from x (1, V, 3)
    until residual ≤ tolerance or config.max_iterations. A factorisation is reused while each
    step still shrinks the residual below config.refactor_ratio × the previous one (modified
    Newton) and refreshed otherwise; an exact-membrane matrix is used only when its factorisation
    shows it positive definite. A failed line search on a reused or exact factorisation retries
    with a fresh projected one before it counts as a failure.
    Returns (x, iterations, converged, line-search failures)."""
    failures, factor, last_residual = 0, None, np.inf
    force_projected = config.hessian == "projected"
    exact = False
    for iteration in range(config.max_iterations):
        energy, gradient = system.energy_and_gradient(x)
        residual = system.residual(gradient)
        if residual <= tolerance:
            return x, iteration, True, failures
        fresh = factor is None or residual > config.refactor_ratio * last_residual
        if fresh:
            factor, exact = _factorise(system, x, not force_projected, config.linear_solver)
        last_residual = residual
        direction = -factor.solve(gradient[0].double().reshape(-1).numpy())
        direction_t = torch.as_tensor(direction, dtype=x.dtype).reshape(1, -1, 3)
        candidate = _line_search(system, x, direction_t, float((gradient * direction_t).sum()))
        if candidate is None:
            if not fresh or exact:
                factor, force_projected = None, True
                continue
            failures += 1
            return x, iteration + 1, False, failures
        force_projected = config.hessian == "projected"
        x = candidate
    _, gradient = system.energy_and_gradient(x)
    return x, config.max_iterations, system.residual(gradient) <= tolerance, failures


def _factorise(system, x: torch.Tensor, exact: bool, linear_solver: str = "auto"):
    """Factors of the system's Newton matrix at x (an object with solve(rhs) -> solution) and
    whether its membrane blocks are exact (kept only when the matrix is positive definite)."""
    matrix = system.matrix(x, exact)
    system.factorisations[0] += 1
    if not exact:
        system.factorisations[1] += 1
    factor = positive_definite_factor(matrix, linear_solver)
    if factor is not None:
        return factor, exact
    if exact:
        return _factorise(system, x, False, linear_solver)
    # the projected matrix is M/Δt² + PSD blocks; should rounding still break Cholesky, LU solves it
    return _superlu(matrix), False


def positive_definite_factor(matrix: sparse.csc_matrix, linear_solver: str = "auto"):
    """Factors of a symmetric matrix (n × n CSC, float64) with solve(rhs (n,)) -> (n,), or None
    when the matrix is not positive definite. linear_solver as SolverConfig.linear_solver."""
    if linear_solver == "cholmod" or (linear_solver == "auto" and cholespy is not None):
        return _CholmodFactor.of(matrix)
    factor = _superlu(matrix)
    return factor if _positive_definite(factor) else None


def _superlu(matrix: sparse.csc_matrix):
    """SuperLU factors in symmetric mode (diagonal pivots, so U's diagonal carries the inertia)."""
    return splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


class _CholmodFactor:
    """Sparse Cholesky factor L Lᵀ of a symmetric positive definite matrix by CHOLMOD (cholespy)."""

    def __init__(self, solver) -> None:
        self._solver = solver

    @classmethod
    def of(cls, matrix: sparse.csc_matrix) -> "_CholmodFactor | None":
        """The factor, or None when CHOLMOD finds the matrix not positive definite."""
        matrix = matrix.tocsc()
        with _cholmod_messages():
            try:
                solver = cholespy.CholeskySolverD(matrix.shape[0], matrix.indptr.astype(np.int32),
                                                  matrix.indices.astype(np.int32),
                                                  np.ascontiguousarray(matrix.data, dtype=np.float64),
                                                  cholespy.MatrixType.CSC)
            except ValueError:  # cholespy's "Matrix is not positive definite!"
                return None
        return cls(solver)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        rhs = np.ascontiguousarray(rhs, dtype=np.float64)
        solution = np.empty_like(rhs)
        self._solver.solve(rhs, solution)
        return solution


_EXPECTED_CHOLMOD_MESSAGE = "CHOLMOD warning: not positive definite"
_C_LIBRARY = ctypes.CDLL(None)


@contextmanager
def _cholmod_messages():
    """Capture what CHOLMOD prints from C to stdout while factorising: its "not positive definite"
    warning is the expected outcome of a definiteness test and is dropped; anything else (other
    CHOLMOD messages, other threads' output) is written back to stdout afterwards. Redirects file
    descriptor 1 for the duration (process-wide)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 1)
        try:
            yield
        finally:
            _C_LIBRARY.fflush(None)  # C stdio buffers the message when stdout is not a terminal
            os.dup2(saved, 1)
            os.close(saved)
            capture.seek(0)
            text = capture.read().decode(errors="replace")
    kept = [line for line in text.splitlines(keepends=True) if not line.startswith(_EXPECTED_CHOLMOD_MESSAGE)]
    if "".join(kept).strip():
        sys.stdout.write("".join(kept))
        sys.stdout.flush()


def _line_search(system, x: torch.Tensor, direction: torch.Tensor, slope: float) -> torch.Tensor | None:
    """Backtracking Armijo search along a descent direction (None when none is found).

    Energies are compared in float64 even in float32 mode: near the minimiser the decrease
    per step is far below float32 resolution of the total energy, and float32 comparisons
    stall the iteration.
    """
    if not slope < 0:
        return None
    start, direction64 = x.double(), direction.double()
    energy = system.accurate_energy(start)
    step = 1.0
    for _ in range(40):
        candidate = start + step * direction64
        value = system.accurate_energy(candidate)
        if np.isfinite(value) and value <= energy + 1e-4 * step * slope:
            return candidate.to(x.dtype)
        step *= 0.5
    return None


def _positive_definite(factor) -> bool:
    """Whether a symmetric-mode SuperLU factorisation (P A Pᵀ = L U with diagonal pivots) is of a
    positive definite matrix: then U = D Lᵀ and, by Sylvester's law of inertia, A is positive
    definite exactly when every pivot (U's diagonal) is > 0."""
    if not np.array_equal(factor.perm_r, factor.perm_c):
        return False
    return bool((factor.U.diagonal() > 0).all())


class HessianPattern:
    """Sparse pattern of the assembled Hessian (3V × 3V), computed once per topology: every
    element block entry has a fixed slot in the CSC data array, so assembly is one scatter-add."""

    def __init__(self, topology: ClothTopology, faces: torch.Tensor, hinges: torch.Tensor) -> None:
        self.size = 3 * topology.vertex_count
        rows, cols = [], []
        for elements in (topology.faces[faces].numpy(), topology.hinges[hinges].numpy()):
            dofs = (3 * elements[:, :, None] + np.arange(3)).reshape(len(elements), 3 * elements.shape[1])
            rows.append(np.repeat(dofs, dofs.shape[1], axis=1).ravel())
            cols.append(np.tile(dofs, (1, dofs.shape[1])).ravel())
        vertex_dofs = (3 * np.arange(topology.vertex_count)[:, None] + np.arange(3)).reshape(-1, 3)
        rows.append(np.repeat(vertex_dofs, 3, axis=1).ravel())
        cols.append(np.tile(vertex_dofs, (1, 3)).ravel())
        self.rows, self.cols = np.concatenate(rows), np.concatenate(cols)
        keys, self._slot = np.unique(self.cols * self.size + self.rows, return_inverse=True)
        self._indices = (keys % self.size).astype(np.int32)
        self._indptr = np.searchsorted(keys // self.size, np.arange(self.size + 1)).astype(np.int32)
        diagonal = np.arange(self.size)
        self._diagonal_slot = np.searchsorted(keys, diagonal * self.size + diagonal)

    def assemble(self, membrane: torch.Tensor, bending: torch.Tensor, collision: torch.Tensor,
                 inertia_diagonal: np.ndarray) -> sparse.csc_matrix:
        values = np.concatenate([membrane.double().reshape(-1).numpy(), bending.double().reshape(-1).numpy(),
                                 collision.double().reshape(-1).numpy()])
        data = np.bincount(self._slot, weights=values, minlength=len(self._indices))
        data[self._diagonal_slot] += inertia_diagonal
        return sparse.csc_matrix((data, self._indices, self._indptr), shape=(self.size, self.size))
