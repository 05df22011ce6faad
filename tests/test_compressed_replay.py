"""A bag whose camera images the recorder stored only as JPEG replays as raw sensor_msgs/Image."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO, spin_until

from cha_ros.bag import BagWriter
from cha_ros.bag_player import decoded_image_topics

COMPRESSED = ("sensor_msgs/msg/CompressedImage", "default")
RAW = ("sensor_msgs/msg/Image", "default")


def test_only_compressed_topics_without_a_raw_twin_are_decoded():
    assert decoded_image_topics({"/cam/image_raw/compressed": COMPRESSED, "/other/compressed": COMPRESSED,
                                 "/other": RAW, "/depth/compressed": ("std_msgs/msg/String", "default")}) == {
        "/cam/image_raw/compressed": "/cam/image_raw"}


@pytest.mark.ros
def test_player_publishes_compressed_only_images_decoded_on_the_raw_topic(rclpy_context, executor, ros_env,
                                                                         tmp_path):
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from cha_ros.conversions import array_to_image, image_to_array, ns_to_stamp, stamp_to_ns
    from cha_ros.image_codec import compress_image
    from cha_ros.node_tools import RELIABLE_QUEUE

    rows, cols = np.mgrid[0:48, 0:64]
    frames = [np.stack([rows * 4, cols * 3, np.full_like(rows, 40 * i)], axis=-1).astype(np.uint8) for i in range(3)]
    bag = tmp_path / "compressed_only"
    with BagWriter(bag, {"/camera/image_raw/compressed": COMPRESSED}) as writer:
        for index, pixels in enumerate(frames):
            stamp_ns = 1_000_000_000 + index * 50_000_000
            writer.write_message("/camera/image_raw/compressed",
                                 compress_image(array_to_image(pixels, ns_to_stamp(stamp_ns)), 95), stamp_ns)
    received = []
    listener = Node("listener", context=rclpy_context)
    listener.create_subscription(Image, "/camera/image_raw", received.append, RELIABLE_QUEUE)
    executor.add_node(listener)
    player = subprocess.Popen(
        [sys.executable, "-m", "cha_ros.bag_player", "--ros-args", "-p", f"bag:={bag}", "-p", "publish_clock:=false",
         "-p", "start_delay_s:=0.5", "-p", "wait_for_subscribers:=[/camera/image_raw]",
         "-p", "topics:=[/camera/image_raw]"], cwd=REPO, env=ros_env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    try:
        assert spin_until(executor, lambda: len(received) == len(frames), timeout=60.0), player.stdout.read()[-2000:]
        assert player.wait(timeout=30) == 0
    finally:
        if player.poll() is None:
            player.kill()
    assert [stamp_to_ns(msg.header.stamp) for msg in received] == [1_000_000_000, 1_050_000_000, 1_100_000_000]
    for msg, pixels in zip(received, frames):
        assert msg.encoding == "rgb8" and (msg.height, msg.width) == pixels.shape[:2]
        assert np.abs(image_to_array(msg).astype(int) - pixels).mean() < 2.0
