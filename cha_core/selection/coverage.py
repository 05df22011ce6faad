"""Exact choice of N yaws that cover the circle as evenly as possible.

Objective, in lexicographic order:
1. minimise the largest circular gap between neighbouring chosen yaws (coverage);
2. among those, maximise the smallest gap (evenness: no two near-duplicate views);
3. deterministic tie-break: the most preferred candidate (higher confidence, then
   earlier frame) that belongs to an optimal set is chosen first, and the others are
   picked one at a time, again by preference, among those that keep the set optimal.

Both optimal gap values are pairwise circular distances between candidates, so each
is found by a binary search over those distances. Feasibility of "N points, every gap
in [low, high]" is decided exactly for all start points at once by propagating
reachability along the yaws unrolled over two turns (an interval DP, O(N M^2) per test
for M candidates); it is exact because any optimal set contains its own start point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cha_core.selection.yaw import wrap_angle

TWO_PI = 2.0 * math.pi
_EPS = 1e-9
"""Gap comparison slack (rad): gaps are differences of float64 yaws, exact to ~1e-15."""


@dataclass
class CoverageChoice:
    """Chosen candidates, in increasing yaw order (positions into the input arrays)."""

    positions: np.ndarray
    max_gap: float
    min_gap: float


def circular_gaps(yaws: np.ndarray) -> np.ndarray:
    """(K,) gaps in rad from each yaw to the next one counter-clockwise (yaws sorted
    ascending); a single yaw has one gap of 2*pi."""
    yaws = np.sort(np.asarray(yaws, dtype=np.float64))
    if yaws.size == 0:
        return np.zeros(0)
    return np.diff(np.append(yaws, yaws[0] + TWO_PI))


def _preference_order(confidences: np.ndarray, frame_indices: np.ndarray) -> np.ndarray:
    """rank[i]: 0 for the most preferred candidate (highest confidence, then earliest frame)."""
    order = np.lexsort((frame_indices, -confidences))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank


class _Circle:
    """Candidates sorted by yaw in [0, 2pi), unrolled to 2M positions (second turn + 2pi)."""

    def __init__(self, yaws: np.ndarray):
        base = np.mod(yaws, TWO_PI)
        base[base >= TWO_PI] = 0.0
        self.order = np.argsort(base, kind="stable")
        base = base[self.order]
        self.count = len(base)
        self.unrolled = np.concatenate([base, base + TWO_PI])

    def windows(self, low: float, high: float) -> tuple[np.ndarray, np.ndarray]:
        """For every unrolled position j, the index range [first, last] of positions i < j
        with low <= unrolled[j] - unrolled[i] <= high."""
        first = np.searchsorted(self.unrolled, self.unrolled - high - _EPS, side="left")
        last = np.searchsorted(self.unrolled, self.unrolled - low + _EPS, side="right") - 1
        last = np.minimum(last, np.arange(len(self.unrolled)) - 1)
        return first, last

    def reachable(self, steps: int, low: float, high: float) -> list[np.ndarray]:
        """reach[k][s, j]: from start s, position j is reachable in k steps with every gap
        in [low, high], staying within one turn of s. Shape of each: (M, 2M) bool."""
        m = self.count
        first, last = self.windows(low, high)
        column = np.arange(2 * m)
        inside_turn = (column[None, :] > np.arange(m)[:, None]) & (column[None, :] < np.arange(m)[:, None] + m)
        state = np.zeros((m, 2 * m), dtype=bool)
        state[np.arange(m), np.arange(m)] = True
        reach = [state]
        valid = last >= first
        for _ in range(steps):
            counts = np.concatenate([np.zeros((m, 1), np.int64), np.cumsum(state, axis=1)], axis=1)
            hits = counts[:, np.maximum(last, -1) + 1] - counts[:, first]
            state = (hits > 0) & valid[None, :] & inside_turn
            reach.append(state)
        return reach

    def closing_ok(self, low: float, high: float) -> np.ndarray:
        """(M, 2M) bool: the gap from position j back round to start s lies in [low, high]."""
        m = self.count
        closing = self.unrolled[:m, None] + TWO_PI - self.unrolled[None, :]
        return (closing >= low - _EPS) & (closing <= high + _EPS)

    def feasible_starts(self, n: int, low: float, high: float) -> np.ndarray:
        """(M,) bool: an N-point set with all gaps in [low, high] contains start s."""
        final = self.reachable(n - 1, low, high)[-1]
        return np.any(final & self.closing_ok(low, high), axis=1)


def _search(values: np.ndarray, test) -> float:
    """Smallest value in sorted `values` for which the monotone `test` holds (the last one
    must hold)."""
    lo, hi = 0, len(values) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if test(values[mid]):
            hi = mid
        else:
            lo = mid + 1
    return float(values[lo])


def choose_covering(yaws, confidences, frame_indices, n: int) -> CoverageChoice:
    """Choose min(n, M) of M candidates that best cover the circle of yaws.

    yaws: (M,) rad, finite (KeyframeSelector passes de-duplicated ones); confidences: (M,); frame_indices: (M,) int.
    Returns positions into the inputs in increasing wrapped-yaw order ((-pi, pi] order).
    """
    yaws = np.asarray(yaws, dtype=np.float64)
    confidences = np.asarray(confidences, dtype=np.float64)
    frame_indices = np.asarray(frame_indices, dtype=np.int64)
    if not (yaws.shape == confidences.shape == frame_indices.shape) or yaws.ndim != 1:
        raise ValueError(f"yaws {yaws.shape}, confidences {confidences.shape} and frame_indices "
                         f"{frame_indices.shape} must be equal 1-D shapes")
    if not (np.all(np.isfinite(yaws)) and np.all(np.isfinite(confidences))):
        raise ValueError("yaws and confidences must be finite")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    count = len(yaws)
    if count == 0:
        return CoverageChoice(np.zeros(0, np.int64), TWO_PI, TWO_PI)
    rank = _preference_order(confidences, frame_indices)
    if count <= n or n == 1:
        chosen = np.arange(count) if count <= n else np.array([int(np.argmin(rank))])
        return _finish(yaws, chosen)

    circle = _Circle(yaws)
    sorted_rank = rank[circle.order]
    distances = circle.unrolled[None, count:] - circle.unrolled[:count, None]
    candidates = np.unique(np.mod(distances, TWO_PI))
    candidates = np.append(candidates[candidates > _EPS], TWO_PI)

    best_high = _search(candidates, lambda high: circle.feasible_starts(n, 0.0, high).any())
    # From large to small (0 always holds): the first feasible one is the largest minimum gap.
    lows = np.append(candidates[candidates <= best_high + _EPS][::-1], 0.0)
    best_low = -_search(-lows, lambda low: circle.feasible_starts(n, -low, best_high).any())

    starts = circle.feasible_starts(n, best_low, best_high)
    start = int(np.flatnonzero(starts)[np.argmin(sorted_rank[starts])])
    reach = circle.reachable(n - 1, best_low, best_high)
    first, last = circle.windows(best_low, best_high)
    # Walk backwards from the closing point: at each step keep only positions that can still
    # complete the set, and take the most preferred of them.
    allowed = reach[-1][start] & circle.closing_ok(best_low, best_high)[start]
    path = []
    for step in range(n - 1, 0, -1):
        options = np.flatnonzero(allowed)
        position = int(options[np.argmin(sorted_rank[options % count])])
        path.append(position)
        allowed = np.zeros(2 * count, dtype=bool)
        allowed[first[position]: last[position] + 1] = True
        allowed &= reach[step - 1][start]
    chosen_sorted = np.array([start] + path[::-1]) % count
    return _finish(yaws, circle.order[chosen_sorted])


def _finish(yaws: np.ndarray, chosen: np.ndarray) -> CoverageChoice:
    wrapped = np.array([wrap_angle(yaw) for yaw in yaws[chosen]])
    chosen = chosen[np.argsort(wrapped, kind="stable")]
    gaps = circular_gaps(yaws[chosen])
    return CoverageChoice(positions=chosen.astype(np.int64), max_gap=float(gaps.max()),
                          min_gap=float(gaps.min()))
