"""Replay backend of the body estimator: recorded body parameters looked up by the
capture stamp of each camera image (pure Python)."""
from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from cha_core.body.smplx_layout import SmplxParams

CAMERA_NONE, CAMERA_WEAK_PERSPECTIVE, CAMERA_PINHOLE = 0, 1, 2
"""The camera_model values of cha_msgs/BodyParams."""


@dataclass
class BodyEstimate:
    """Body parameters of one frame plus the camera they were estimated in.

    weak_perspective: (3,) [s, tx, ty] or None; intrinsics: (3, 3) K in pixels or None.
    frame_id: the frame of global_orient/transl (camera optical frame or world).
    """

    params: SmplxParams
    camera_model: int = CAMERA_NONE
    weak_perspective: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    frame_id: str = "world"

    def validate(self) -> None:
        """Raise ValueError if the parameters or the camera fields are inconsistent."""
        self.params.validate()
        if self.camera_model not in (CAMERA_NONE, CAMERA_WEAK_PERSPECTIVE, CAMERA_PINHOLE):
            raise ValueError(f"unknown camera_model {self.camera_model}")
        for name, shape in (("weak_perspective", (3,)), ("intrinsics", (3, 3))):
            value = getattr(self, name)
            if value is None:
                continue
            if value.shape != shape:
                raise ValueError(f"{name} has shape {value.shape}, expected {shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} contains NaN or inf")
        if self.camera_model == CAMERA_WEAK_PERSPECTIVE and self.weak_perspective is None:
            raise ValueError("camera_model is weak perspective but weak_perspective is empty")
        if self.camera_model == CAMERA_PINHOLE and self.intrinsics is None:
            raise ValueError("camera_model is pinhole but intrinsics are empty")


class ReplayStore:
    """Recorded estimates keyed by stamp (ns), at most `capacity` of them (oldest stamps
    are evicted first)."""

    def __init__(self, capacity: int = 600):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._stamps: list[int] = []
        self._estimates: list[BodyEstimate] = []

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, estimate: BodyEstimate) -> None:
        """Store (or replace) the estimate recorded at stamp_ns; validates it first."""
        estimate.validate()
        stamp_ns = int(stamp_ns)
        position = bisect.bisect_left(self._stamps, stamp_ns)
        if position < len(self._stamps) and self._stamps[position] == stamp_ns:
            self._estimates[position] = estimate
            return
        self._stamps.insert(position, stamp_ns)
        self._estimates.insert(position, estimate)
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._estimates[0]

    def lookup(self, stamp_ns: int, tolerance_ns: int = 0) -> BodyEstimate | None:
        """The estimate whose stamp is nearest to stamp_ns, if within tolerance_ns
        (the earlier one on a tie); None otherwise."""
        if tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        position = bisect.bisect_left(self._stamps, int(stamp_ns))
        best = None
        for neighbour in (position - 1, position):
            if 0 <= neighbour < len(self._stamps):
                distance = abs(self._stamps[neighbour] - int(stamp_ns))
                if distance <= tolerance_ns and (best is None or distance < best[0]):
                    best = (distance, neighbour)
        return None if best is None else self._estimates[best[1]]
