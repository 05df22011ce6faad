"""BVH motion files (Biovision hierarchy) as a SourceMotion, and the CMU joint map.

A joint's local rotation is the product of its rotation channels in the listed order
(channels "Zrotation Yrotation Xrotation" give Rz · Ry · Rx, angles in degrees);
position channels replace the joint's rest offset. End Sites are not joints.
"""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cha_core.motion.retarget import Anchor, JointMap, SourceMotion

_AXIS_OF_CHANNEL = {"X": 0, "Y": 1, "Z": 2}


def load_bvh(path: str | Path, units_to_metres: float = 1.0, axes: np.ndarray | None = None,
             name: str | None = None) -> SourceMotion:
    """Read a BVH file.

    Args:
        path: the .bvh file, or a gzip-compressed one (.bvh.gz).
        units_to_metres: metres per file unit (the CMU clips in cha_core/motion/data are in metres).
        axes: (3, 3) rotation taking file coordinates to SMPL-X axes (x left, y up,
            z forward); None is the identity (y-up files whose rest pose faces +z).
        name: clip name; defaults to the file stem.
    Returns:
        The SourceMotion (times from the Frame Time line).
    """
    path = Path(path)
    axes = np.eye(3) if axes is None else np.asarray(axes, np.float64)
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    tokens = text.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{path}: not a BVH file (no HIERARCHY)")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    cursor = 1
    in_end_site = False
    pending_parent = -1
    while tokens[cursor] != "MOTION":
        token = tokens[cursor]
        if token in ("ROOT", "JOINT"):
            names.append(tokens[cursor + 1])
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending_parent = len(names) - 1
            cursor += 2
        elif token == "End":
            in_end_site = True
            cursor += 2
        elif token == "{":
            stack.append(-2 if in_end_site else pending_parent)
            cursor += 1
        elif token == "}":
            if stack.pop() == -2:
                in_end_site = False
            cursor += 1
        elif token == "OFFSET":
            if not in_end_site:
                offsets[-1] = [float(value) for value in tokens[cursor + 1:cursor + 4]]
            cursor += 4
        elif token == "CHANNELS":
            count = int(tokens[cursor + 1])
            channels[-1] = tokens[cursor + 2:cursor + 2 + count]
            cursor += 2 + count
        else:
            raise ValueError(f"{path}: unexpected token {token!r} in HIERARCHY")
    if tokens[cursor + 1] != "Frames:" or tokens[cursor + 3:cursor + 5] != ["Frame", "Time:"]:
        raise ValueError(f"{path}: MOTION must start with 'Frames:' and 'Frame Time:'")
    frame_count = int(tokens[cursor + 2])
    frame_time = float(tokens[cursor + 5])
    if frame_time <= 0:
        raise ValueError(f"{path}: Frame Time must be positive, got {frame_time}")
    values = np.asarray(tokens[cursor + 6:], dtype=np.float64)
    channel_count = sum(len(joint_channels) for joint_channels in channels)
    if values.size != frame_count * channel_count:
        raise ValueError(f"{path}: {values.size} motion values, expected {frame_count} frames x {channel_count}")
    values = values.reshape(frame_count, channel_count)

    offsets_array = np.asarray(offsets) * units_to_metres
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (frame_count, len(names), 1))
    root_positions = np.repeat(offsets_array[:1], frame_count, axis=0)
    column = 0
    for joint, joint_channels in enumerate(channels):
        rotation_axes = "".join(c[0].upper() for c in joint_channels if c.lower().endswith("rotation"))
        rotation_columns = [column + i for i, c in enumerate(joint_channels) if c.lower().endswith("rotation")]
        position_columns = {_AXIS_OF_CHANNEL[c[0].upper()]: column + i
                            for i, c in enumerate(joint_channels) if c.lower().endswith("position")}
        if rotation_axes:
            matrices = Rotation.from_euler(rotation_axes, values[:, rotation_columns], degrees=True).as_matrix()
            rotations[:, joint] = Rotation.from_matrix(axes @ matrices @ axes.T).as_quat()
        if position_columns:
            if joint != 0:
                raise ValueError(f"{path}: position channels on non-root joint {names[joint]} are not supported")
            for axis, position_column in position_columns.items():
                root_positions[:, axis] = values[:, position_column] * units_to_metres
        column += len(joint_channels)
    return SourceMotion(name=name or path.stem, joint_names=names, parents=np.asarray(parents),
                        offsets=offsets_array @ axes.T, rotations=rotations,
                        root_positions=root_positions @ axes.T,
                        times=np.arange(frame_count) * frame_time)


def _cmu_side(side: str) -> dict[str, Anchor]:
    """Anchors of one side; side is 'Left' or 'Right' (CMU) for SMPL-X prefix left_/right_."""
    prefix, hand = side.lower() + "_", side[0].lower()
    return {
        prefix + "hip": Anchor(f"{side}Hip"),
        prefix + "knee": Anchor(f"{side}Knee"),
        prefix + "ankle": Anchor(f"{side}Ankle"),
        prefix + "foot": Anchor(f"{side}Toe", orientation=f"{side}Toe"),
        prefix + "collar": Anchor(f"{side}Collar", toward=f"{side}Shoulder", toward_fraction=0.5),
        prefix + "shoulder": Anchor(f"{side}Shoulder"),
        prefix + "elbow": Anchor(f"{side}Elbow"),
        prefix + "wrist": Anchor(f"{side}Wrist", orientation=f"{hand}hand"),
    }


CMU_JOINT_MAP = JointMap(anchors={
    "pelvis": Anchor("Hips"),
    "spine1": Anchor("Chest"),
    "spine2": Anchor("Chest2"),
    "spine3": Anchor("lowerneck", toward="Neck", toward_fraction=0.35),
    "neck": Anchor("Neck"),
    "head": Anchor("Head", orientation="Head"),
    **_cmu_side("Left"),
    **_cmu_side("Right"),
})
"""SMPL-X joints on the 31-joint CMU skeleton.

pelvis=Hips, spine1=Chest, spine2=Chest2, spine3=35% of the way from lowerneck to Neck,
neck=Neck, head=Head; {left,right}_hip/knee/ankle = {Left,Right}Hip/Knee/Ankle,
_foot = Toe (rotation of Toe), _collar = halfway from Collar to Shoulder,
_shoulder/_elbow/_wrist = Shoulder/Elbow/Wrist (wrist rotation from l/rhand).
Unmapped: LHipJoint/RHipJoint, lowerback (zero-length), fingers, thumbs.
"""
