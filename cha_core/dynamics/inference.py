"""Inference API of the trained dynamics network (for the dynamics node).

    dynamics = ClothDynamics()                           # the shipped weights/dynamics.pt
    state = dynamics.start(rest_vertices, material, positions, body_vertices, body_faces, dt=1/30,
                           previous_positions=skinned_previous)   # optional initial velocity
    for body_next in frames:
        positions = dynamics.step(state, body_next)     # (V, 3) float32, m

A GarmentState keeps the garment's last two positions, the body's previous vertices (for body
velocities) and the KNN graphs between rebuilds (every `rebuild_every` frames, on the current
positions). Several garments on one body share one prepared body per frame: pass
`dynamics.prepare_body(body_next, body_faces)` instead of the array (normals and KD-tree once).
`start` moves vertices that lie inside the body (or closer than the clearance) out of it; each
step ends with a Projection: strain limiting on the rest KNN graph (graph.StrainLimiter, one
local–global pass with a factorised global step: an inference-time guard, the shipped network was
trained without it) and the collision projection the network was trained with
(graph.push_out_of_body); Projection.off() gives the raw network. The network runs traced and
frozen (model.TracedNet) in float32 under torch.inference_mode.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from cha_core.config import config_from_dict
from cha_core.dynamics.features import (BodyFrame, BodySurface, FeatureConfig, FrameInputs, GarmentGraph, GraphCache,
                                        concatenate_inputs, frame_inputs)
from cha_core.dynamics.graph import StrainLimiter, push_out_of_body, tether_to_anchor, without_inward_motion
from cha_core.dynamics.model import ClothDynamicsNet, ModelConfig, TracedNet, integrate
from cha_core.dynamics.sequences import START_CLEARANCE_M, clear_of_body
from cha_core.garments import Material
from cha_core.physics import body_contacts

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "dynamics.pt"
DEFAULT_PROJECTION_CLEARANCE_M = 2e-3
DEFAULT_TETHER_SLACK_M = 0.03


@dataclass(frozen=True)
class Projection:
    """What ends every step, in training rollouts and at inference.

    With strain limiting on (strain_limit_iterations > 0 local–global passes of graph.StrainLimiter,
    edges at most 1 + strain_limit times their rest length, strain_anchor: the weight of staying at
    the network's prediction): the collision projection to `clearance` m, strain limiting, in which a
    vertex within contact_margin m of the body may not move further into it
    (graph.without_inward_motion), then the collision projection again. Without it: the collision
    projection alone (clearance 0: off), as in training rollouts.

    First of all, with tether_slack > 0 and an anchor given (the skinned garment of the frame), the
    long-range attachment of real-time cloth (graph.tether_to_anchor): no vertex ends farther from
    its skinned position than tether_slack m plus its gap to the body at the start, so loose parts
    keep room to swing while the garment as a whole cannot slide off the body. The network, trained
    on a frictionless body, lets garments creep down and lag a turning body by centimetres per
    second (docs/dynamics.md); the tether bounds that creep and does nothing while the garment
    stays within reach.
    """

    clearance: float = DEFAULT_PROJECTION_CLEARANCE_M
    strain_limit: float = 0.1
    strain_limit_iterations: int = 1
    strain_anchor: float = 0.1
    contact_margin: float = 0.01
    tether_slack: float = DEFAULT_TETHER_SLACK_M

    @classmethod
    def off(cls) -> "Projection":
        """No tether, no strain limiting, no collision projection: the network's own prediction."""
        return cls(0.0, 0.1, 0, tether_slack=0.0)

    def validate(self) -> None:
        if not (self.clearance >= 0 and self.strain_limit > 0 and self.strain_limit_iterations >= 0
                and self.strain_anchor > 0 and self.contact_margin >= 0 and self.tether_slack >= 0):
            raise ValueError("need clearance >= 0, strain_limit > 0, strain_limit_iterations >= 0, "
                             f"strain_anchor > 0, contact_margin >= 0, tether_slack >= 0: {self}")

    def limiter(self, rest_vertices: np.ndarray, k: int) -> StrainLimiter:
        """The StrainLimiter of a garment's rest vertices (V, 3) for this projection."""
        return StrainLimiter.build(rest_vertices, k, self.strain_anchor)

    def apply(self, x_next: np.ndarray, limiter: StrainLimiter, proximity, body_vertices: np.ndarray,
              anchor: np.ndarray | None = None, tether_radius: np.ndarray | None = None) -> np.ndarray:
        """x_next (V, 3) after the tether (where anchor (V, 3) and tether_radius (V,) m are given),
        strain limiting and collision projection (new array)."""
        if self.tether_slack > 0 and anchor is not None and tether_radius is not None:
            x_next = tether_to_anchor(x_next, np.asarray(anchor, x_next.dtype), tether_radius)
        if self.strain_limit_iterations > 0:
            if self.clearance > 0:
                pushed = push_out_of_body(x_next, proximity, body_vertices, self.clearance)
                limited = limiter.apply(pushed, self.strain_limit, self.strain_limit_iterations)
                x_next = without_inward_motion(limited, pushed, proximity, body_vertices, self.contact_margin)
            else:
                x_next = limiter.apply(x_next, self.strain_limit, self.strain_limit_iterations)
        if self.clearance > 0:
            x_next = push_out_of_body(x_next, proximity, body_vertices, self.clearance)
        return x_next


@dataclass
class GarmentState:
    """One garment's state: x_current = x_t, x_previous = x_{t−1} (V, 3) float32 m; body_vertices (N, 3)
    of the body at t; body_faces (M, 3) with their prepared BodySurface; dt s; frame count; graph cache;
    tether_radius (V,) m: how far each vertex may end from its skinned position (Projection)."""

    graph: GarmentGraph
    x_current: np.ndarray
    x_previous: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    body_surface: BodySurface
    limiter: StrainLimiter
    dt: float
    frame: int = 0
    cache: GraphCache | None = None
    tether_radius: np.ndarray | None = None
    last_timing: dict[str, float] = field(default_factory=dict)  # seconds of the last step, by part


class ClothDynamics:
    """Steps garments with a trained ClothDynamicsNet.

    Args:
        checkpoint: path of a `cha train dynamics` checkpoint, or its loaded dict (default: the
            shipped cha_core/dynamics/weights/dynamics.pt).
        rebuild_every: override of the KNN rebuild interval (frames) from the checkpoint.
        projection: what ends every step (default Projection(): the collision projection the
            network was trained with, strain limiting, the collision projection again;
            Projection.off(): raw network).
        traced: run the network traced and frozen (model.TracedNet: the eager results to 1e-5,
            15 % faster); False: the eager module.
        garment_threads: garments `step_garments` advances at once, each on its own thread (torch,
            numpy and the KD-tree release the GIL in their kernels; with one torch thread each, two
            garments use two cores). 1: one after the other.
    """

    def __init__(self, checkpoint: str | Path | dict = DEFAULT_CHECKPOINT, rebuild_every: int | None = None,
                 projection: Projection | None = None, traced: bool = True, garment_threads: int = 1):
        state = checkpoint if isinstance(checkpoint, dict) else torch.load(
            Path(checkpoint), map_location="cpu", weights_only=False)
        model = ClothDynamicsNet(config_from_dict(ModelConfig, state["model_config"]))
        model.load_state_dict(state["model"])
        features = FeatureConfig(**state["feature_config"])
        self._setup(model, features if rebuild_every is None else replace(features, rebuild_every=rebuild_every),
                    "both" if state.get("stage", "fine") == "fine" else "coarse", projection or Projection(), traced,
                    garment_threads)
        self.provenance = {key: state[key] for key in ("command", "recipe", "held_out", "step", "seconds")
                           if key in state}

    @classmethod
    def from_model(cls, model: ClothDynamicsNet, feature_config: FeatureConfig, levels: str = "both",
                   projection: Projection | None = None, traced: bool = False, garment_threads: int = 1
                   ) -> "ClothDynamics":
        """Wrap an in-memory model (tests, evaluation during training); eager by default, since a
        traced network keeps the weights it was traced with."""
        dynamics = cls.__new__(cls)
        dynamics._setup(model, feature_config, levels, projection or Projection(), traced, garment_threads)
        dynamics.provenance = {}
        return dynamics

    def _setup(self, model: ClothDynamicsNet, feature_config: FeatureConfig, levels: str,
               projection: Projection, traced: bool, garment_threads: int) -> None:
        feature_config.validate()
        projection.validate()
        if garment_threads < 1:
            raise ValueError(f"garment_threads must be >= 1, got {garment_threads}")
        self.model = model.float().eval()
        self._traced = TracedNet(self.model, levels) if traced else None
        self.feature_config = feature_config
        self.levels = levels
        self.projection = projection
        self._surface: BodySurface | None = None
        self.garment_threads = garment_threads
        self._pool = ThreadPoolExecutor(garment_threads, "garment") if garment_threads > 1 else None

    def body_surface(self, body_faces: np.ndarray, vertex_count: int) -> BodySurface:
        """The prepared BodySurface of these faces (kept while the same body is used)."""
        faces = np.asarray(body_faces, np.int64)
        surface = self._surface
        if surface is None or surface.vertex_count != vertex_count or not np.array_equal(surface.faces, faces):
            surface = self._surface = BodySurface(faces, vertex_count)
        return surface

    def prepare_body(self, body_vertices: np.ndarray, body_faces: np.ndarray) -> BodyFrame:
        """A body frame (normals + KD-tree) to share between garments of one body."""
        return BodyFrame(body_vertices, self.body_surface(body_faces, len(body_vertices)))

    def start(self, rest_vertices: np.ndarray, material: Material, positions: np.ndarray,
              body_vertices: np.ndarray, body_faces: np.ndarray, dt: float = 1.0 / 30.0,
              previous_positions: np.ndarray | None = None) -> GarmentState:
        """State of one garment: rest mesh vertices (V, 3), its material, current positions (V, 3)
        (previous_positions (V, 3) give an initial velocity, e.g. the skinned garment of the frame
        before; default zero), body at t (N, 3). Vertices inside the body or closer than
        START_CLEARANCE_M to it are moved out (the previous positions by the same offset)."""
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        graph = GarmentGraph.build(rest_vertices, material, self.feature_config)
        positions = np.asarray(positions, np.float32)
        previous = positions if previous_positions is None else np.asarray(previous_positions, np.float32)
        for name, value in (("positions", positions), ("previous_positions", previous)):
            if value.shape != graph.rest_vertices.shape or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be finite with shape {graph.rest_vertices.shape}, got {value.shape}")
        body = np.asarray(body_vertices, np.float32)
        if body.ndim != 2 or body.shape[1] != 3 or not np.all(np.isfinite(body)):
            raise ValueError(f"body_vertices must be finite (N, 3), got {body.shape}")
        faces = np.asarray(body_faces, np.int64)
        surface = self.body_surface(faces, len(body))
        contact = body_contacts(positions, body, faces)
        cleared = clear_of_body(positions, body, faces, START_CLEARANCE_M, contact).astype(np.float32)
        previous = previous + (cleared - positions)
        gap = np.maximum(contact.signed_distance, 0.0).astype(np.float32)
        state = GarmentState(graph, cleared, previous, body.copy(), faces, surface,
                             self.projection.limiter(graph.rest_vertices, self.feature_config.k), float(dt),
                             tether_radius=self.projection.tether_slack + gap)
        self._prepare(state)
        return state

    def _prepare(self, state: GarmentState) -> None:
        """Trace the network and factorise the strain limiter now, so that the first step is not slow."""
        if self.projection.strain_limit_iterations > 0:
            state.limiter.factorise()
        if self._traced is not None:
            inputs, _ = frame_inputs(state.graph, state.x_current, state.x_current, BodyFrame(state.body_vertices,
                                     state.body_surface), np.zeros_like(state.body_vertices), state.dt,
                                     self.feature_config)
            self._traced.prepare(inputs)

    def step(self, state: GarmentState, body_next: np.ndarray | BodyFrame, anchor: np.ndarray | None = None
             ) -> np.ndarray:
        """Advance one frame against the body at t + 1 ((N, 3) vertices or a prepared BodyFrame);
        anchor (V, 3): the skinned garment at t + 1, which the projection's tether keeps the garment
        near (None: no tether). Updates `state` and returns the new garment positions (V, 3) float32."""
        body = self._body_frame(state, body_next)
        started = time.perf_counter()
        inputs = self._features(state, body)
        featured = time.perf_counter()
        with torch.inference_mode():
            acceleration = self.model(inputs, self.levels).total if self._traced is None else self._traced(inputs)
        return self._finish(state, inputs, acceleration, body, anchor, (started, featured, time.perf_counter()))

    def _body_frame(self, state: GarmentState, body_next: np.ndarray | BodyFrame) -> BodyFrame:
        shape = (body_next.vertices if isinstance(body_next, BodyFrame) else np.asarray(body_next)).shape
        if shape != state.body_vertices.shape:
            raise ValueError(f"body must have shape {state.body_vertices.shape}, got {shape}")
        return body_next if isinstance(body_next, BodyFrame) else BodyFrame(body_next, state.body_surface)

    def _features(self, state: GarmentState, body: BodyFrame) -> FrameInputs:
        body_velocity = (body.vertices - state.body_vertices) / state.dt
        inputs, state.cache = frame_inputs(state.graph, state.x_current, state.x_previous, body, body_velocity,
                                           state.dt, self.feature_config, state.cache)
        return inputs

    def _finish(self, state: GarmentState, inputs: FrameInputs, acceleration: torch.Tensor, body: BodyFrame,
                anchor: np.ndarray | None, times: tuple[float, float, float]) -> np.ndarray:
        """Integrate, project and advance `state` (times: perf_counter at the start, after the
        features, after the network)."""
        with torch.inference_mode():
            x_next = integrate(torch.from_numpy(state.x_current), torch.from_numpy(state.x_previous),
                               acceleration, state.dt).numpy()
        if anchor is not None and np.shape(anchor) != state.x_current.shape:
            raise ValueError(f"anchor must have shape {state.x_current.shape}, got {np.shape(anchor)}")
        x_next = self.projection.apply(x_next, state.limiter, inputs.proximity, body.vertices, anchor,
                                       state.tether_radius)
        started, featured, predicted = times
        state.last_timing = {"features": featured - started, "network": predicted - featured,
                             "projection": time.perf_counter() - predicted}
        state.x_previous, state.x_current = state.x_current, np.ascontiguousarray(x_next, np.float32)
        state.body_vertices = body.vertices.astype(np.float32)
        state.frame += 1
        return state.x_current.copy()

    def step_garments(self, states: list[GarmentState], body_next: BodyFrame,
                      anchors: list[np.ndarray] | None = None, batched: bool = False) -> list[np.ndarray]:
        """`step` every garment of one body against the same prepared body frame (anchors: each
        garment's skinned positions at t + 1, or None), up to `garment_threads` at once; the new
        positions in the order of `states`. batched: one network call on all garments' graphs
        side by side (features.concatenate_inputs; the per-call cost is paid once, which matters for
        small garments), features and projections still up to `garment_threads` at once."""
        anchors = [None] * len(states) if anchors is None else anchors
        if len(anchors) != len(states):
            raise ValueError(f"need one anchor per garment: {len(states)} garments, {len(anchors)} anchors")
        if batched and len(states) > 1:
            return self._step_batched(states, body_next, anchors)
        if self._pool is None or len(states) < 2:
            return [self.step(state, body_next, anchor) for state, anchor in zip(states, anchors)]
        return list(self._pool.map(lambda pair: self.step(pair[0], body_next, pair[1]), zip(states, anchors)))

    def _map(self, function, *items) -> list:
        return list(map(function, *items)) if self._pool is None else list(self._pool.map(function, *items))

    def _step_batched(self, states: list[GarmentState], body_next: BodyFrame, anchors: list) -> list[np.ndarray]:
        bodies = [self._body_frame(state, body_next) for state in states]
        started = time.perf_counter()
        inputs = self._map(self._features, states, bodies)
        featured = time.perf_counter()
        joined, rows = concatenate_inputs(inputs)
        with torch.inference_mode():
            acceleration = self.model(joined, self.levels).total if self._traced is None else self._traced(joined)
        times = (started, featured, time.perf_counter())
        parts = [acceleration[start:end] for start, end in zip(rows[:-1], rows[1:])]
        return self._map(lambda state, part, garment_inputs, body, anchor: self._finish(
            state, garment_inputs, part, body, anchor, times), states, parts, inputs, bodies, anchors)
