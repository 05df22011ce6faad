"""Body yaw: rotation of the body's facing direction about the up axis.

SMPL-X bodies face +z in their own frame. The yaw of a frame is the angle, about the
up axis (right-handed, counter-clockwise seen from above), from the reference facing
direction to the body's facing direction projected onto the horizontal plane:

- 'camera' (optical frame: x right, y down, z forward, up = -y): the reference is a
  body facing the camera (its +z pointing to -z_cam), so yaw = atan2(f_x, -f_z).
- 'world' (y up): the reference is the rest orientation (facing +z), so
  yaw = atan2(f_x, f_z).

Yaw 0 is the front view; +90° shows the body's right side to the viewer, ±180° its back.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

FRAME_CONVENTIONS = ("camera", "world")

_MIN_HORIZONTAL = 1e-6
"""Below this horizontal length of the unit facing direction (the body lies face up or
down, within ~0.06 mrad of vertical) the yaw is undefined."""


def wrap_angle(angle: float) -> float:
    """Angle in rad wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped <= -math.pi else wrapped


def yaw_from_global_orient(global_orient, frame: str = "camera") -> float:
    """Yaw in rad, in (-pi, pi], of a body with SMPL-X root rotation `global_orient`.

    global_orient: (3,) axis-angle, rad, in the frame named by `frame` ('camera' or 'world').
    Raises ValueError for a non-finite rotation, an unknown frame, or a body whose facing
    direction is vertical (yaw undefined).
    """
    if frame not in FRAME_CONVENTIONS:
        raise ValueError(f"unknown frame convention {frame!r} (expected one of {FRAME_CONVENTIONS})")
    rotvec = np.asarray(global_orient, dtype=np.float64)
    if rotvec.shape != (3,):
        raise ValueError(f"global_orient has shape {rotvec.shape}, expected (3,)")
    if not np.all(np.isfinite(rotvec)):
        raise ValueError("global_orient contains NaN or inf")
    facing = Rotation.from_rotvec(rotvec).apply([0.0, 0.0, 1.0])
    forward = -facing[2] if frame == "camera" else facing[2]
    if math.hypot(facing[0], forward) < _MIN_HORIZONTAL:
        raise ValueError("the body faces straight up or down: yaw is undefined")
    return wrap_angle(math.atan2(facing[0], forward))


_VIEW_NAMES = ("front", "front-right", "right side", "back-right",
               "back", "back-left", "left side", "front-left")


def view_name(yaw: float) -> str:
    """Name of the view a yaw (rad) gives: the nearest of 8 sectors 45° wide."""
    sector = int(round(wrap_angle(yaw) / (math.pi / 4.0))) % 8
    return _VIEW_NAMES[sector]
