"""Keyframe selection: choose the N frames of a stream that best cover the body's yaw."""
from cha_core.selection.coverage import CoverageChoice, choose_covering, circular_gaps
from cha_core.selection.rebuild import RebuildConfig, RebuildPolicy
from cha_core.selection.streaming import KeyframeSelector, Selection, SelectorConfig
from cha_core.selection.yaw import FRAME_CONVENTIONS, view_name, wrap_angle, yaw_from_global_orient

__all__ = [
    "CoverageChoice", "FRAME_CONVENTIONS", "KeyframeSelector", "RebuildConfig", "RebuildPolicy", "Selection",
    "SelectorConfig",
    "choose_covering", "circular_gaps", "view_name", "wrap_angle", "yaw_from_global_orient",
]
