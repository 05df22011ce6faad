"""Quality tiers of the live path: the deadline controller's rule, nested vertex subsets and their
expansion, and the animator running the tier the controller picks."""
from __future__ import annotations

import numpy as np
import pytest

from cha_core.avatar import load_avatar
from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator
from cha_core.dynamics.tiers import DeadlineConfig, DeadlineController, VertexSubset
from helpers import REPO
from test_dynamics_runtime import FRAME, tiny_dynamics, walk

TIERS = dict(tier_names=("best", "middle", "low"), tier_fractions=(1.0, 0.5, 0.25), tier_global_iterations=(2, 0, 0))


def controller(**settings) -> DeadlineController:
    return DeadlineController(DeadlineConfig(**{**TIERS, "step_down_after": 2, "step_up_after": 3, "start_tier": "best",
                                                **settings}), frame_time_s=0.1)  # budget 80 ms


def test_the_controller_starts_at_the_cheapest_tier_and_steps_up_while_it_has_headroom():
    deadline = DeadlineController(DeadlineConfig(**TIERS, step_up_after=3), frame_time_s=0.1)
    assert deadline.tier.name == "low"
    for _ in range(3):
        deadline.observe(10.0)
    assert deadline.tier.name == "middle"  # 10 ms < 0.7 x 80, middle estimated at 20 ms
    for _ in range(3):
        deadline.observe(15.0)
    assert deadline.tier.name == "best"


def test_frames_over_budget_step_down_one_tier_at_a_time_and_stop_at_the_last():
    deadline = controller()
    assert deadline.budget_ms == pytest.approx(80.0) and deadline.tier.name == "best"
    deadline.observe(90.0)
    assert deadline.tier.name == "best"  # one late frame is not enough
    deadline.observe(95.0)
    assert deadline.tier.name == "middle"
    for _ in range(6):
        deadline.observe(200.0)
    assert deadline.tier.name == "low"


def test_headroom_steps_up_and_a_failed_try_doubles_the_wait():
    deadline = controller()
    for _ in range(2):
        deadline.observe(100.0)
    assert deadline.tier.name == "middle"
    for _ in range(2):
        deadline.observe(30.0)  # 30 < 0.7 x 80, and best is estimated at 100 > 80 ms: stays
    assert deadline.tier.name == "middle" and deadline.cost_ms(0) > 80.0
    deadline = controller()
    deadline.observe(100.0)
    deadline.observe(30.0)  # best's running cost: 0.8 x 100 + 0.2 x 30 = 86 ms
    for _ in range(2):
        deadline.observe(100.0)
    assert deadline.tier.name == "middle"
    deadline._cost[0] = 60.0  # best's cost estimate is back within budget
    for _ in range(3):
        deadline.observe(20.0)
    assert deadline.tier.name == "best"
    for _ in range(2):
        deadline.observe(120.0)  # the try fails at once
    assert deadline.tier.name == "middle"
    deadline._cost[0] = 60.0
    for step in range(6):
        assert deadline.tier.name == "middle", f"stepped up after {step} frames: the wait was not doubled"
        deadline.observe(20.0)
    assert deadline.tier.name == "best"


def test_a_fixed_tier_or_a_disabled_controller_never_moves():
    for deadline, expected in ((controller(fixed_tier="low"), "low"), (controller(enabled=False), "best")):
        for _ in range(10):
            deadline.observe(1000.0)
        assert deadline.tier.name == expected and deadline.cost_ms(deadline.index) > 500.0


@pytest.mark.parametrize("settings, message", [
    (dict(tier_fractions=(1.0, 0.5)), "of one length"),
    (dict(tier_fractions=(1.0, 0.0, 0.25)), "simulated fraction must lie in (0, 1]"),
    (dict(tier_names=("a", "a", "b")), "unique"),
    (dict(fixed_tier="nope"), "not one of"),
    (dict(start_tier="nope"), "start_tier 'nope' is not one of"),
    (dict(tier_global_iterations=(2, -1, 0)), "global iterations must be >= 0"),
    (dict(budget_fraction=float("nan")), "budget_fraction out of range"),
])
def test_bad_tier_settings_are_rejected(settings, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        DeadlineConfig(**{**TIERS, **settings})


def test_nan_frame_times_are_rejected():
    with pytest.raises(ValueError, match="finite"):
        controller().observe(float("nan"))


def test_subsets_are_nested_and_expansion_carries_the_deviation():
    rng = np.random.default_rng(3)
    rest = rng.uniform(-0.3, 0.3, (400, 3))
    subsets = VertexSubset.nested(rest, (1.0, 0.5, 0.25, 0.125))
    assert subsets[1.0].full and len(subsets[0.5].rows) == 200 and len(subsets[0.125].rows) == 50
    assert np.array_equal(subsets[0.5].rows[:100], subsets[0.25].rows)  # one farthest-point order
    assert np.array_equal(subsets[0.25].rows[:50], subsets[0.125].rows)
    skinned = rest.astype(np.float32) + np.float32(0.01)
    subset = subsets[0.25]
    shift = np.array([0.02, -0.01, 0.005], np.float32)
    expanded = subset.expand(skinned[subset.rows] + shift, skinned)
    assert np.allclose(expanded, skinned + shift, atol=1e-6)  # a uniform deviation reaches every vertex
    moved = skinned[subset.rows].copy()
    moved[0] += (0.0, 0.1, 0.0)
    expanded = subset.expand(moved, skinned)
    assert np.allclose(expanded[subset.rows], moved)  # simulated vertices as simulated
    far = np.linalg.norm(rest - rest[subset.rows[0]], axis=1) > 0.3
    assert np.allclose(expanded[far], skinned[far], atol=1e-6)  # a local deviation stays local
    with pytest.raises(ValueError, match="expand needs"):
        subset.expand(moved[:-1], skinned)


@pytest.fixture(scope="module")
def avatar():
    return load_avatar(REPO / "bags" / "demo_avatar.npz")


def test_the_animator_runs_the_tier_the_controller_picks(avatar):
    # A budget no machine meets: every frame is late, so the controller walks down to the last tier.
    deadline = DeadlineConfig(**TIERS, budget_fraction=1e-6, step_down_after=1, start_tier="best")
    animator = GarmentAnimator(AnimatorConfig(solver="network+global", up=(0.0, 1.0, 0.0), deadline=deadline),
                               tiny_dynamics())
    animator.set_avatar(avatar)
    frames = [animator.animate(walk(index), index * FRAME) for index in range(6)]
    assert frames[0].tier is None  # the start: garments from the skinned pose, no network
    assert [frame.tier for frame in frames[1:4]] == ["best", "middle", "low"] and frames[-1].tier == "low"
    assert "global_opt" in frames[1].stage_ms and "global_opt" not in frames[2].stage_ms
    assert frames[3].effects[1].startswith("tier: low (0.25 of the vertices simulated")
    assert frames[2].plan_changed and frames[3].plan_changed and not frames[5].plan_changed
    for frame in frames:
        assert all(g.shape == s.mesh.vertices.shape and np.all(np.isfinite(g))
                   for g, s in zip(frame.garments, avatar.garments))
    low = animator._states
    assert all(len(state.x_current) == round(0.25 * len(garment.mesh.vertices))
               for state, garment in zip(low.values(), avatar.garments))
