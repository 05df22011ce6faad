"""Latency analysis of a recorded session, including a bag played twice (repeated stamps)."""
from __future__ import annotations

import numpy as np
import pytest

from cha_ros.bag import BagWriter
from cha_ros.conversions import array_to_image, body_params_to_msg, get_message, ns_to_stamp
from cha_ros.latency import analyse_session
from cha_core.body.smplx_layout import SmplxParams

pytestmark = pytest.mark.ros

FRAME_NS = 33_000_000


def _frame(stamp_ns: int, network_ms: float):
    frame = get_message("cha_msgs/AvatarFrame")()
    frame.header.stamp = ns_to_stamp(stamp_ns)
    frame.stage_names, frame.stage_ms = ["network"], [network_ms]
    return frame


def test_two_pass_session_matches_frames_to_their_own_pass(tmp_path):
    """Pass 1 (no avatar yet) streams images and parameters only; pass 2 replays the same stamps
    60 s later and is animated 40 ms after each parameter message. The latencies are those of
    pass 2, not 60 s, and pass 1 does not count as dropped frames."""
    stamps = [1_000_000_000 + i * FRAME_NS for i in range(5)]
    with BagWriter(tmp_path / "session") as bag:
        bag.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        bag.add_topic("/body_params", "cha_msgs/msg/BodyParams")
        bag.add_topic("/avatar_frame", "cha_msgs/msg/AvatarFrame")
        for replay_start, animated in ((5_000_000_000, False), (65_000_000_000, True)):
            for index, stamp in enumerate(stamps):
                published = replay_start + stamp + (2_000_000 if index == 3 else 0)  # one late image
                bag.write_message("/camera/image_raw", array_to_image(np.zeros((2, 2, 3), np.uint8),
                                                                      ns_to_stamp(stamp)), published)
                bag.write_message("/body_params", body_params_to_msg(SmplxParams(), ns_to_stamp(stamp)),
                                  published + 10_000_000)
                if animated and index != 2:   # one frame dropped
                    bag.write_message("/avatar_frame", _frame(stamp, 30.0), published + 50_000_000)
    report = analyse_session(tmp_path / "session")
    assert report.images == 5 and report.frames == 4 and report.dropped == 1
    assert report.network == 4 and report.bridged == 0
    np.testing.assert_allclose(report.stages["dynamics"], 40.0)
    np.testing.assert_allclose(report.stages["end_to_end"], [50.0, 50.0, 52.0, 50.0])
    np.testing.assert_allclose(report.stages["hps"], [10.0, 10.0, 10.0, 12.0, 10.0])
    np.testing.assert_allclose(report.processing["network"], 30.0)


def _avatar_frame(stamp_ns: int, stage_names: list[str], effects: list[str], avatar_id: str = "demo"):
    frame = get_message("cha_msgs/AvatarFrame")()
    frame.header.stamp = ns_to_stamp(stamp_ns)
    frame.avatar_id = avatar_id
    frame.stage_names, frame.stage_ms = stage_names, [5.0] * len(stage_names)
    frame.effects = effects
    return frame


def test_frames_are_counted_as_network_bridged_or_dropped_with_their_tier(tmp_path):
    """A live session (stamps = publish times) of 8 images 100 ms apart: a body-only preview
    frame, a dropped image, then the avatar arrives (0.25 s after the first image) and frames
    come from the network, the skinning bridge, or nowhere; tiers from the `tier: NAME` effect."""
    start = 7_000_000_000
    frames = {  # image index: (stage names, effects, avatar id)
        0: (["body"], [], "preview_body"),
        3: (["network", "global"], ["tier: full", "collision: on"], "demo"),
        4: (["skinning"], ["catch-up: 1 frame(s) missing", "tier: lite"], "demo"),
        5: (["network"], ["gravity only"], "demo"),
        7: (["network", "global"], ["tier: full"], "demo"),
    }
    with BagWriter(tmp_path / "session") as bag:
        bag.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        bag.add_topic("/avatar", "cha_msgs/msg/AvatarModel", qos="latched")
        bag.add_topic("/avatar_frame", "cha_msgs/msg/AvatarFrame")
        for index in range(8):
            stamp = start + index * 100_000_000
            bag.write_message("/camera/image_raw", array_to_image(np.zeros((2, 2, 3), np.uint8), ns_to_stamp(stamp)),
                              stamp + 1_000_000)
            if index == 2:
                bag.write_message("/avatar", get_message("cha_msgs/AvatarModel")(), start + 250_000_000)
            if index in frames:
                bag.write_message("/avatar_frame", _avatar_frame(stamp, *frames[index]), stamp + (20 + index) * 1_000_000)
    report = analyse_session(tmp_path / "session", live_stamps=True)
    assert (report.images, report.frames, report.network, report.bridged, report.dropped) == (8, 5, 3, 2, 3)
    assert report.counts_line() == ("frames: 8 images in, 5 avatar frames out: 3 animated by the network (37.5 %), "
                                    "2 bridged (25.0 %); 3 dropped (37.5 %)")
    timeline = report.timeline
    assert timeline.tiers == [None, "full", "lite", None, "full"]
    np.testing.assert_array_equal(timeline.network, [False, True, False, True, True])
    np.testing.assert_allclose(timeline.end_to_end_ms, [20.0, 23.0, 24.0, 25.0, 27.0])
    # arrivals after the first image's (at start + 1 ms)
    np.testing.assert_allclose(timeline.t_s, [0.019, 0.322, 0.423, 0.524, 0.726])
    np.testing.assert_allclose(report.avatar_arrivals_s, [0.249])
    assert report.duration_s == pytest.approx(0.7)
    # before the avatar one frame (the preview); after it three until 0.7 s and the fourth at 0.726 s
    assert report.output_rate(0.0, 0.249) == pytest.approx(1 / 0.249)
    assert report.output_rate(0.249, 0.7) == pytest.approx(3 / 0.451)
    assert report.output_rate(0.249, 0.8, network_only=True) == pytest.approx(3 / 0.551)


def test_live_session_without_avatar_frames_counts_every_image_as_dropped(tmp_path):
    """Live input (the avatar still being built): no passes to skip, all 3 images are dropped."""
    with BagWriter(tmp_path / "session") as bag:
        bag.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        for index in range(3):
            stamp = 9_000_000_000 + index * FRAME_NS
            bag.write_message("/camera/image_raw", array_to_image(np.zeros((2, 2, 3), np.uint8), ns_to_stamp(stamp)),
                              stamp + 2_000_000)
    report = analyse_session(tmp_path / "session", live_stamps=True)
    assert (report.images, report.frames, report.dropped) == (3, 0, 3)
    assert report.duration_s == pytest.approx(2 * FRAME_NS * 1e-9)
    assert len(report.stages["end_to_end"]) == 0 and report.timeline.tiers == []
