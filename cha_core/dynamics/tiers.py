"""Quality tiers of the live path and the deadline controller that picks one per frame.

A tier says how much of each garment the network simulates and how many global-optimisation
iterations follow. A tier below full simulates a nested subset of the garment's vertices (the
first `simulated_fraction` of a farthest-point ordering of the rest mesh, so a tier's vertices
include every lower tier's) and carries the others by their simulated neighbours' deviation from
the skinned pose (VertexSubset.expand): the network is resolution-agnostic (its graphs are KNN
graphs on the vertices), so a smaller subset is the same physics on a coarser sampling.

The controller keeps the frame's processing time (the dynamics node's whole callback) under
`budget_fraction` of the frame time. It starts at `start_tier` (default the cheapest, so a new
stream is smooth from its first frame and the quality rises as the measured cost allows); `step_down_after` frames over budget in a row move one tier
down; `step_up_after` frames with headroom in a row (the current tier's recent cost under
`headroom` × budget and the next tier's estimate within budget) try one tier up. A tier tried up
that is left again within `step_up_after` frames doubles the wait before the next try (up to
`max_step_up_after`), so a machine that cannot afford it is not probed every second.
`cha bench tiers` prints each tier's ms and its ε_g / ε_e against the best tier.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from cha_core.config import setting
from cha_core.dynamics.graph import farthest_point_sampling

COST_SMOOTHING = 0.2  # weight of a new frame in a tier's running cost estimate
MIN_SIMULATED_VERTICES = 16


@dataclass(frozen=True)
class QualityTier:
    """name; simulated_fraction in (0, 1]: share of each garment's vertices the network simulates;
    global_iterations >= 0: cap on the global optimisation's Gauss–Newton iterations."""

    name: str
    simulated_fraction: float
    global_iterations: int


@dataclass(frozen=True)
class DeadlineConfig:
    """The live path's tiers (best first) and the controller's rule (module docstring)."""

    enabled: bool = setting(True, "pick the quality tier per frame from the measured frame cost (off: the "
                                  "first tier, or fixed_tier, always)")
    fixed_tier: str = setting("", "run this tier on every frame (benches, deterministic replay); '' = controlled")
    start_tier: str = setting("", "the controlled tier of the first frame ('' = the cheapest: a new avatar streams "
                                  "smoothly at once and steps up as the measured cost allows)")
    tier_names: tuple[str, ...] = setting(("full+global", "full", "half", "quarter", "eighth"),
                                          "quality tiers, best first")
    tier_fractions: tuple[float, ...] = setting((1.0, 1.0, 0.5, 0.25, 0.125),
                                                "share of each garment's vertices the network simulates, per tier")
    tier_global_iterations: tuple[int, ...] = setting((2, 0, 0, 0, 0),
                                                      "global-optimisation iterations per tier (capped by "
                                                      "global_opt.iterations)")
    budget_fraction: float = setting(0.8, "processing budget of a frame as a share of the frame time")
    headroom: float = setting(0.7, "step up only while the current tier costs under this share of the budget")
    step_down_after: int = setting(2, "frames over budget in a row before one tier down")
    step_up_after: int = setting(30, "frames with headroom in a row before trying one tier up")
    max_step_up_after: int = setting(960, "longest wait before trying a tier up again (after failed tries), frames")

    def __post_init__(self) -> None:
        self.validate()

    def tiers(self) -> tuple[QualityTier, ...]:
        return tuple(QualityTier(name, float(fraction), int(iterations)) for name, fraction, iterations
                     in zip(self.tier_names, self.tier_fractions, self.tier_global_iterations))

    def validate(self) -> None:
        counts = {len(self.tier_names), len(self.tier_fractions), len(self.tier_global_iterations)}
        if len(counts) != 1 or not self.tier_names:
            raise ValueError(f"tier_names, tier_fractions and tier_global_iterations must be non-empty and of one "
                             f"length, got {len(self.tier_names)}, {len(self.tier_fractions)}, "
                             f"{len(self.tier_global_iterations)}")
        if len(set(self.tier_names)) != len(self.tier_names):
            raise ValueError(f"tier names must be unique, got {self.tier_names}")
        for tier in self.tiers():
            if not (np.isfinite(tier.simulated_fraction) and 0.0 < tier.simulated_fraction <= 1.0):
                raise ValueError(f"tier {tier.name!r}: simulated fraction must lie in (0, 1], got "
                                 f"{tier.simulated_fraction}")
            if tier.global_iterations < 0:
                raise ValueError(f"tier {tier.name!r}: global iterations must be >= 0, got {tier.global_iterations}")
        for name in ("fixed_tier", "start_tier"):
            if getattr(self, name) and getattr(self, name) not in self.tier_names:
                raise ValueError(f"{name} {getattr(self, name)!r} is not one of {self.tier_names}")
        for name, upper in (("budget_fraction", 10.0), ("headroom", 1.0)):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0.0 < value <= upper):
                raise ValueError(f"{name} out of range (0, {upper:g}]: {value}")
        if self.step_down_after < 1 or self.step_up_after < 1 or self.max_step_up_after < self.step_up_after:
            raise ValueError("step_down_after, step_up_after >= 1 and max_step_up_after >= step_up_after required")


