"""When a keyframe set is worth publishing: one avatar build per person, not one per loop.

Coverage of a set is the largest yaw gap it leaves uncovered (Selection.max_gap: the widest
circular gap between neighbouring chosen yaws). The first ready set is published. After that a
new set is published only when it shrinks the published set's largest gap by at least
`min_gap_reduction_deg` (15° by default), or after a rebuild request.

No N-keyframe set has a largest gap below 360°/N, so a set whose gap is within
`min_gap_reduction_deg` of 360°/N can never be beaten: the policy then wants no more frames
(`wants_frames`), and a looping video or a person turning again leaves it alone. With the
defaults (complete at 360°/N + 10°, margin 15°) every complete set is final; a set published
incomplete (after SelectorConfig.max_frames) is replaced once a later turn covers the yaw
clearly better. Keyframe quality is not scored again here: frames below
SelectorConfig.min_confidence never become candidates, and among equal gaps the selector already
prefers the more confident frames.

A rebuild request (`request_rebuild`) starts over: the caller resets its KeyframeSelector, and
the next ready set is published whatever its coverage (e.g. a new person, or new clothes).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from cha_core.config import setting
from cha_core.selection.coverage import TWO_PI
from cha_core.selection.streaming import Selection


@dataclass
class RebuildConfig:
    """Parameters of RebuildPolicy (the frame_selector node's parameters)."""

    republish_on_improvement: bool = setting(True, "after the first set, publish a new one when it covers the "
                                                   "yaw materially better (else only on a rebuild request)")
    min_gap_reduction_deg: float = setting(15.0, "a new set must shrink the largest uncovered yaw gap of the "
                                                 "published one by at least this, deg")

    def validate(self) -> None:
        if not 0.0 < self.min_gap_reduction_deg < 360.0:
            raise ValueError(f"min_gap_reduction_deg must be in (0, 360), got {self.min_gap_reduction_deg}")


@dataclass
class RebuildPolicy:
    """Decides which ready selections are published (see the module docstring).

    Call `should_publish(selection)` with each ready selection and `published(selection)` once
    one was sent; `request_rebuild()` forgets the published set.
    """

    num_keyframes: int
    config: RebuildConfig = field(default_factory=RebuildConfig)
    published_gap: float | None = field(default=None, init=False)
    """Largest yaw gap (rad) of the last published set; None before the first one."""

    def __post_init__(self) -> None:
        if self.num_keyframes < 1:
            raise ValueError(f"num_keyframes must be >= 1, got {self.num_keyframes}")
        self.config.validate()

    @property
    def min_reduction(self) -> float:
        return math.radians(self.config.min_gap_reduction_deg)

    @property
    def wants_frames(self) -> bool:
        """False once no later set could be published (the caller may stop feeding frames)."""
        if self.published_gap is None:
            return True
        best_possible = TWO_PI / self.num_keyframes
        return self.config.republish_on_improvement and self.published_gap - best_possible >= self.min_reduction

    def should_publish(self, selection: Selection) -> bool:
        """True for the first set (after a rebuild request: the first again) and for a set whose
        largest gap is at least min_gap_reduction_deg below the published one's."""
        if self.published_gap is None:
            return True
        return (self.config.republish_on_improvement
                and selection.max_gap <= self.published_gap - self.min_reduction + 1e-9)

    def published(self, selection: Selection) -> None:
        self.published_gap = selection.max_gap

    def request_rebuild(self) -> None:
        self.published_gap = None
