"""Keyframe selection: yaw from global_orient, exact coverage choice, streaming selector."""
import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cha_core.selection import (KeyframeSelector, RebuildConfig, RebuildPolicy, Selection, SelectorConfig,
                                choose_covering, circular_gaps,
                                view_name, wrap_angle, yaw_from_global_orient)

FACING_CAMERA = Rotation.from_rotvec([math.pi, 0.0, 0.0])
"""Upright body facing the camera in the optical frame: body +y -> -y_cam, +z -> -z_cam."""


def camera_orient(yaw_deg: float, tilt_deg: float = 0.0) -> np.ndarray:
    """Axis-angle of a body turned by yaw about the camera's up axis (-y_cam), leaning
    forward by tilt (about its own x axis)."""
    turn = Rotation.from_rotvec([0.0, -math.radians(yaw_deg), 0.0])
    lean = Rotation.from_rotvec([math.radians(tilt_deg), 0.0, 0.0])
    return (turn * FACING_CAMERA * lean).as_rotvec()


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 90.0, -90.0, 179.0, -150.0])
def test_camera_yaw_recovers_turn_about_up_axis(yaw_deg):
    assert math.degrees(yaw_from_global_orient(camera_orient(yaw_deg))) == pytest.approx(yaw_deg, abs=1e-9)
    # Leaning forward does not change the yaw.
    assert math.degrees(yaw_from_global_orient(camera_orient(yaw_deg, tilt_deg=35.0))) == pytest.approx(
        yaw_deg, abs=1e-9)


def test_world_yaw_is_rotation_about_plus_y():
    for yaw_deg in (0.0, 45.0, -120.0):
        orient = Rotation.from_rotvec([0.0, math.radians(yaw_deg), 0.0]).as_rotvec()
        assert math.degrees(yaw_from_global_orient(orient, "world")) == pytest.approx(yaw_deg, abs=1e-9)
    # The same rotation read in the camera frame is a body seen from behind, upside down.
    assert abs(yaw_from_global_orient(np.zeros(3), "camera")) == pytest.approx(math.pi)