class DeadlineController:
    """Picks the tier of the next frame from the measured cost of the frames before (module docstring).

    tier / index: the tier to run now; observe(ms) after each frame at that tier."""

    def __init__(self, config: DeadlineConfig, frame_time_s: float):
        if not (np.isfinite(frame_time_s) and frame_time_s > 0):
            raise ValueError(f"frame_time_s must be finite and > 0, got {frame_time_s}")
        config.validate()
        self.config = config
        self.tiers = config.tiers()
        self.budget_ms = 1e3 * config.budget_fraction * frame_time_s
        if config.fixed_tier:
            self.index = config.tier_names.index(config.fixed_tier)
        elif not config.enabled:
            self.index = 0
        else:
            self.index = config.tier_names.index(config.start_tier) if config.start_tier else len(self.tiers) - 1
        self._cost: dict[int, float] = {}
        self._over = self._under = 0
        self._frames_at_tier = 0
        self._tried_up = False
        self._wait = config.step_up_after

    @property
    def controlled(self) -> bool:
        return self.config.enabled and not self.config.fixed_tier

    @property
    def tier(self) -> QualityTier:
        return self.tiers[self.index]

    def cost_ms(self, index: int) -> float | None:
        """Running cost estimate of tier `index`, ms (None: not run yet)."""
        return self._cost.get(index)

    def _estimate(self, index: int) -> float:
        """Cost of tier `index`: its running estimate, else the current tier's scaled by the simulated share."""
        if index in self._cost:
            return self._cost[index]
        current = self._cost.get(self.index, 0.0)
        return current * self.tiers[index].simulated_fraction / self.tier.simulated_fraction

    def observe(self, ms: float) -> None:
        """Record the processing time of a frame at the current tier and choose the next frame's tier."""
        if not np.isfinite(ms) or ms < 0:
            raise ValueError(f"frame time must be finite and >= 0, got {ms}")
        previous = self._cost.get(self.index)
        self._cost[self.index] = ms if previous is None else (1 - COST_SMOOTHING) * previous + COST_SMOOTHING * ms
        self._frames_at_tier += 1
        if not self.controlled:
            return
        config = self.config
        if ms > self.budget_ms:
            self._over, self._under = self._over + 1, 0
            if self._over >= config.step_down_after and self.index < len(self.tiers) - 1:
                if self._tried_up and self._frames_at_tier <= config.step_up_after:
                    self._wait = min(2 * self._wait, config.max_step_up_after)  # the tier tried up failed
                self._move(self.index + 1)
            return
        self._over = 0
        if self._tried_up and self._frames_at_tier > config.step_up_after:
            self._tried_up, self._wait = False, config.step_up_after  # the tier tried up holds
        upper = self.index - 1
        if upper >= 0 and self._cost[self.index] < config.headroom * self.budget_ms and \
                self._estimate(upper) <= self.budget_ms:
            self._under += 1
            if self._under >= self._wait:
                self._move(upper)
        else:
            self._under = 0

    def _move(self, index: int) -> None:
        self._tried_up = index < self.index
        self.index = index
        self._over = self._under = self._frames_at_tier = 0


class VertexSubset:
    """The simulated vertices of one garment at one tier and the map back to all of them.

    rows (S,): indices into the garment's V vertices (nested across tiers: the first S of one
    farthest-point ordering); expand(simulated (S, 3), skinned (V, 3)) -> (V, 3): the simulated
    rows as they are, the others at their skinned position plus the inverse-distance-weighted
    deviation (x − skinned) of their `neighbours` nearest simulated vertices in the rest pose.
    """

    def __init__(self, rows: np.ndarray, rest_vertices: np.ndarray, neighbours: int = 4):
        rest = np.asarray(rest_vertices, np.float64)
        self.rows = np.asarray(rows, np.int64)
        self.vertex_count = len(rest)
        self.full = len(self.rows) == self.vertex_count
        if self.full:
            self.weights = None
            return
        k = min(neighbours, len(self.rows))
        distance, nearest = cKDTree(rest[self.rows]).query(rest, k)
        distance, nearest = distance.reshape(len(rest), k), nearest.reshape(len(rest), k)
        weight = 1.0 / np.maximum(distance, 1e-6) ** 2
        weight[self.rows] = 0.0
        weight[self.rows, 0] = 1.0  # a simulated vertex is its own nearest (distance 0): itself only
        weight /= weight.sum(axis=1, keepdims=True)
        self.weights = sparse.csr_matrix((weight.ravel().astype(np.float32),
                                          (np.repeat(np.arange(len(rest)), k), nearest.ravel())),
                                         shape=(len(rest), len(self.rows)))

    @classmethod
    def nested(cls, rest_vertices: np.ndarray, fractions: tuple[float, ...]) -> dict[float, "VertexSubset"]:
        """{fraction: VertexSubset} for each distinct fraction, all prefixes of one farthest-point ordering."""
        rest = np.asarray(rest_vertices, np.float64)
        counts = {f: len(rest) if f >= 1.0 else max(MIN_SIMULATED_VERTICES, int(round(f * len(rest))))
                  for f in set(fractions)}
        partial = [count for count in counts.values() if count < len(rest)]
        order = farthest_point_sampling(rest, max(partial)) if partial else np.arange(len(rest))
        return {f: cls(np.arange(len(rest)) if count >= len(rest) else order[:count], rest)
                for f, count in counts.items()}

    def expand(self, simulated: np.ndarray, skinned: np.ndarray) -> np.ndarray:
        simulated = np.asarray(simulated, np.float32)
        if self.full:
            return simulated
        skinned = np.asarray(skinned, np.float32)
        if simulated.shape != (len(self.rows), 3) or skinned.shape != (self.vertex_count, 3):
            raise ValueError(f"expand needs simulated ({len(self.rows)}, 3) and skinned ({self.vertex_count}, 3), "
                             f"got {simulated.shape} and {skinned.shape}")
        return skinned + self.weights @ (simulated - skinned[self.rows])
