"""The SMPL-X parameter layout carried on the topics (cha_msgs/BodyParams).

SMPL-X conventions used throughout: the rest pose is a T-pose; every joint frame
is aligned with the model axes (x = the body's left, y = up, z = forward, the
direction the body faces); a joint rotation is an axis-angle vector applied in
its parent's frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SMPLX_BODY_JOINTS: tuple[str, ...] = (
    "pelvis",
    "left_hip", "right_hip", "spine1",
    "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3",
    "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
"""The 22 body joints: pelvis (global_orient) then the 21 joints of body_pose."""

SMPLX_BODY_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)

NUM_BODY_JOINTS = 21
NUM_HAND_JOINTS = 15

FIELD_LENGTHS: dict[str, int] = {
    "global_orient": 3,
    "body_pose": 3 * NUM_BODY_JOINTS,
    "jaw_pose": 3,
    "leye_pose": 3,
    "reye_pose": 3,
    "transl": 3,
}
"""Fixed lengths of the BodyParams pose fields (hand poses are 45 or empty)."""


@dataclass
class SmplxParams:
    """One frame of SMPL-X parameters as float32 numpy arrays.

    Shapes: betas (S,), global_orient (3,), body_pose (21, 3), jaw/leye/reye (3,),
    left/right_hand_pose (15, 3), expression (E,), transl (3,),
    joint_confidence (22,). Rotations are axis-angle in radians, transl in metres.
    """

    betas: np.ndarray = field(default_factory=lambda: np.zeros(10, np.float32))
    global_orient: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    body_pose: np.ndarray = field(default_factory=lambda: np.zeros((NUM_BODY_JOINTS, 3), np.float32))
    jaw_pose: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    leye_pose: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    reye_pose: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    left_hand_pose: np.ndarray = field(default_factory=lambda: np.zeros((NUM_HAND_JOINTS, 3), np.float32))
    right_hand_pose: np.ndarray = field(default_factory=lambda: np.zeros((NUM_HAND_JOINTS, 3), np.float32))
    expression: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    transl: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    joint_confidence: np.ndarray = field(default_factory=lambda: np.ones(len(SMPLX_BODY_JOINTS), np.float32))
    confidence: float = 1.0
    gender: str = "neutral"

    def full_body_pose(self) -> np.ndarray:
        """(22, 3) axis-angle rotations: global_orient then the 21 body joints."""
        return np.concatenate([self.global_orient[None], self.body_pose], axis=0)

    def validate(self) -> None:
        """Raise ValueError with the reason if any field has a wrong shape or a non-finite value."""
        expected = {
            "global_orient": (3,), "body_pose": (NUM_BODY_JOINTS, 3), "jaw_pose": (3,),
            "leye_pose": (3,), "reye_pose": (3,), "transl": (3,),
            "left_hand_pose": (NUM_HAND_JOINTS, 3), "right_hand_pose": (NUM_HAND_JOINTS, 3),
            "joint_confidence": (len(SMPLX_BODY_JOINTS),),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"{name} has shape {value.shape}, expected {shape}")
        for name in ("betas", "expression", *expected):
            value = getattr(self, name)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} contains NaN or inf")
        if self.betas.ndim != 1 or self.betas.size > 300:
            raise ValueError(f"betas has shape {self.betas.shape}, expected (S,) with S <= 300")
        if not np.isfinite(self.confidence):
            raise ValueError("confidence is NaN or inf")
