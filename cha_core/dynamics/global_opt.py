"""Per-frame global optimisation of the predicted garments (CHA Eq. 17–20).

After the network predicts the garments at t + 1 (x̂), each garment is refined by a few
warm-started Gauss–Newton iterations on

    E(x) = w_d ‖x − x̂‖²                                   data: stay near the network output
         + w_s ‖L (x − r)‖²                               E_spat, curvature smoothness (Eq. 18)
         + w_v ‖x − (2x_t − x_{t−1})‖²                    E_temp, velocity smoothness  (Eq. 19)
         + w_a ‖x − (3x_t − 3x_{t−1} + x_{t−2})‖²         E_temp, acceleration smoothness
         + w_sep Σ max(ε_sep − (x_i − p_i)·n_i, 0)²       E_sep, outer stays outside inner (Eq. 20)
         + w_c Σ max(ε_c − (x_i − b_i)·n_i, 0)²           body collision: never into the body

(Eq. 17 is their sum; formulas and units of each term in cha_core.dynamics.global_terms.)
Garments are refined inner layers first, so an outer garment is separated from its already
refined inner garments (one-way coupling, as in cha_core.effects.PlannedStepper).

Usage (the API the dynamics node and `cha bench dynamics` use):

    optimizer = GlobalOptimizer.for_garments(GlobalOptConfig(), avatar.garments, analysis)
    result = optimizer.refine(
        predicted={"tshirt": x_hat, "pants": y_hat},          # (V, 3) network output at t + 1
        history={"tshirt": [x_t, x_t1, x_t2], ...},           # newest first (optional)
        body=BodyFrame(body_vertices_t1, body_faces),         # optional: collision
        reference={"tshirt": skinned_t1, ...})                # optional: E_spat reference
    result.positions["tshirt"]                                # (V, 3) float32

Ablations (Table VI): GlobalOptConfig().without("spatial"), .without("temporal"),
.without("separation"), .without("all") (= the network output unchanged).

Each iteration solves the Gauss–Newton system with a block-Jacobi preconditioned conjugate
gradient (`cg_iterations` steps from zero), then backtracks if the energy rose (E is convex:
a sum of convex quadratics and squared hinges of affine functions). Contact planes are fixed
per frame: the nearest body vertex and its normal (from the BodyFrame's KD-tree), and for
separation a correspondence on the inner garment taken once in the canonical pose
(cha_core.physics.separation.inner_correspondence), i.e. fixed in material space.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from cha_core.config import setting
from cha_core.dynamics.features import BodyFrame
from cha_core.dynamics.global_terms import (PlaneHingeTerm, SpatialTerm, TargetTerm, temporal_targets,
                                            uniform_laplacian)
from cha_core.garments.geometry import adjacency, face_normals
from cha_core.physics.separation import DEFAULT_LAYER_MARGIN_M, inner_correspondence

if TYPE_CHECKING:
    from cha_core.avatar.model import GarmentData
    from cha_core.effects.analysis import AvatarAnalysis

TERMS = ("data", "spatial", "velocity", "acceleration", "separation", "collision")
SWITCHES = ("spatial", "temporal", "separation")
"""Terms that can be switched off one by one (the Table VI ablation); without('all') switches
these and the collision term off and runs no iteration."""


@dataclass(frozen=True)
class GlobalOptConfig:
    """Weights (dimensionless, on squared metres), margins (m) and the iteration budget.

    spatial / temporal / separation / collision: term switches (temporal covers velocity and
    acceleration smoothness). separation_radius_m: outer vertices within this distance of the
    inner garment in the canonical pose get a separation correspondence (used in a frame while the
    vertex stays within this distance of its inner point). collision_weight is 10× the
    separation weight, so where the two conflict the body wins. collision_radius_m:
    vertices farther than this from their nearest body vertex get no collision plane.
    contact_search_every: frames between full KD-tree searches of each vertex's nearest body
    vertex; in between it is tracked from the previous frame by one step over the body mesh's
    1-rings (warm start, valid while the garment moves with the body).
    iterations: Gauss–Newton iterations (0 = return the prediction); cg_iterations: conjugate
    gradient steps per iteration; backtracking: step halvings allowed when the energy rises.
    """

    spatial: bool = setting(True, "spatial smoothness term (Laplacian against the prediction)")
    temporal: bool = setting(True, "temporal terms: velocity and acceleration smoothness")
    separation: bool = setting(True, "layer separation term (outer garment outside the inner one)")
    collision: bool = setting(True, "body collision term (one plane per vertex)")
    data_weight: float = setting(1.0, "weight of staying at the network's prediction (> 0: keeps the system definite)")
    spatial_weight: float = setting(1.0, "weight of the spatial smoothness term")
    velocity_weight: float = setting(0.3, "weight of the velocity smoothness term")
    acceleration_weight: float = setting(0.1, "weight of the acceleration smoothness term")
    separation_weight: float = setting(1e3, "weight of the separation hinge")
    separation_margin_m: float = setting(DEFAULT_LAYER_MARGIN_M, "gap kept between layers, m")
    separation_radius_m: float = setting(0.03, "outer vertices within this of the inner garment (canonical pose) "
                                               "get a separation correspondence, m")
    collision_weight: float = setting(1e4, "weight of the body collision hinge (10x separation: the body wins)")
    collision_margin_m: float = setting(2e-3, "gap kept outside the body, m")
    collision_radius_m: float = setting(0.05, "vertices farther than this from the body get no collision plane, m")
    contact_search_every: int = setting(1, "frames between full KD-tree searches of each vertex's nearest body "
                                           "vertex (tracked over 1-rings in between)")
    iterations: int = setting(2, "Gauss-Newton iterations per frame (0: the prediction passes through)")
    cg_iterations: int = setting(4, "conjugate-gradient steps per Gauss-Newton iteration")
    backtracking: int = setting(4, "step halvings allowed when the energy rises")

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.type in ("bool", bool):
                if not isinstance(value, (bool, np.bool_)):
                    raise ValueError(f"{item.name} must be a bool, got {value!r}")
            elif not (isinstance(value, (int, float, np.number)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{item.name} must be finite and >= 0, got {value!r}")
        if not self.data_weight > 0:
            raise ValueError("data_weight must be > 0 (it keeps the system positive definite)")
        if self.contact_search_every < 1:
            raise ValueError("contact_search_every must be >= 1")
        for name in ("iterations", "cg_iterations", "backtracking", "contact_search_every"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        if self.iterations > 0 and self.cg_iterations < 1:
            raise ValueError("cg_iterations must be >= 1")

    def without(self, *terms: str) -> "GlobalOptConfig":
        """A copy with terms switched off: any of SWITCHES, or 'all' (every term, collision
        included, and zero iterations: the prediction passes through unchanged)."""
        unknown = set(terms) - set(SWITCHES) - {"all"}
        if unknown:
            raise ValueError(f"unknown terms {sorted(unknown)}; use {SWITCHES} or 'all'")
        if "all" in terms:
            return replace(self, spatial=False, temporal=False, separation=False, collision=False, iterations=0)
        return replace(self, **{term: False for term in terms})


@dataclass
class GlobalOptResult:
    """Refined positions (V, 3) float32 by garment, each term's total energy (m² × weight) before
    and after (keys in TERMS; terms that were off are absent), and the wall time in ms."""

    positions: dict[str, np.ndarray]
    energy_before: dict[str, float]
    energy_after: dict[str, float]
    ms: float


@dataclass(frozen=True)
class _Garment:
    """Per-garment constants: faces (F, 3), Laplacian L and Lᵀ (V, V), diag(LᵀL) (V,)."""

    faces: np.ndarray
    laplacian: object
    laplacian_t: object
    normal_diagonal: np.ndarray


@dataclass(frozen=True)
class _Layer:
    """Separation of outer from inner: outer vertex rows (K,), inner face (K,), barycentrics (K, 3)."""

    outer: str
    inner: str
    rows: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray


def _check_positions(name: str, value, count: int) -> np.ndarray:
    array = np.asarray(value, np.float32)
    if array.shape != (count, 3):
        raise ValueError(f"{name} must have shape ({count}, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _layer_correspondence(outer: str, inner: str, outer_rest: np.ndarray, inner_rest: np.ndarray,
                          inner_faces: np.ndarray, radius: float) -> _Layer:
    """Outer rest vertices that lie over the inner rest surface (within `radius`, offset mostly
    along the face normal, i.e. not beside its boundary) and their inner face + barycentrics."""
    face, bary = inner_correspondence(outer_rest, inner_rest, inner_faces)
    corners = inner_rest[inner_faces[face]]
    closest = np.einsum("pk,pkj->pj", bary, corners)
    offset = outer_rest - closest
    distance = np.linalg.norm(offset, axis=1)
    normal = face_normals(inner_rest, inner_faces)[face]
    along = np.abs(np.einsum("ij,ij->i", offset, normal))
    over = (distance < radius) & ((along >= 0.7 * distance) | (distance < 1e-4))
    rows = np.flatnonzero(over)
    return _Layer(outer, inner, rows, face[rows], bary[rows].astype(np.float32))


def _order(names: Sequence[str], layers: Sequence[tuple[str, str]]) -> list[str]:
    """Names with every inner garment before its outer ones (raises on a cycle)."""
    remaining, ordered = list(names), []
    while remaining:
        ready = [n for n in remaining if not any(o == n and i in remaining for o, i in layers)]
        if not ready:
            raise ValueError(f"layer pairs {list(layers)} contain a cycle")
        ordered += ready
        remaining = [n for n in remaining if n not in ready]
    return ordered


class GlobalOptimizer:
    """Refines predicted garment positions frame by frame (see the module docstring).

    Args:
        config: weights, switches and budget.
        meshes: {name: (rest_vertices (V, 3), faces (F, 3))} of every garment, canonical pose.
        layers: (outer, inner) name pairs that get E_sep (inner garments are refined first).
    """

    def __init__(self, config: GlobalOptConfig, meshes: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 layers: Sequence[tuple[str, str]] = ()):
        config.validate()
        self.config = config
        self._garments: dict[str, _Garment] = {}
        rests = {}
        for name, (rest, faces) in meshes.items():
            rest = np.asarray(rest, np.float64)
            faces = np.asarray(faces, np.int64)
            if rest.ndim != 2 or rest.shape[1] != 3 or not np.all(np.isfinite(rest)):
                raise ValueError(f"garment {name!r}: rest vertices must be finite (V, 3), got {rest.shape}")
            if faces.ndim != 2 or faces.shape[1] != 3 or faces.min(initial=0) < 0 or faces.max(initial=0) >= len(rest):
                raise ValueError(f"garment {name!r}: faces must be (F, 3) indices into {len(rest)} vertices")
            laplacian = uniform_laplacian(len(rest), faces)
            self._garments[name] = _Garment(faces, laplacian, laplacian.T.tocsr(),
                                            np.asarray(laplacian.multiply(laplacian).sum(axis=0)).ravel())
            rests[name] = rest
        for outer, inner in layers:
            if outer not in meshes or inner not in meshes or outer == inner:
                raise ValueError(f"layer pair ({outer!r}, {inner!r}) must name two different garments")
        self.order = _order(list(meshes), layers)
        self._nearest: dict[str, tuple[np.ndarray, int]] = {}  # warm start: body vertex per garment vertex, age
        self._body_rings: tuple[np.ndarray, np.ndarray] | None = None  # (body faces, (N, K) 1-ring table)
        self._layers = [_layer_correspondence(outer, inner, rests[outer], rests[inner],
                                              self._garments[inner].faces, config.separation_radius_m)
                        for outer, inner in layers]

    @classmethod
    def for_garments(cls, config: GlobalOptConfig, garments: Sequence["GarmentData"],
                     analysis: "AvatarAnalysis | None" = None) -> "GlobalOptimizer":
        """From an avatar's garments; layer pairs are the overlapping (outer, inner) pairs of
        analyze_avatar()'s analysis (none without an analysis)."""
        layers = [(o.outer, o.inner) for o in analysis.overlaps if o.overlaps] if analysis is not None else []
        return cls(config, {g.name: (g.mesh.vertices, g.mesh.faces) for g in garments}, layers)

    def reset(self) -> None:
        """Forget the warm-started contacts (after a restart or a jump of the body)."""
        self._nearest.clear()

    @property
    def layers(self) -> list[tuple[str, str]]:
        return [(layer.outer, layer.inner) for layer in self._layers]

    def separation_vertices(self, outer: str, inner: str) -> np.ndarray:
        """Rows of `outer` that carry a separation correspondence to `inner` (K,)."""
        for layer in self._layers:
            if (layer.outer, layer.inner) == (outer, inner):
                return layer.rows.copy()
        raise ValueError(f"no layer pair ({outer!r}, {inner!r}); pairs are {self.layers}")

    def refine(self, predicted: Mapping[str, np.ndarray],
               history: Mapping[str, Sequence[np.ndarray]] | None = None,
               body: BodyFrame | None = None,
               reference: Mapping[str, np.ndarray] | None = None,
               separation: Mapping[str, Sequence[str]] | None = None,
               fixed: Mapping[str, np.ndarray] | None = None) -> GlobalOptResult:
        """Refine one frame.

        Args:
            predicted: {name: (V, 3)} network positions at t + 1 of the garments to refine.
            history: {name: [x_t, x_{t−1}, x_{t−2}]} earlier positions (newest first, uniform Δt);
                with fewer than two (three) entries the velocity (acceleration) term is left out.
            body: the body at t + 1 (a cha_core.dynamics.BodyFrame), or None (no collision term).
            reference: {name: (V, 3)} E_spat reference (e.g. the garment skinned at t + 1);
                default: the prediction itself.
            separation: {outer: [inner, ...]} pairs active this frame (the effects planner's
                separation_from); default: every constructor layer pair.
            fixed: {name: (V, 3)} positions of garments not refined that may serve as inner layers.
        Returns:
            GlobalOptResult; garments not in `predicted` are absent from its positions.
        """
        started = time.perf_counter()
        history, reference, fixed = history or {}, reference or {}, dict(fixed or {})
        unknown = (set(predicted) | set(history) | set(reference) | set(fixed)) - set(self._garments)
        if unknown:
            raise ValueError(f"unknown garments {sorted(unknown)}; garments are {sorted(self._garments)}")
        if separation is None:
            separation = {}
            for layer in self._layers:
                separation.setdefault(layer.outer, []).append(layer.inner)
        inputs = {name: _check_positions(f"predicted[{name!r}]", value, len(self._garments[name].normal_diagonal))
                  for name, value in predicted.items()}
        for name, value in list(fixed.items()):
            fixed[name] = _check_positions(f"fixed[{name!r}]", value, len(self._garments[name].normal_diagonal))
        done: dict[str, np.ndarray] = {}
        before: dict[str, float] = {}
        after: dict[str, float] = {}
        for name in self.order:
            if name not in inputs:
                continue
            count = len(inputs[name])
            past = [_check_positions(f"history[{name!r}][{i}]", value, count)
                    for i, value in enumerate(history.get(name, ()))]
            spatial_reference = (inputs[name] if reference.get(name) is None else
                                 _check_positions(f"reference[{name!r}]", reference[name], count))
            terms = self._terms(name, inputs[name], past, body, spatial_reference, separation.get(name, ()),
                                {**fixed, **done})
            done[name] = self._minimise(inputs[name], terms, before, after)
        return GlobalOptResult(done, before, after, 1e3 * (time.perf_counter() - started))

    def _terms(self, name: str, prediction: np.ndarray, past: list[np.ndarray], body: BodyFrame | None,
               spatial_reference: np.ndarray, inner_names: Sequence[str], inner_positions: Mapping[str, np.ndarray]
               ) -> dict[str, object]:
        config, garment = self.config, self._garments[name]
        terms: dict[str, object] = {"data": TargetTerm(prediction, config.data_weight)}
        if config.spatial and config.spatial_weight > 0:
            terms["spatial"] = SpatialTerm(garment.laplacian, garment.laplacian_t, garment.normal_diagonal,
                                           spatial_reference, config.spatial_weight)
        if config.temporal:
            velocity, acceleration = temporal_targets(past)
            if velocity is not None and config.velocity_weight > 0:
                terms["velocity"] = TargetTerm(velocity, config.velocity_weight)
            if acceleration is not None and config.acceleration_weight > 0:
                terms["acceleration"] = TargetTerm(acceleration, config.acceleration_weight)
        if config.separation and config.separation_weight > 0:
            planes = [self._separation_planes(layer, prediction, inner_positions[layer.inner]) for layer in self._layers
                      if layer.outer == name and layer.inner in inner_names and layer.inner in inner_positions
                      and len(layer.rows)]
            planes = [plane for plane in planes if len(plane[0])]
            if planes:
                rows, points, normals = (np.concatenate(parts) for parts in zip(*planes))
                rows, first = np.unique(rows, return_index=True)  # one plane per vertex: the first inner layer
                terms["separation"] = PlaneHingeTerm(rows, points[first], normals[first],
                                                     config.separation_margin_m, config.separation_weight)
        if config.collision and body is not None and config.collision_weight > 0:
            distance, nearest = self._nearest_body_vertices(name, prediction, body)
            rows = np.flatnonzero(distance < config.collision_radius_m)
            terms["collision"] = PlaneHingeTerm(rows, body.vertices[nearest[rows]], body.normals[nearest[rows]],
                                                config.collision_margin_m, config.collision_weight)
        return terms

    def _nearest_body_vertices(self, name: str, points: np.ndarray, body: BodyFrame) -> tuple[np.ndarray, np.ndarray]:
        """Distance (V,) and index (V,) of each point's nearest body vertex: a KD-tree search every
        contact_search_every frames, otherwise one descent step over the body's 1-rings."""
        previous, age = self._nearest.get(name, (None, 0))
        faces = getattr(getattr(body, "surface", None), "faces", None)
        rings = self._rings(faces, len(body.vertices)) if faces is not None else None
        if (previous is None or rings is None or len(previous) != len(points) or age + 1 >= self.config.contact_search_every
                or previous.max() >= len(body.vertices)):
            distance, nearest = body.tree.query(points)
            self._nearest[name] = (nearest, 0)
            return distance, nearest
        candidates = rings[previous]
        offsets = body.vertices[candidates].astype(np.float32) - points[:, None, :]
        squared = np.einsum("vkj,vkj->vk", offsets, offsets)
        best = squared.argmin(1)
        rows = np.arange(len(points))
        nearest = candidates[rows, best]
        self._nearest[name] = (nearest, age + 1)
        return np.sqrt(squared[rows, best]), nearest

    def _rings(self, faces: np.ndarray, vertex_count: int) -> np.ndarray:
        """(N, K) table of each body vertex and its 1-ring (padded with the vertex itself), cached per body."""
        if self._body_rings is not None and self._body_rings[0] is faces:
            return self._body_rings[1]
        neighbours = adjacency(vertex_count, np.asarray(faces, np.int64)).tolil().rows
        width = 1 + max((len(ring) for ring in neighbours), default=0)
        table = np.repeat(np.arange(vertex_count)[:, None], width, axis=1)
        for vertex, ring in enumerate(neighbours):
            table[vertex, 1:1 + len(ring)] = ring
        self._body_rings = (faces, table)
        return table

    def _separation_planes(self, layer: _Layer, outer: np.ndarray, inner: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planes of the layer's correspondences that are still local this frame: the outer
        vertex within separation_radius_m of its inner point (a garment that slid far from its
        canonical correspondence gets no plane rather than a wrong one) and a non-collapsed face."""
        corners = inner[self._garments[layer.inner].faces[layer.face]]
        points = np.einsum("pk,pkj->pj", layer.barycentric, corners)
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        near = np.linalg.norm(outer[layer.rows] - points, axis=1) < self.config.separation_radius_m
        valid = near & (length[:, 0] > 1e-12)
        return layer.rows[valid], points[valid], normal[valid] / length[valid]

    def _minimise(self, start: np.ndarray, terms: dict[str, object], before: dict[str, float],
                  after: dict[str, float]) -> np.ndarray:
        targets = [term for term in terms.values() if isinstance(term, TargetTerm)]
        hinges = [term for term in terms.values() if isinstance(term, PlaneHingeTerm)]
        quadratic = [TargetTerm.merged(targets)] + ([terms["spatial"]] if "spatial" in terms else [])
        working = quadratic + hinges
        isotropic = sum(term.diagonal() for term in quadratic)

        def total(x):
            return sum(term.energy(x) for term in working)

        x = start.copy()
        for key, term in terms.items():
            before[key] = before.get(key, 0.0) + term.energy(x)
        energy = total(x)
        for _ in range(self.config.iterations):
            gradient = sum(term.gradient(x) for term in working)
            step = self._conjugate_gradient(x, working, hinges, isotropic, -gradient)
            for _ in range(self.config.backtracking + 1):
                candidate = x + step
                candidate_energy = total(candidate)
                if candidate_energy <= energy:
                    x, energy = candidate, candidate_energy
                    break
                step = 0.5 * step
            else:
                break
        for key, term in terms.items():
            after[key] = after.get(key, 0.0) + term.energy(x)
        return x.astype(np.float32)

    def _conjugate_gradient(self, x: np.ndarray, working: list, hinges: list[PlaneHingeTerm],
                            isotropic: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Approximately solve H δ = rhs (H = Σ Gauss–Newton Hessians at x), block-Jacobi
        preconditioned: 1/d_i on plain vertices, an explicit 3×3 inverse where a hinge is active."""
        inverse_isotropic = (1.0 / isotropic)[:, None]
        rows, blocks = [], []
        for term in hinges:
            term_rows, term_blocks = term.blocks(x)
            rows.append(term_rows)
            blocks.append(term_blocks)
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        active, slot = np.unique(rows, return_inverse=True)
        active_blocks = isotropic[active, None, None] * np.eye(3, dtype=np.float32)
        if len(rows):
            np.add.at(active_blocks, slot, np.concatenate(blocks))
        active_inverse = np.linalg.inv(active_blocks).astype(np.float32)

        def precondition(r):
            z = r * inverse_isotropic
            z[active] = np.einsum("vij,vj->vi", active_inverse, r[active])
            return z

        operators = [term.hessian(x) for term in working]
        delta = np.zeros_like(rhs)
        residual = rhs.astype(np.float32)
        direction = precondition(residual)
        rz = float(np.einsum("ij,ij->", residual, direction))
        for _ in range(self.config.cg_iterations):
            if rz <= 1e-30:
                break
            product = sum(apply(direction) for apply in operators)
            curvature = float(np.einsum("ij,ij->", direction, product))
            if curvature <= 1e-30:
                break
            alpha = rz / curvature
            delta += alpha * direction
            residual -= alpha * product
            z = precondition(residual)
            rz_next = float(np.einsum("ij,ij->", residual, z))
            direction = z + (rz_next / rz) * direction
            rz = rz_next
        return delta
