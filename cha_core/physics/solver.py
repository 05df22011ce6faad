"""Reference implicit cloth solver: each frame minimises the incremental potential.

One step from state (x_t, x_{t−1}) to x_{t+1} = argmin_x E(x), E = inertia (Eq. 15) + StVK strain
(Eq. 16) + bending (Eq. 10) + gravity (Eq. 11) + body collision (Eq. 12), the same physics the
network is trained on, solved to a stated tolerance:

    converged  <=>  max_i ‖∇_i E(x)‖ / max(m_i, m̄)  <=  tolerance   (residual acceleration, m/s²)

i.e. the largest per-vertex force imbalance divided by the vertex mass, where vertices lighter
than the mean vertex mass m̄ (slivers, mass-floor vertices) are measured against m̄ instead.
In float32 the residual has a floor set by position resolution times contact stiffness
(about 5e-3 m/s² for the small test scenes near the origin, about 0.5 m/s² for a 4.5k-vertex
T-shirt on the body, whose vertices lie up to 0.8 m from the origin): use float32 only with
tolerances above that floor. Methods:
- "newton": projected Newton (analytic StVK blocks with ∂P/∂F eigenvalues clamped to ≥ 0,
  Gauss–Newton bending blocks, exact collision blocks, assembled with M/Δt² into a sparse SPD
  matrix, factorised by SuperLU in float64 and reused while convergence stays fast) with a
  backtracking Armijo line search;
- "lbfgs": torch.optim.LBFGS with strong-Wolfe line search on mass-scaled coordinates
  z = √m x / Δt (the inertia Hessian becomes the identity).
Contacts are linearised at the start of each contact round and re-found at the solution;
another round runs while some vertex is still inside the body (up to contact_rounds).
Energies, gradients and Hessian blocks use `dtype` (float64 by default for accuracy, float32
for speed); the sparse linear solve and the line-search energy comparisons always run in float64.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.linalg import splu

from cha_core.garments.materials import Material
from cha_core.physics.checks import check_finite
from cha_core.physics.collision import (DEFAULT_COLLISION_MARGIN_M, DEFAULT_COLLISION_STIFFNESS,
                                        body_contacts)
from cha_core.physics.gravity import STANDARD_GRAVITY
from cha_core.physics.parameters import ClothParameters
from cha_core.physics.potential import StepProblem, element_hessians, incremental_potential
from cha_core.physics.topology import ClothTopology

METHODS = ("newton", "lbfgs")
CORRESPONDENCES = ("nearest", "previous")


@dataclass(frozen=True)
class SolverConfig:
    """Solver settings (sweep tolerance, max_iterations, dtype, method for benchmarks).

    tolerance: residual acceleration in m/s² (see module docstring).
    max_iterations: Newton iterations (or L-BFGS iterations) per contact round.
    correspondence: "nearest" (search the closest body face every contact round) or "previous"
        (keep each vertex's body face from the previous frame and only move the closest point
        on it; the first step, with no previous faces, searches).
    contact_rounds: contact linearisations per frame (≥ 1).
    refactor_ratio: Newton reuses the Hessian factorisation while each step shrinks the residual
        below this fraction of the previous one (0 refactors every iteration: plain Newton).
    """

    method: str = "newton"
    tolerance: float = 1e-2
    max_iterations: int = 100
    dtype: torch.dtype = torch.float64
    collision_margin: float = DEFAULT_COLLISION_MARGIN_M
    collision_stiffness: float = DEFAULT_COLLISION_STIFFNESS
    correspondence: str = "nearest"
    contact_rounds: int = 3
    refactor_ratio: float = 0.5
    gravity: tuple[float, float, float] = STANDARD_GRAVITY

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.correspondence not in CORRESPONDENCES:
            raise ValueError(f"correspondence must be one of {CORRESPONDENCES}, got {self.correspondence!r}")
        if not self.tolerance > 0 or self.max_iterations < 1 or self.contact_rounds < 1:
            raise ValueError("tolerance must be > 0, max_iterations and contact_rounds >= 1")
        if not 0.0 <= self.refactor_ratio <= 1.0:
            raise ValueError(f"refactor_ratio must lie in [0, 1], got {self.refactor_ratio}")
        if self.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {self.dtype}")


@dataclass
class ClothState:
    """Garment state: x_current (V, 3) = x_t and x_previous (V, 3) = x_{t−1} (m);
    contact_faces (V,) the body faces assigned in the last step (None before the first)."""

    x_current: torch.Tensor
    x_previous: torch.Tensor
    contact_faces: np.ndarray | None = None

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
    """What one step did: total iterations over all contact rounds, the final residual
    acceleration (m/s²) and gradient ∞-norm (N), the final potential (J), wall time (ms)."""

    iterations: int
    residual: float
    gradient_norm: float
    energy: float
    ms: float
    converged: bool
    contact_rounds: int
    line_search_failures: int = 0
    min_signed_distance: float = field(default=float("nan"))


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
        self._pattern = _HessianPattern(self.topology, self._active_faces, self._active_hinges)

    def step(self, state: ClothState, body_vertices_next: np.ndarray, body_faces: np.ndarray, dt: float
             ) -> tuple[ClothState, StepStats]:
        """Advance one frame against the body at the next frame.

        Args:
            state: ClothState at t (positions (V, 3)).
            body_vertices_next: (N, 3) body vertices at t + dt, m.
            body_faces: (M, 3) body faces (outward winding).
            dt: time step, s (> 0).
        Returns:
            (state at t + dt, StepStats).
        Raises:
            ValueError: non-finite inputs (named), wrong shapes, dt ≤ 0.
        """
        started = time.perf_counter()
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
        use_previous = config.correspondence == "previous" and state.contact_faces is not None
        contact = body_contacts(x_current[0].double().numpy(), body_vertices, body_faces,
                                state.contact_faces if use_previous else None)
        problem = StepProblem(self.topology, self.params, x_current, x_previous, self.masses,
                              torch.as_tensor(contact.point, dtype=dtype)[None],
                              torch.as_tensor(contact.normal, dtype=dtype)[None], float(dt),
                              config.collision_margin, config.collision_stiffness, config.gravity)
        x = self._initial_guess(problem)
        iterations = failures = rounds = 0
        converged = False
        for rounds in range(1, config.contact_rounds + 1):
            minimise = self._newton if config.method == "newton" else self._lbfgs
            x, used, converged, failed = minimise(x, problem)
            iterations += used
            failures += failed
            contact = body_contacts(x[0].detach().double().numpy(), body_vertices, body_faces,
                                    contact.face if config.correspondence == "previous" else None)
            if rounds == config.contact_rounds or contact.signed_distance.min() >= 0.0:
                break
            problem.contact_points = torch.as_tensor(contact.point, dtype=dtype)[None]
            problem.contact_normals = torch.as_tensor(contact.normal, dtype=dtype)[None]
        energy, gradient = self._energy_and_gradient(x, problem)
        residual = self._residual(gradient)
        x_next = x[0].detach()
        if not bool(torch.isfinite(x_next).all()):
            raise FloatingPointError("solver produced non-finite positions")
        stats = StepStats(iterations, residual, float(gradient.abs().max()), float(energy),
                          1e3 * (time.perf_counter() - started), converged and residual <= config.tolerance,
                          rounds, failures, float(contact.signed_distance.min()))
        return ClothState(x_next, x_current[0].detach(), contact.face), stats

    def _initial_guess(self, problem: StepProblem) -> torch.Tensor:
        """The inertial prediction 2x_t − x_{t−1} or x_t, whichever has the lower potential."""
        candidates = [2.0 * problem.x_current - problem.x_previous, problem.x_current.clone()]
        with torch.no_grad():
            energies = [float(incremental_potential(c, problem)) for c in candidates]
        return candidates[int(np.argmin(energies))]

    def _energy_and_gradient(self, x: torch.Tensor, problem: StepProblem) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.detach().requires_grad_(True)
        energy = incremental_potential(x, problem)[0]
        (gradient,) = torch.autograd.grad(energy, x)
        return energy.detach(), gradient

    def _residual(self, gradient: torch.Tensor) -> float:
        return float((torch.linalg.norm(gradient[0], dim=-1) / self._residual_masses).max())

    def _newton(self, x: torch.Tensor, problem: StepProblem) -> tuple[torch.Tensor, int, bool, int]:
        """Projected Newton; the sparse factorisation is reused while each step still at least
        halves the residual (modified Newton), and refreshed otherwise."""
        config = self.config
        inertia_diagonal = (self.masses[0] / problem.dt ** 2).double().repeat_interleave(3).numpy()
        failures, factor, fresh, last_residual = 0, None, False, np.inf
        for iteration in range(config.max_iterations):
            energy, gradient = self._energy_and_gradient(x, problem)
            residual = self._residual(gradient)
            if residual <= config.tolerance:
                return x, iteration, True, failures
            fresh = factor is None or residual > config.refactor_ratio * last_residual
            if fresh:
                membrane, bending, collision = element_hessians(x, problem, self._active_faces,
                                                                self._active_hinges)
                factor = splu(self._pattern.assemble(membrane, bending, collision, inertia_diagonal),
                              permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                              options={"SymmetricMode": True})
            last_residual = residual
            direction = -factor.solve(gradient[0].double().reshape(-1).numpy())
            direction_t = torch.as_tensor(direction, dtype=x.dtype).reshape(1, -1, 3)
            candidate = self._line_search(x, direction_t, float(energy), float((gradient * direction_t).sum()),
                                          problem)
            if candidate is None:
                if not fresh:
                    factor = None
                    continue
                failures += 1
                return x, iteration + 1, False, failures
            x = candidate
        energy, gradient = self._energy_and_gradient(x, problem)
        return x, config.max_iterations, self._residual(gradient) <= config.tolerance, failures

    def _line_search(self, x: torch.Tensor, direction: torch.Tensor, energy: float, slope: float,
                     problem: StepProblem) -> torch.Tensor | None:
        """Backtracking Armijo search along a descent direction (None when none is found).

        Energies are compared in float64 even in float32 mode: near the minimiser the decrease
        per step is far below float32 resolution of the total energy, and float32 comparisons
        stall the iteration.
        """
        if not slope < 0:
            return None
        accurate = self._double_problem(problem)
        start = x.double()
        direction64 = direction.double()
        with torch.no_grad():
            energy = float(incremental_potential(start, accurate)[0])
            step = 1.0
            for _ in range(40):
                candidate = start + step * direction64
                value = float(incremental_potential(candidate, accurate)[0])
                if np.isfinite(value) and value <= energy + 1e-4 * step * slope:
                    return candidate.to(x.dtype)
                step *= 0.5
        return None

    def _double_problem(self, problem: StepProblem) -> StepProblem:
        if problem.x_current.dtype == torch.float64:
            return problem
        return replace(problem, topology=self._topology64, params=self.params.to(torch.float64),
                       x_current=problem.x_current.double(), x_previous=problem.x_previous.double(),
                       masses=problem.masses.double(), contact_points=problem.contact_points.double(),
                       contact_normals=problem.contact_normals.double())

    def _lbfgs(self, x: torch.Tensor, problem: StepProblem) -> tuple[torch.Tensor, int, bool, int]:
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
            _, gradient = self._energy_and_gradient(z.detach() / scale, problem)
            if self._residual(gradient) <= config.tolerance:
                return (z / scale).detach(), used, True, 0
            optimiser.param_groups[0]["max_iter"] = min(10, config.max_iterations - used)
            optimiser.step(closure)
            used += optimiser.param_groups[0]["max_iter"]
        x = (z / scale).detach()
        _, gradient = self._energy_and_gradient(x, problem)
        return x, used, self._residual(gradient) <= config.tolerance, 0


class _HessianPattern:
    """Sparse index pattern of the assembled Hessian (3V × 3V), computed once per topology."""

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

    def assemble(self, membrane: torch.Tensor, bending: torch.Tensor, collision: torch.Tensor,
                 inertia_diagonal: np.ndarray) -> sparse.csc_matrix:
        values = np.concatenate([membrane.double().reshape(-1).numpy(), bending.double().reshape(-1).numpy(),
                                 collision.double().reshape(-1).numpy()])
        matrix = sparse.coo_matrix((values, (self.rows, self.cols)), shape=(self.size, self.size)).tocsc()
        return matrix + sparse.diags(inertia_diagonal, format="csc")
