"""Cloth dynamics network (CHA Sec. III-D): KNN graphs, dual-layer HOOD-style message passing,
self-supervised physics-loss training (`cha train dynamics`) and the inference API.

- `graph`: knn_edges, farthest_point_sampling, coarse_level, body_proximity, push_out_of_body,
  without_inward_motion, tether_to_anchor (long-range attachment), StrainLimiter (local–global
  strain limiting).
- `features`: FeatureConfig, GarmentGraph, BodyFrame, frame_inputs (network inputs of a frame).
- `model`: ModelConfig, ClothDynamicsNet (coarse + fine GraphLevel), TracedNet (traced + frozen, for
  inference), integrate.
- `loss`: GarmentPhysics, step_problem, friction_contact, physics_loss (incremental potential,
  Eq. 14, optionally with contact friction).
- `sequences`: training motion from make_subject / load_clip / AvatarPoser.
- `train`: Trainer, TrainConfig, main (`cha train dynamics`).
- `inference`: ClothDynamics(checkpoint).start(...) / .step(state, body_next, anchor) /
  .step_garments(states, body, anchors) (garments on threads), Projection (tether to the skinned
  garment + strain limiting + collision projection at the end of every step); default weights in
  weights/dynamics.pt.
- `evaluate`: held-out rollouts (finite, ε_c, strain, ε_e, drift) against skinning and the reference solver.
- `timing`: ms/frame of T-shirt + pants together at a given vertex count (outfit_motion, time_dynamics).
"""
from cha_core.dynamics.features import BodyFrame, FeatureConfig, FrameInputs, GarmentGraph, frame_inputs
from cha_core.dynamics.graph import body_proximity, coarse_level, farthest_point_sampling, knn_edges
from cha_core.dynamics.inference import ClothDynamics, GarmentState, Projection
from cha_core.dynamics.model import ClothDynamicsNet, LevelConfig, ModelConfig, integrate
from cha_core.dynamics.loss import GarmentPhysics, physics_loss, step_problem
from cha_core.dynamics.global_opt import GlobalOptConfig, GlobalOptimizer

__all__ = ["BodyFrame", "ClothDynamics", "ClothDynamicsNet", "FeatureConfig", "FrameInputs", "GarmentGraph",
           "GarmentPhysics", "GarmentState", "GlobalOptConfig", "GlobalOptimizer", "LevelConfig", "ModelConfig",
           "Projection",
           "body_proximity", "coarse_level",
           "farthest_point_sampling", "frame_inputs", "integrate", "knn_edges", "physics_loss", "step_problem"]
