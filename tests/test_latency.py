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
    np.testing.assert_allclose(report.stages["dynamics"], 40.0)
    np.testing.assert_allclose(report.stages["end_to_end"], [50.0, 50.0, 52.0, 50.0])
    np.testing.assert_allclose(report.stages["hps"], [10.0, 10.0, 10.0, 12.0, 10.0])
    np.testing.assert_allclose(report.processing["network"], 30.0)
