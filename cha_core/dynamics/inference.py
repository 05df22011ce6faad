"""Inference API of the trained dynamics network (for the dynamics node).

    dynamics = ClothDynamics("out/train/dynamics.pt")
    state = dynamics.start(rest_vertices, material, positions, body_vertices, body_faces, dt=1/30)
    for body_next in frames:
        positions = dynamics.step(state, body_next)     # (V, 3) float32, m

A GarmentState keeps the garment's last two positions, the body's previous vertices (for body
velocities) and the KNN graphs between rebuilds. Several garments on one body can share one
prepared body per frame: pass `dynamics.prepare_body(body_next, body_faces)` instead of the array.
The hot path is float32 under torch.inference_mode.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from cha_core.dynamics.features import BodyFrame, FeatureConfig, GarmentGraph, GraphCache, frame_inputs
from cha_core.dynamics.model import ClothDynamicsNet, integrate
from cha_core.garments import Material


@dataclass
class GarmentState:
    """One garment's state: x_current = x_t, x_previous = x_{t−1} (V, 3) float32 m; body_vertices (N, 3)
    of the body at t; body_faces (M, 3); dt s; frame count; graph cache."""

    graph: GarmentGraph
    x_current: np.ndarray
    x_previous: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float
    frame: int = 0
    cache: GraphCache | None = None


class ClothDynamics:
    """Steps garments with a trained ClothDynamicsNet.

    Args:
        checkpoint: path of a `cha train dynamics` checkpoint, or its loaded dict.
        rebuild_every: override of the KNN rebuild interval (frames) from the checkpoint.
    """

    def __init__(self, checkpoint: str | Path | dict, rebuild_every: int | None = None):
        from cha_core.dynamics.train import model_config_from_dict

        state = checkpoint if isinstance(checkpoint, dict) else torch.load(
            Path(checkpoint), map_location="cpu", weights_only=False)
        model = ClothDynamicsNet(model_config_from_dict(state["model_config"]))
        model.load_state_dict(state["model"])
        features = FeatureConfig(**state["feature_config"])
        self._setup(model, features if rebuild_every is None else replace(features, rebuild_every=rebuild_every),
                    "both" if state.get("stage", "fine") == "fine" else "coarse")

    @classmethod
    def from_model(cls, model: ClothDynamicsNet, feature_config: FeatureConfig, levels: str = "both"
                   ) -> "ClothDynamics":
        """Wrap an in-memory model (tests, evaluation during training)."""
        dynamics = cls.__new__(cls)
        dynamics._setup(model, feature_config, levels)
        return dynamics

    def _setup(self, model: ClothDynamicsNet, feature_config: FeatureConfig, levels: str) -> None:
        feature_config.validate()
        self.model = model.float().eval()
        self.feature_config = feature_config
        self.levels = levels

    def prepare_body(self, body_vertices: np.ndarray, body_faces: np.ndarray) -> BodyFrame:
        """A body frame (normals + KD-tree) to share between garments of one body."""
        return BodyFrame(body_vertices, body_faces)

    def start(self, rest_vertices: np.ndarray, material: Material, positions: np.ndarray,
              body_vertices: np.ndarray, body_faces: np.ndarray, dt: float = 1.0 / 30.0,
              previous_positions: np.ndarray | None = None) -> GarmentState:
        """State of one garment: rest mesh vertices (V, 3), its material, current positions (V, 3)
        (previous_positions (V, 3) give an initial velocity; default zero), body at t (N, 3)."""
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        graph = GarmentGraph.build(rest_vertices, material, self.feature_config)
        positions = np.asarray(positions, np.float32)
        previous = positions if previous_positions is None else np.asarray(previous_positions, np.float32)
        for name, value in (("positions", positions), ("previous_positions", previous)):
            if value.shape != graph.rest_vertices.shape or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be finite with shape {graph.rest_vertices.shape}, got {value.shape}")
        body = np.asarray(body_vertices, np.float32)
        return GarmentState(graph, positions.copy(), previous.copy(), body.copy(),
                            np.asarray(body_faces, np.int64), float(dt))

    def step(self, state: GarmentState, body_next: np.ndarray | BodyFrame) -> np.ndarray:
        """Advance one frame against the body at t + 1 ((N, 3) vertices or a prepared BodyFrame);
        updates `state` and returns the new garment positions (V, 3) float32."""
        shape = (body_next.vertices if isinstance(body_next, BodyFrame) else np.asarray(body_next)).shape
        if shape != state.body_vertices.shape:
            raise ValueError(f"body must have shape {state.body_vertices.shape}, got {shape}")
        body = body_next if isinstance(body_next, BodyFrame) else BodyFrame(body_next, state.body_faces)
        body_velocity = (body.vertices - state.body_vertices) / state.dt
        inputs, state.cache = frame_inputs(state.graph, state.x_current, state.x_previous, body, body_velocity,
                                           state.dt, self.feature_config, state.cache)
        with torch.inference_mode():
            prediction = self.model(inputs, self.levels)
            x_next = integrate(torch.from_numpy(state.x_current), torch.from_numpy(state.x_previous),
                               prediction.total, state.dt).numpy()
        state.x_previous, state.x_current = state.x_current, np.ascontiguousarray(x_next, np.float32)
        state.body_vertices = body.vertices.astype(np.float32)
        state.frame += 1
        return state.x_current.copy()