def test_yaw_rejects_undefined_and_bad_input():
    with pytest.raises(ValueError, match="straight up or down"):
        yaw_from_global_orient([math.pi / 2, 0.0, 0.0])  # +z body axis -> -y_cam (up)
    with pytest.raises(ValueError, match="NaN"):
        yaw_from_global_orient([math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="frame convention"):
        yaw_from_global_orient([0.0, 0.0, 0.0], "ned")


def test_wrap_and_view_names():
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert [view_name(math.radians(d)) for d in (3, 90, -90, 180, -170, 40)] == [
        "front", "right side", "left side", "back", "back", "front-right"]


def brute_force(yaws, n):
    best = None
    for combo in itertools.combinations(range(len(yaws)), n):
        gaps = circular_gaps(yaws[list(combo)])
        key = (round(gaps.max(), 9), -round(gaps.min(), 9))
        best = key if best is None or key < best else best
    return best


def test_choose_covering_matches_brute_force():
    rng = np.random.default_rng(7)
    for trial in range(120):
        m, n = int(rng.integers(3, 10)), int(rng.integers(2, 6))
        if m <= n:
            continue
        yaws = rng.uniform(-math.pi, math.pi, m) if trial % 2 else rng.uniform(-0.5, 2.0, m)
        choice = choose_covering(yaws, rng.uniform(0.5, 1.0, m), np.arange(m), n)
        assert len(choice.positions) == n
        assert (round(choice.max_gap, 9), -round(choice.min_gap, 9)) == brute_force(yaws, n)


def test_choose_covering_ties_prefer_confidence_then_earlier_frame():
    yaws = np.radians([0.0, 90.0, 180.0, 270.0])
    # Two optimal pairs (max gap 180°): {0°, 180°} and {90°, 270°}.
    choice = choose_covering(yaws, np.array([0.6, 0.9, 0.6, 0.7]), np.arange(4), 2)
    assert sorted(choice.positions.tolist()) == [1, 3]
    choice = choose_covering(yaws, np.full(4, 0.8), np.array([5, 9, 2, 7]), 2)
    assert sorted(choice.positions.tolist()) == [0, 2]  # contains frame 2, the earliest


def test_choose_covering_with_repeated_yaws():
    yaws = np.radians([10.0, 10.0, 10.0, 200.0])
    choice = choose_covering(yaws, np.array([0.7, 0.9, 0.8, 0.6]), np.arange(4), 2)
    assert sorted(choice.positions.tolist()) == [1, 3]
    assert math.degrees(choice.max_gap) == pytest.approx(190.0)
    choice = choose_covering(yaws[:3], np.ones(3), np.arange(3), 2)
    assert len(choice.positions) == 2 and choice.min_gap == pytest.approx(0.0, abs=1e-9)


def test_choose_covering_output_is_in_increasing_yaw_order():
    yaws = np.radians([170.0, -170.0, 10.0, -100.0, 100.0])
    choice = choose_covering(yaws, np.ones(5), np.arange(5), 5)
    assert np.degrees(yaws[choice.positions]).tolist() == pytest.approx([-170.0, -100.0, 10.0, 100.0, 170.0])
    assert math.degrees(choice.max_gap) == pytest.approx(110.0)
    assert math.degrees(choice.min_gap) == pytest.approx(20.0)


def feed(selector, yaws_deg, confidence=0.9):
    for index, yaw in enumerate(yaws_deg):
        selector.add(index, index * 33_333_333, math.radians(yaw), confidence)
        if selector.ready():
            return index
    return None


def test_full_turn_at_30fps_gives_five_frames_72_degrees_apart():
    # One turn in 10 s at 30 fps: 1.2° per frame.
    selector = KeyframeSelector(SelectorConfig(coverage_tolerance_deg=0.0))
    ready_at = feed(selector, [i * 1.2 - 180.0 for i in range(300)])
    selection = selector.select()
    assert ready_at is not None and ready_at < 300
    assert len(selection.indices) == 5
    gaps = np.degrees(circular_gaps(np.array(selection.yaws)))
    assert gaps == pytest.approx(np.full(5, 72.0), abs=2.5)
    assert math.degrees(selection.max_gap) <= 72.0 + 1e-6
    assert selection.complete
    for yaw, reason in zip(selection.yaws, selection.reasons):
        assert reason.startswith(f"{view_name(yaw)}, yaw={math.degrees(yaw):+.0f}°")
    assert all("fills the gap between" in reason for reason in selection.reasons)
    assert selection.yaws == sorted(selection.yaws)


def test_partial_sweep_is_not_ready_and_spreads_over_the_seen_arc():
    selector = KeyframeSelector(SelectorConfig(max_frames=1000))
    assert feed(selector, [i * 0.5 for i in range(361)]) is None  # 0°..180° only
    selection = selector.select()
    assert not selection.complete
    assert math.degrees(selection.max_gap) == pytest.approx(180.0, abs=4.0)
    # The other four gaps split the seen half turn evenly (45° each).
    gaps = sorted(np.degrees(circular_gaps(np.array(selection.yaws))))
    assert gaps[:4] == pytest.approx([45.0] * 4, abs=4.0)


def test_ready_after_max_frames_without_coverage():
    selector = KeyframeSelector(SelectorConfig(max_frames=50))
    assert feed(selector, [10.0 + 0.2 * i for i in range(100)]) == 49


def test_all_identical_yaws_keep_one_frame_the_most_confident():
    selector = KeyframeSelector(SelectorConfig(max_frames=20))
    for index in range(10):
        selector.add(index, index, 0.3, 0.7 if index != 6 else 0.95)
    assert not selector.ready()
    selection = selector.select()
    assert selection.indices == [6]
    assert selection.max_gap == pytest.approx(2 * math.pi)
    assert selection.reasons[0].endswith("the only view")


def test_identical_yaw_and_confidence_keeps_the_earlier_frame():
    selector = KeyframeSelector()
    assert selector.add(3, 0, 1.0, 0.8)
    assert not selector.add(4, 1, 1.0 + math.radians(1.0), 0.8)
    assert selector.candidate_indices == [3]


def test_fewer_frames_than_n_and_low_confidence_ignored():
    selector = KeyframeSelector(SelectorConfig(min_confidence=0.5))
    assert selector.add(0, 0, 0.0, 0.9)
    assert selector.add(1, 1, 2.0, 0.9)
    assert not selector.add(2, 2, -2.0, 0.2)
    assert not selector.ready()
    selection = selector.select()
    assert selection.indices == [0, 1]
    assert selection.frames_seen == 3


def test_invalid_input_rejected():
    selector = KeyframeSelector()
    with pytest.raises(ValueError, match="finite"):
        selector.add(0, 0, math.nan, 0.9)
    with pytest.raises(ValueError, match="finite"):
        selector.add(0, 0, 0.1, math.inf)
    with pytest.raises(ValueError, match="outside"):
        selector.add(0, 0, 0.1, 1.5)
    with pytest.raises(ValueError, match="no frame"):
        selector.select()
    with pytest.raises(ValueError, match="num_keyframes"):
        KeyframeSelector(SelectorConfig(num_keyframes=0))
    with pytest.raises(ValueError, match="finite"):
        choose_covering(np.array([0.0, np.nan]), np.ones(2), np.arange(2), 1)


def test_candidates_stay_bounded_on_a_long_stream():
    selector = KeyframeSelector(SelectorConfig(dedupe_tolerance_deg=4.0, max_frames=10**6))
    rng = np.random.default_rng(1)
    for index in range(3000):
        selector.add(index, index, float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.5, 1.0)))
    assert len(selector.candidate_indices) <= 90
    assert selector.select().complete


