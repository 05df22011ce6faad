"""Progress of long stage functions (reconstruction, cloth separation, rest-state recovery).

Such a function takes `progress: Progress | None = None` and calls progress(step, percent) as its
work advances: `step` names the part running now, `percent` (0-100) is the share of the whole call
done; it never decreases during a call and reaches 100 when the call ends. Calls are cheap and may
come often (a node throttles what it publishes, cha_ros.node_tools.BuildProgress).
"""
from __future__ import annotations

from typing import Callable

Progress = Callable[[str, float], None]


def report(progress: Progress | None, step: str, percent: float) -> None:
    if progress is not None:
        progress(step, percent)


def within(progress: Progress | None, start: float, end: float, step: str | None = None) -> Progress | None:
    """A callback for one part of a call: its 0-100 maps onto [start, end] of the whole call, and
    its reports carry `step` as their step name when one is given."""
    if progress is None:
        return None
    if not 0.0 <= start <= end <= 100.0:
        raise ValueError(f"need 0 <= start <= end <= 100, got {start}, {end}")

    def part(own_step: str, percent: float) -> None:
        progress(step or own_step, start + (end - start) * min(max(percent, 0.0), 100.0) / 100.0)

    return part
