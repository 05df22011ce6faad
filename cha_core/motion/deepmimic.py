"""DeepMimic humanoid3d motion clips (pybullet_data/data/motions/humanoid3d_*.txt).

File format (JSON, read alongside pybullet_envs/deep_mimic/env/humanoid_pose_interpolator.py):
{"Loop": ..., "Frames": [[duration, root x y z, root quaternion w x y z,
chest quat, neck quat, right hip quat, right knee angle, right ankle quat,
right shoulder quat, right elbow angle, left hip quat, left knee angle,
left ankle quat, left shoulder quat, left elbow angle], ...]] — 44 numbers a frame,
`duration` the time to the next frame, quaternions w-first, knee and elbow angles (rad)
about the joint's z axis. Joints are parent-relative; the root quaternion is its world
orientation. The skeleton is pybullet_data/humanoid/humanoid.urdf loaded with
globalScaling 0.25 (as pybullet's deep_mimic env does): y up, the body faces +x and its
right side is +z, every joint frame aligned with the root frame at rest (arms hang down).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cha_core.motion.retarget import Anchor, JointMap, SourceMotion

URDF_SCALE = 0.25
"""globalScaling of humanoid.urdf in pybullet's deep_mimic env (file units to metres)."""

DEEPMIMIC_TO_SMPLX_AXES = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
"""Rotation from DeepMimic axes (x forward, y up, z right) to SMPL-X axes (x left, y up, z forward)."""

# (name, parent, offset in the parent's frame in URDF units) from humanoid.urdf's joint origins.
_SKELETON: tuple[tuple[str, int, tuple[float, float, float]], ...] = (
    ("root", -1, (0.0, 0.0, 0.0)),
    ("chest", 0, (0.0, 0.944604, 0.0)),
    ("neck", 1, (0.0, 0.895576, 0.0)),
    ("right_hip", 0, (0.0, 0.0, 0.339548)),
    ("right_knee", 3, (0.0, -1.686184, 0.0)),
    ("right_ankle", 4, (0.0, -1.639480, 0.0)),
    ("right_shoulder", 1, (-0.0962, 0.974, 0.73244)),
    ("right_elbow", 6, (0.0, -1.099152, 0.0)),
    ("right_wrist", 7, (0.0, -1.035788, 0.0)),
    ("left_hip", 0, (0.0, 0.0, -0.339548)),
    ("left_knee", 9, (0.0, -1.686184, 0.0)),
    ("left_ankle", 10, (0.0, -1.639480, 0.0)),
    ("left_shoulder", 1, (-0.0962, 0.974, -0.73244)),
    ("left_elbow", 12, (0.0, -1.099152, 0.0)),
    ("left_wrist", 13, (0.0, -1.035788, 0.0)),
)

# Frame layout: joint -> (first column, 4 for a w-first quaternion or 1 for a z-axis angle).
_COLUMNS: dict[str, tuple[int, int]] = {
    "root": (4, 4), "chest": (8, 4), "neck": (12, 4),
    "right_hip": (16, 4), "right_knee": (20, 1), "right_ankle": (21, 4),
    "right_shoulder": (25, 4), "right_elbow": (29, 1),
    "left_hip": (30, 4), "left_knee": (34, 1), "left_ankle": (35, 4),
    "left_shoulder": (39, 4), "left_elbow": (43, 1),
}
FRAME_LENGTH = 44


def load_deepmimic(path: str | Path, name: str | None = None) -> SourceMotion:
    """Read a DeepMimic humanoid3d clip as a SourceMotion in SMPL-X axes and metres.

    Args:
        path: a humanoid3d_*.txt file.
        name: clip name; defaults to the file stem without 'humanoid3d_'.
    """
    path = Path(path)
    document = json.loads(path.read_text())
    frames = np.asarray(document["Frames"], np.float64)
    if frames.ndim != 2 or frames.shape[1] != FRAME_LENGTH or len(frames) < 2:
        raise ValueError(f"{path}: expected >= 2 frames of {FRAME_LENGTH} numbers, got {frames.shape}")
    if not np.all(np.isfinite(frames)) or np.any(frames[:-1, 0] <= 0):
        raise ValueError(f"{path}: frames must be finite with positive durations")
    axes = DEEPMIMIC_TO_SMPLX_AXES
    names = [joint for joint, _, _ in _SKELETON]
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (len(frames), len(names), 1))
    for joint, (column, width) in _COLUMNS.items():
        if width == 4:
            local = Rotation.from_quat(frames[:, column:column + 4], scalar_first=True)
        else:
            local = Rotation.from_rotvec(frames[:, column:column + 1] * np.array([[0.0, 0.0, 1.0]]))
        rotations[:, names.index(joint)] = Rotation.from_matrix(axes @ local.as_matrix() @ axes.T).as_quat()
    offsets = np.asarray([offset for _, _, offset in _SKELETON]) * URDF_SCALE
    default_name = path.stem.removeprefix("humanoid3d_")
    return SourceMotion(name=name or default_name, joint_names=names,
                        parents=np.asarray([parent for _, parent, _ in _SKELETON]),
                        offsets=offsets @ axes.T, rotations=rotations,
                        root_positions=frames[:, 1:4] @ axes.T,
                        times=np.concatenate([[0.0], np.cumsum(frames[:-1, 0])]))


def _side(side: str) -> dict[str, Anchor]:
    return {
        f"{side}_hip": Anchor(f"{side}_hip"),
        f"{side}_knee": Anchor(f"{side}_knee"),
        f"{side}_ankle": Anchor(f"{side}_ankle"),
        f"{side}_foot": Anchor(f"{side}_ankle", extra=(0.0, -0.045, 0.10), orientation=f"{side}_ankle"),
        f"{side}_collar": Anchor("chest", toward=f"{side}_shoulder", toward_fraction=0.5, extra=(0.0, 0.08, 0.0)),
        f"{side}_shoulder": Anchor(f"{side}_shoulder"),
        f"{side}_elbow": Anchor(f"{side}_elbow"),
        f"{side}_wrist": Anchor(f"{side}_wrist", orientation=f"{side}_wrist"),
    }


DEEPMIMIC_JOINT_MAP = JointMap(anchors={
    "pelvis": Anchor("root"),
    "spine1": Anchor("root", toward="chest", toward_fraction=0.45),
    "spine2": Anchor("chest"),
    "spine3": Anchor("chest", toward="neck", toward_fraction=0.25),
    "neck": Anchor("neck"),
    "head": Anchor("neck", extra=(0.0, 0.09, 0.0), orientation="neck"),
    **_side("left"),
    **_side("right"),
})
"""SMPL-X joints on the 15-joint DeepMimic humanoid (which has one rigid torso link).

pelvis=root, spine1=45% root->chest (fixed in the root), spine2=chest, spine3=25%
chest->neck (fixed in the chest), neck=neck, head=9 cm above the neck joint;
hips/knees/ankles/shoulders/elbows/wrists map by name; _foot = 10 cm forward, 4.5 cm
down from the ankle (front of the foot box); _collar = halfway chest->shoulder, 8 cm up.
"""