def looped_turns(policy: RebuildPolicy, selector: KeyframeSelector, loops: int) -> list[tuple[int, Selection]]:
    """A turn-around video looped, as a live HPS sees it (yaw jitter ±3°, confidence 0.6-1.0):
    (loop, selection) of every set the policy publishes."""
    rng = np.random.default_rng(3)
    published, index = [], 0
    for loop in range(loops):
        for frame in range(300):   # one turn in 10 s at 30 fps
            yaw = math.radians(frame * 1.2 - 180.0 + rng.uniform(-3.0, 3.0))
            selector.add(index, index, yaw, float(rng.uniform(0.6, 1.0)))
            index += 1
            if policy.wants_frames and selector.ready() and policy.should_publish(selection := selector.select()):
                policy.published(selection)
                published.append((loop, selection))
    return published


def test_rebuild_policy_publishes_one_set_per_person_over_repeated_turns():
    """The first complete set is published; later loops only swap in near-equal frames and publish
    nothing (a 2° margin, as before, rebuilt in the second loop); a rebuild request starts over."""
    selector, policy = KeyframeSelector(), RebuildPolicy(5)
    published = looped_turns(policy, selector, loops=3)
    assert [loop for loop, _ in published] == [0]
    first = published[0][1]
    assert first.complete and math.degrees(first.max_gap) == pytest.approx(81.0, abs=0.1)
    # a complete set is within 10° of the best possible 72°: no set can shrink its gap by 15°
    assert not policy.wants_frames
    small_margin = looped_turns(RebuildPolicy(5, RebuildConfig(min_gap_reduction_deg=2.0)), KeyframeSelector(), 3)
    assert [loop for loop, _ in small_margin] == [0, 0, 1]
    assert math.degrees(small_margin[-1][1].max_gap) == pytest.approx(72.7, abs=0.1)

    policy.request_rebuild()
    selector.reset()
    assert policy.wants_frames and selector.frames_seen == 0 and not selector.candidate_indices
    assert feed(selector, [i * 1.2 - 180.0 for i in range(300)]) is not None
    assert policy.should_publish(selector.select())


def test_rebuild_policy_replaces_an_incomplete_set_only_when_the_gap_shrinks_by_the_margin():
    policy = RebuildPolicy(4, RebuildConfig(min_gap_reduction_deg=15.0))
    selector = KeyframeSelector(SelectorConfig(num_keyframes=4, max_frames=50))
    # Half a turn seen when max_frames forces the first set: 0°, 59°, 118°, 176°.
    assert feed(selector, [i * 180.0 / 49 for i in range(50)]) == 49
    first = selector.select()
    assert not first.complete and math.degrees(first.max_gap) == pytest.approx(183.7, abs=0.1)
    assert policy.should_publish(first)
    policy.published(first)
    assert policy.wants_frames                      # 180° - 90° leaves room for a 15° gain

    def offer(yaw_deg: float, index: int) -> Selection:
        selector.add(index, index, math.radians(yaw_deg), 0.9)
        return selector.select()

    slightly_better = offer(-170.0, 100)            # -170°, 0°, 59°, 118°: 183.7° -> 170°, less than 15°
    assert math.degrees(slightly_better.max_gap) == pytest.approx(170.0)
    assert not policy.should_publish(slightly_better)
    better = offer(-110.0, 101)                     # -110°, 0°, 81°, 162°: the gap 110°
    assert math.degrees(better.max_gap) == pytest.approx(110.0)
    assert policy.should_publish(better)
    policy.published(better)
    assert policy.published_gap == better.max_gap


def test_rebuild_policy_without_republishing_and_bad_config():
    policy = RebuildPolicy(5, RebuildConfig(republish_on_improvement=False))
    selector = KeyframeSelector(SelectorConfig(max_frames=10))
    feed(selector, [0.0] * 10)
    only_front = selector.select()
    assert policy.should_publish(only_front)
    policy.published(only_front)
    assert not policy.wants_frames
    feed(selector, [i * 1.2 - 180.0 for i in range(300)])
    assert not policy.should_publish(selector.select())
    policy.request_rebuild()
    assert policy.wants_frames and policy.should_publish(selector.select())
    with pytest.raises(ValueError, match="min_gap_reduction_deg"):
        RebuildPolicy(5, RebuildConfig(min_gap_reduction_deg=0.0))
    with pytest.raises(ValueError, match="num_keyframes"):
        RebuildPolicy(0)
