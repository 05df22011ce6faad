"""Body parameters between detections: constant-velocity prediction from the last two estimates.

A live camera delivers images faster than a 2-core machine can run MediaPipe and the keypoint fit
on all of them. The hps node detects on the newest image whenever its detector is free and
gives every other image the parameters predicted at its stamp from the last two detected ones:

    translation:   t(s) = t₂ + (t₂ − t₁) · α,          α = (s − s₂) / (s₂ − s₁)
    each rotation: R(s) = exp(α · log(R₂ R₁ᵀ)) R₂       (constant angular velocity, in the parent frame)

with α clamped to [0, max_horizon_s / (s₂ − s₁)], so a prediction never runs further ahead of the
last detection than `max_horizon_s` (beyond it the body holds its extrapolated pose); shape,
face and hands hold the last detection's values. A predicted estimate carries confidence 0 and
joint confidences 0 (nothing of it was observed in its image): the frame selector never takes it
as a keyframe, and consumers can tell it apart. `cha bench hps` prints what it costs: the joint
error of predicted frames on motion clips, with detections at 15 and 10 Hz.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from cha_core.config import setting
from cha_core.hps.replay import BodyEstimate

ROTATION_FIELDS = ("global_orient", "body_pose")


@dataclass(frozen=True)
class PredictionConfig:
    """How far a prediction may run past the last detection, and when detections are too far apart."""

    max_horizon_s: float = setting(0.1, "longest extrapolation past the last detection, s (then the pose holds)")
    max_gap_s: float = setting(0.5, "two detections further apart than this give no velocity (the last one "
                                    "holds), s")

    def __post_init__(self) -> None:
        for name in ("max_horizon_s", "max_gap_s"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)}")


class BodyPredictor:
    """The last two detected estimates and predictions from them (module docstring).

    add(stamp_s, estimate) after each detection (stamps increasing; an older one is ignored);
    predict(stamp_s) -> BodyEstimate or None (no detection yet)."""

    def __init__(self, config: PredictionConfig | None = None):
        self.config = config or PredictionConfig()
        self._last: list[tuple[float, BodyEstimate]] = []

    def reset(self) -> None:
        self._last = []

    @property
    def last_stamp_s(self) -> float | None:
        return self._last[-1][0] if self._last else None

    def add(self, stamp_s: float, estimate: BodyEstimate) -> bool:
        """Keep a detection; False (ignored) when it is not newer than the last one."""
        if not np.isfinite(stamp_s):
            raise ValueError(f"stamp must be finite, got {stamp_s}")
        if self._last and stamp_s <= self._last[-1][0]:
            return False
        self._last = (self._last + [(stamp_s, estimate)])[-2:]
        return True

    def predict(self, stamp_s: float) -> BodyEstimate | None:
        if not np.isfinite(stamp_s):
            raise ValueError(f"stamp must be finite, got {stamp_s}")
        last = self._last  # one snapshot: add() may replace the list from another thread
        if not last:
            return None
        newest_stamp, newest = last[-1]
        params = newest.params
        if len(last) == 2 and 0.0 < newest_stamp - last[0][0] <= self.config.max_gap_s:
            older_stamp, older = last[0]
            span = newest_stamp - older_stamp
            alpha = float(np.clip((stamp_s - newest_stamp) / span, 0.0, self.config.max_horizon_s / span))
            changes = {name: _extrapolated_rotations(getattr(older.params, name), getattr(params, name), alpha)
                       for name in ROTATION_FIELDS}
            changes["transl"] = (params.transl + alpha * (params.transl - older.params.transl)).astype(np.float32)
            params = replace(params, **changes)
        params = replace(params, confidence=0.0, joint_confidence=np.zeros_like(params.joint_confidence))
        return replace(newest, params=params)


def _extrapolated_rotations(older: np.ndarray, newer: np.ndarray, alpha: float) -> np.ndarray:
    """Axis-angle rotations (..., 3) advanced by alpha times the step older -> newer."""
    shape = newer.shape
    first, second = Rotation.from_rotvec(older.reshape(-1, 3)), Rotation.from_rotvec(newer.reshape(-1, 3))
    step = (second * first.inv()).as_rotvec()
    return (Rotation.from_rotvec(alpha * step) * second).as_rotvec().reshape(shape).astype(np.float32)
