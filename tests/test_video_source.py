"""The `camera` node (cha_ros.video_source) on a tiny video written with cv2.VideoWriter."""
from __future__ import annotations

import time

import numpy as np
import pytest

from cha_ros.video_source import VideoReader, scaled_size

FRAMES = 10
WIDTH, HEIGHT = 80, 60


def gray_level(index: int) -> int:
    return 10 + 20 * index


@pytest.fixture
def video(tmp_path):
    """10 frames of 80x60 at 20 fps: the left half red, the right half gray at gray_level(frame)."""
    import cv2

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for index in range(FRAMES):
        bgr = np.full((HEIGHT, WIDTH, 3), gray_level(index), np.uint8)
        bgr[:, : WIDTH // 2] = (0, 0, 255)
        writer.write(bgr)
    writer.release()
    return path


def right_half_level(rgb: np.ndarray) -> float:
    return float(rgb[:, 3 * rgb.shape[1] // 4 :].mean())


def test_scaled_size_keeps_the_aspect_and_bounds_the_longer_side():
    assert scaled_size(1920, 1080, 512) == (512, 288)
    assert scaled_size(1080, 1920, 512) == (288, 512)
    assert scaled_size(640, 480, 0) == (640, 480)
    assert scaled_size(400, 300, 512) == (400, 300)
    with pytest.raises(ValueError, match="max_size"):
        scaled_size(640, 480, -1)


def test_reader_decodes_every_frame_as_rgb_downscaled(video):
    reader = VideoReader(video, max_size=40)
    assert reader.fps == pytest.approx(20.0) and reader.source_size == (WIDTH, HEIGHT) and reader.size == (40, 30)
    frames = []
    while (frame := reader.read()) is not None:
        frames.append(frame)
    reader.close()
    assert len(frames) == FRAMES
    for index, frame in enumerate(frames):
        assert frame.shape == (30, 40, 3) and frame.dtype == np.uint8
        left = frame[:, :15].reshape(-1, 3).mean(axis=0)
        assert left[0] > 200 and left[1] < 40 and left[2] < 40, "the red half is red in RGB order"
        assert abs(right_half_level(frame) - gray_level(index)) < 8


def test_missing_and_unreadable_files_raise_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        VideoReader(tmp_path / "absent.mp4")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n" * 100)
    with pytest.raises(ValueError, match=str(text)):
        VideoReader(text)


def _spin(executor, seconds: float, until=lambda: False) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        executor.spin_once(timeout_sec=0.02)


@pytest.mark.ros
def test_node_publishes_the_video_with_wall_stamps_and_the_assumed_camera(video, rclpy_context, executor):
    """The node waits for its subscriber, then publishes the 10 frames in order (rgb8, 40x30),
    each with a CameraInfo of the same stamp and the assumed-FOV K, and exits at the end."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, Image

    from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG, assumed_intrinsics
    from cha_ros.conversions import image_to_array, stamp_to_ns
    from cha_ros.node_tools import RELIABLE_QUEUE
    from cha_ros.video_source import VideoSource

    source = VideoSource(context=rclpy_context, parameter_overrides=[
        Parameter("video", value=str(video)), Parameter("rate_hz", value=25.0), Parameter("loop", value=False),
        Parameter("max_size", value=40), Parameter("wait_for_subscribers", value=["/camera/image_raw:1"])])
    executor.add_node(source)
    _spin(executor, 0.5)
    assert source.published == 0, "no frame before the image topic has a subscriber"
    images, infos = [], {}
    listener = Node("listener", context=rclpy_context)
    # A queue, not newest-only: the test checks every frame, whatever the executor's timing.
    listener.create_subscription(Image, "/camera/image_raw", images.append, RELIABLE_QUEUE)
    listener.create_subscription(CameraInfo, "/camera/camera_info",
                                 lambda msg: infos.setdefault(stamp_to_ns(msg.header.stamp), msg), RELIABLE_QUEUE)
    executor.add_node(listener)
    before_ns = time.time_ns()
    _spin(executor, 30.0, until=lambda: not rclpy_context.ok())
    after_ns = time.time_ns()
    assert not rclpy_context.ok(), "the node ends (shuts its context down) at the end of a video without loop"
    assert source.published == FRAMES and len(images) == FRAMES
    stamps = [stamp_to_ns(msg.header.stamp) for msg in images]
    assert before_ns <= stamps[0] and stamps[-1] <= after_ns and np.all(np.diff(stamps) > 0)
    for index, msg in enumerate(images):
        assert (msg.encoding, msg.width, msg.height, msg.header.frame_id) == ("rgb8", 40, 30, "camera")
        assert abs(right_half_level(image_to_array(msg)) - gray_level(index)) < 8
    assert set(stamps) <= set(infos)
    info = infos[stamps[0]]
    assert (info.width, info.height) == (40, 30)
    np.testing.assert_allclose(np.reshape(info.k, (3, 3)), assumed_intrinsics(40, 30, DEFAULT_VERTICAL_FOV_DEG))
    # 50 deg vertical FOV over 30 rows: fy = 15 / tan(25 deg)
    assert info.k[4] == pytest.approx(15.0 / np.tan(np.deg2rad(25.0)))


@pytest.mark.ros
@pytest.mark.parametrize("cache_mb", [0.0, 256.0])
def test_node_loops_the_video_until_duration(video, rclpy_context, executor, cache_mb):
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from cha_ros.conversions import image_to_array
    from cha_ros.node_tools import RELIABLE_QUEUE
    from cha_ros.video_source import VideoSource

    levels = []
    listener = Node("listener", context=rclpy_context)
    listener.create_subscription(Image, "/camera/image_raw",
                                 lambda msg: levels.append(right_half_level(image_to_array(msg))), RELIABLE_QUEUE)
    source = VideoSource(context=rclpy_context, parameter_overrides=[
        Parameter("video", value=str(video)), Parameter("rate_hz", value=50.0), Parameter("duration_s", value=0.6),
        Parameter("loop_cache_mb", value=cache_mb)])
    executor.add_node(listener)
    executor.add_node(source)
    _spin(executor, 30.0, until=lambda: not rclpy_context.ok())
    assert not rclpy_context.ok(), "duration_s ends the node"
    assert source.loops >= 1
    # after the last frame the video starts over: the gray level falls back to frame 0's
    wrap = next(i for i in range(1, len(levels)) if levels[i] < levels[i - 1] - 100)
    assert abs(levels[wrap] - gray_level(0)) < 8 and abs(levels[wrap - 1] - gray_level(FRAMES - 1)) < 8
    # kept or decoded again, every loop shows the same frames
    assert levels[wrap:wrap + FRAMES] == levels[wrap - FRAMES:wrap] or len(levels) < wrap + FRAMES


@pytest.mark.ros
def test_node_refuses_a_missing_video(tmp_path, rclpy_context):
    from rclpy.parameter import Parameter

    from cha_ros.video_source import VideoSource

    with pytest.raises(SystemExit) as error:
        VideoSource(context=rclpy_context, parameter_overrides=[Parameter("video", value=str(tmp_path / "no.mp4"))])
    assert error.value.code == 2
