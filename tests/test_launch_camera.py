"""`cha launch --camera-topic T` on real photographs: MediaPipe HPS -> body driver -> avatar frames."""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO

PHOTO = Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.mark.skipif(not PHOTO.exists(), reason="Debian opencv-doc (messi5.jpg) is installed by scripts/install_mediapipe.sh")
def test_live_camera_topic_streams_avatar_frames(ros_env, rclpy_context, executor, tmp_path):
    import cv2
    from cha_msgs.msg import AvatarFrame
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from cha_ros.bag import BagReader
    from cha_ros.conversions import array_to_image, avatar_frame_vertices, stamp_to_ns
    from cha_ros.node_tools import NEWEST_ONLY

    command = [str(REPO / ".venv/bin/cha"), "launch", str(REPO / "config/graph_saved_avatar.yaml"),
               "--camera-topic", "/test_camera/image", "--timeout", "420",
               "--set", f"recorder.output={tmp_path / 'session'}",
               "--set", f"rerun_bridge.output={tmp_path / 'live.rrd'}"]
    graph = subprocess.Popen(command, cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)
    node = Node("test_camera", context=rclpy_context)
    publisher = node.create_publisher(Image, "/test_camera/image", NEWEST_ONLY)
    received = []
    node.create_subscription(AvatarFrame, "/avatar_frame", received.append, NEWEST_ONLY)
    executor.add_node(node)
    photo = np.ascontiguousarray(cv2.imread(str(PHOTO))[..., ::-1])
    try:
        # generous bounds: the graph's processes start in seconds on a quiet machine, far slower on a loaded one
        deadline = time.monotonic() + 180
        while node.count_subscribers("/test_camera/image") < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert node.count_subscribers("/test_camera/image") >= 2, "hps and recorder subscribe"
        while node.count_subscribers("/avatar_frame") < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        # The photo at 5 Hz until two avatar frames came back (the second one tracked from the
        # first), however long MediaPipe takes to load and run here, within a generous bound.
        deadline = time.monotonic() + 120
        while len(received) < 2 and time.monotonic() < deadline:
            publisher.publish(array_to_image(photo, node.get_clock().now().to_msg(), "camera"))
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
    finally:
        os.killpg(graph.pid, 2)
        output, _ = graph.communicate(timeout=30)
    assert graph.returncode == 0, output[-3000:]
    assert len(received) >= 2, f"no avatar frames from the photo within 120 s\n{output[-3000:]}"
    recorded = {stamp_to_ns(BagReader.deserialize(t, raw).header.stamp)
                for _, t, _, raw in BagReader(tmp_path / "session").messages(["/avatar_frame"])}
    assert {stamp_to_ns(frame.header.stamp) for frame in received} <= recorded
    for frame in received:
        body, garments = avatar_frame_vertices(frame)
        assert np.all(np.isfinite(body)) and len(garments) == 2
        # MediaPipe places the person in front of the camera (optical frame: z forward).
        assert 0.5 < body[:, 2].mean() < 20.0
