"""Streaming keyframe selection: keep de-duplicated candidate frames, tell when the
chosen set covers the body's yaw well enough, and explain the choice."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from cha_core.config import setting
from cha_core.selection.coverage import TWO_PI, choose_covering, circular_gaps
from cha_core.selection.yaw import view_name, wrap_angle


@dataclass
class SelectorConfig:
    """Parameters of KeyframeSelector (angles in degrees; the frame_selector node's parameters)."""

    num_keyframes: int = setting(5, "frames to select (N)")
    min_confidence: float = setting(0.5, "frames below this confidence are ignored")
    dedupe_tolerance_deg: float = setting(4.0, "frames closer in yaw than this keep only the best one, deg")
    coverage_tolerance_deg: float = setting(10.0, "ready when the largest yaw gap <= 360/N + this, deg")
    max_frames: int = setting(900, "ready after this many paired frames anyway")

    def validate(self) -> None:
        if self.num_keyframes < 1:
            raise ValueError(f"num_keyframes must be >= 1, got {self.num_keyframes}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence}")
        if not 0.0 < self.dedupe_tolerance_deg < 360.0 / self.num_keyframes:
            raise ValueError(f"dedupe_tolerance_deg must be in (0, {360.0 / self.num_keyframes}), "
                             f"got {self.dedupe_tolerance_deg}")
        if self.coverage_tolerance_deg < 0.0:
            raise ValueError(f"coverage_tolerance_deg must be >= 0, got {self.coverage_tolerance_deg}")
        if self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")

    @property
    def target_gap(self) -> float:
        """Largest yaw gap (rad) that counts as full coverage: 2*pi/N + tolerance."""
        return TWO_PI / self.num_keyframes + math.radians(self.coverage_tolerance_deg)


@dataclass
class Candidate:
    index: int
    stamp_ns: int
    yaw: float
    confidence: float


@dataclass
class Selection:
    """Chosen frames in increasing yaw order; yaws in rad, (-pi, pi]."""

    indices: list[int]
    stamps_ns: list[int]
    yaws: list[float]
    confidences: list[float]
    reasons: list[str]
    max_gap: float
    min_gap: float
    frames_seen: int
    complete: bool
    """True when max_gap meets the coverage target."""


@dataclass
class KeyframeSelector:
    """Feed frames with add(); ready() once the yaw is covered or max_frames were seen;
    select() gives the best N frames with a reason for each.

    Candidates within dedupe_tolerance_deg of each other keep only the preferred one
    (higher confidence, then earlier frame), so at most 360 / dedupe_tolerance_deg
    candidates are held however long the stream is.
    """

    config: SelectorConfig = field(default_factory=SelectorConfig)
    frames_seen: int = field(default=0, init=False)
    _candidates: list[Candidate] = field(default_factory=list, init=False, repr=False)
    _cached: Selection | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.config.validate()

    @property
    def candidate_indices(self) -> list[int]:
        """Frame indices currently held (the node keeps these frames' data)."""
        return [candidate.index for candidate in self._candidates]

    def reset(self) -> None:
        """Forget every frame offered so far (a rebuild starts from a fresh turn)."""
        self.frames_seen = 0
        self._candidates = []
        self._cached = None

    def add(self, index: int, stamp_ns: int, yaw: float, confidence: float) -> bool:
        """Offer one frame (yaw in rad, confidence in [0, 1]); True if it is now a candidate.

        Raises ValueError for a non-finite yaw or confidence or a confidence outside [0, 1].
        """
        if not (math.isfinite(yaw) and math.isfinite(confidence)):
            raise ValueError(f"frame {index}: yaw {yaw} and confidence {confidence} must be finite")
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"frame {index}: confidence {confidence} is outside [0, 1]")
        self.frames_seen += 1
        if confidence < self.config.min_confidence:
            return False
        new = Candidate(int(index), int(stamp_ns), wrap_angle(yaw), float(confidence))
        tolerance = math.radians(self.config.dedupe_tolerance_deg)
        close = [c for c in self._candidates
                 if abs(wrap_angle(c.yaw - new.yaw)) <= tolerance]
        if any((c.confidence, -c.index) >= (new.confidence, -new.index) for c in close):
            return False
        self._candidates = [c for c in self._candidates if c not in close] + [new]
        self._cached = None
        return True

    def ready(self) -> bool:
        """True once the selection covers the yaw (max gap <= 2pi/N + tolerance) or
        max_frames frames were offered (and at least one candidate exists)."""
        if not self._candidates:
            return False
        if self.frames_seen >= self.config.max_frames:
            return True
        if len(self._candidates) < self.config.num_keyframes:
            return False
        # No subset covers better than all candidates together: skip the exact search
        # while even they leave a gap above the target.
        if circular_gaps(np.array([c.yaw for c in self._candidates])).max() > self.config.target_gap + 1e-9:
            return False
        return self.select().complete

    def select(self) -> Selection:
        """The best N candidates (fewer if fewer were seen); raises ValueError if none."""
        if not self._candidates:
            raise ValueError("no frame with enough confidence was offered yet")
        if self._cached is not None:
            return replace(self._cached, frames_seen=self.frames_seen)
        yaws = np.array([c.yaw for c in self._candidates])
        choice = choose_covering(yaws, np.array([c.confidence for c in self._candidates]),
                                 np.array([c.index for c in self._candidates]),
                                 self.config.num_keyframes)
        chosen = [self._candidates[p] for p in choice.positions]
        reasons = [_reason(chosen, k) for k in range(len(chosen))]
        self._cached = Selection(
            indices=[c.index for c in chosen], stamps_ns=[c.stamp_ns for c in chosen],
            yaws=[c.yaw for c in chosen], confidences=[c.confidence for c in chosen],
            reasons=reasons, max_gap=choice.max_gap, min_gap=choice.min_gap,
            frames_seen=self.frames_seen,
            complete=choice.max_gap <= self.config.target_gap + 1e-9)
        return self._cached


def _reason(chosen: list[Candidate], k: int) -> str:
    frame = chosen[k]
    text = (f"{view_name(frame.yaw)}, yaw={math.degrees(frame.yaw):+.0f}°, "
            f"confidence {frame.confidence:.2f}, frame {frame.index}")
    if len(chosen) == 1:
        return text + "; the only view"
    previous, following = chosen[k - 1], chosen[(k + 1) % len(chosen)]
    before = math.degrees(wrap_angle(frame.yaw - previous.yaw) % TWO_PI)
    after = math.degrees(wrap_angle(following.yaw - frame.yaw) % TWO_PI)
    return (f"{text}; fills the gap between yaw={math.degrees(previous.yaw):+.0f}° "
            f"and {math.degrees(following.yaw):+.0f}° ({before:.0f}° before, {after:.0f}° after)")
