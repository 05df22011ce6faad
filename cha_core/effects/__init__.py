"""Scene effects planner: which cloth effects to simulate for the avatar, motion and viewer.

- config: EffectsConfig (thresholds in SI units, per-effect force overrides).
- analysis: analyze_avatar (garment fit, layer overlaps; once per avatar), body_motion,
  layer_gap / layer_gaps (posed distance between layers), view_fraction (per frame).
- planner: plan_frame -> FramePlan (per-garment mode, terms, separation pairs, budget, reasons;
  effects_strings() for cha_msgs/AvatarFrame.effects).
- cheap: project_out_of_body (collision projection of the cheap paths), cheap_path_deviation.
- stepper: PlannedStepper (runs a plan with ClothSolver and the cheap paths).
- bench: `cha bench effects`.
"""
from cha_core.effects.analysis import (AvatarAnalysis, BodyMotion, GarmentFit, LayerGap, LayerOverlap, analyze_avatar,
                                       analyze_garments, body_motion, layer_gap, layer_gaps, max_vertex_speed,
                                       view_fraction)
from cha_core.effects.cheap import cheap_path_deviation, project_out_of_body
from cha_core.effects.config import EFFECTS, EffectsConfig
from cha_core.effects.planner import MODES, TERMS, FramePlan, GarmentPlan, plan_frame
from cha_core.effects.stepper import FrameResult, PlannedStepper

__all__ = ["EFFECTS", "MODES", "TERMS", "AvatarAnalysis", "BodyMotion", "EffectsConfig", "FramePlan",
           "FrameResult", "GarmentFit", "GarmentPlan", "LayerGap", "LayerOverlap", "PlannedStepper",
           "analyze_avatar", "analyze_garments", "body_motion", "cheap_path_deviation", "layer_gap", "layer_gaps",
           "max_vertex_speed", "plan_frame", "project_out_of_body", "view_fraction"]
