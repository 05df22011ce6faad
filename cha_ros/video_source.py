"""Node `camera`: plays a video file as a live camera.

Topics: pub `camera/image_raw` (sensor_msgs/Image rgb8, NEWEST_ONLY: a live camera keeps only
its newest frame) and `camera/camera_info` (sensor_msgs/CameraInfo, NEWEST_ONLY) with the same
stamp, the wall-clock time at which the frame is published (live stamps, no sim time).

Each timer tick (at `rate_hz`, or the video's own frame rate) publishes the next frame: a rate
other than the video's plays it faster or slower. Frames are decoded (and downscaled to
`max_size`, converted to rgb8 messages) ahead of time on a thread, so decoding does not jitter
the publishing; a tick whose frame is not decoded yet publishes nothing and counts as `late`
on /diagnostics. A looping video whose frames fit in `loop_cache_mb` is decoded once: later loops
publish the kept messages, so a short clip played for minutes costs what a camera driver's publishing
costs, not a video decoder's. The camera has no calibration: K follows from the assumed vertical field of
view (cha_core.hps's DEFAULT_VERTICAL_FOV_DEG, as hps assumes without CameraInfo), square
pixels, centred principal point. At the end of the video it starts over (`loop`) or the node
exits with code 0, as it does after `duration_s`.

    python -m cha_ros.video_source --ros-args -p video:=clip.mp4 -p max_size:=512
"""
from __future__ import annotations

import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG, assumed_intrinsics
from cha_ros.bag_player import declare_string_list
from cha_ros.conversions import array_to_image, camera_info_to_msg
from cha_ros.node_tools import NEWEST_ONLY, Diagnostics, declare, repo_path, run_node

DECODE_AHEAD = 8
"""Frames decoded ahead of publishing (≈ 0.27 s at 30 Hz, ~6 MB of 512² frames)."""


def scaled_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(width, height) shrunk, aspect kept, so that the longer side is at most max_size (0: unchanged)."""
    if max_size < 0:
        raise ValueError(f"max_size must be >= 0, got {max_size}")
    longer = max(width, height)
    if max_size == 0 or longer <= max_size:
        return width, height
    scale = max_size / longer
    return max(1, round(width * scale)), max(1, round(height * scale))


class VideoReader:
    """Decodes a video file with OpenCV into (H, W, 3) uint8 RGB frames of `size` (width, height).

    Raises ValueError when the file is missing, OpenCV cannot open it, or it has no frame."""

    def __init__(self, path: str | Path, max_size: int = 0):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"video file {self.path} does not exist")
        self._cv2 = cv2
        self._capture = self._open()
        self.fps = float(self._capture.get(cv2.CAP_PROP_FPS) or 0.0)
        ok, first = self._capture.read()
        if not ok or first is None or first.ndim != 3:
            self._capture.release()
            raise ValueError(f"video file {self.path} has no frame OpenCV can decode")
        self.source_size = (first.shape[1], first.shape[0])
        self.size = scaled_size(*self.source_size, max_size)
        self._first = first

    def _open(self):
        capture = self._cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise ValueError(f"OpenCV cannot open {self.path} as a video (not a video file, or an unsupported codec)")
        return capture

    def rewind(self) -> None:
        self._capture.release()
        self._capture = self._open()

    def read(self) -> np.ndarray | None:
        """The next frame (H, W, 3) uint8 RGB, or None at the end of the video."""
        if self._first is not None:
            bgr, self._first = self._first, None
        else:
            ok, bgr = self._capture.read()
            if not ok:
                return None
        if (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = self._cv2.resize(bgr, self.size, interpolation=self._cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[..., ::-1])

    def close(self) -> None:
        self._capture.release()


class VideoSource(Node):
    def __init__(self, **node_options):
        super().__init__("camera", **node_options)
        video = repo_path(declare(self, "video", "", "video file to play (absolute, or relative to the repository)"))
        self.rate_hz = float(declare(self, "rate_hz", 0.0, "frames published per second (0: the video's frame rate)"))
        self.loop = declare(self, "loop", True, "start over at the end of the video (else exit with code 0)")
        self.duration_s = float(declare(self, "duration_s", 0.0,
                                        "exit with code 0 after publishing for this many seconds (0: no limit)"))
        max_size = declare(self, "max_size", 0, "downscale so that the longer image side is at most this, px "
                                                "(0: as recorded)")
        vertical_fov_deg = float(declare(self, "assumed_vertical_fov_deg", DEFAULT_VERTICAL_FOV_DEG,
                                         "vertical field of view of the camera's K, deg (the video has no calibration)"))
        self.frame_id = declare(self, "frame_id", "camera", "frame_id of the images (camera optical frame)")
        self.loop_cache_bytes = 1e6 * float(declare(self, "loop_cache_mb", 256.0,
                                                    "a looping video whose frames fit in this many MB is decoded "
                                                    "once (0: decode every loop)"))
        self.wait_for = [(topic, int(count or 1)) for topic, _, count in
                         (entry.partition(":") for entry in declare_string_list(
                             self, "wait_for_subscribers",
                             "topics (`topic` or `topic:count`) that need subscribers before the first frame"))]
        self.wait_timeout_s = float(declare(self, "wait_timeout_s", 30.0,
                                            "longest wait for the wait_for_subscribers topics, s (then start anyway)"))
        self.diagnostics = Diagnostics(self)
        try:
            if not video:
                raise ValueError("parameter 'video' is required")
            if self.duration_s < 0:
                raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")
            self.reader = VideoReader(video, max_size)
            if self.rate_hz <= 0:
                if self.rate_hz < 0 or not self.reader.fps > 0:
                    raise ValueError(f"rate_hz {self.rate_hz}: need rate_hz > 0, or 0 with a video that states its "
                                     f"frame rate ({video} states {self.reader.fps})")
                self.rate_hz = self.reader.fps
            self.intrinsics = assumed_intrinsics(*self.reader.size, vertical_fov_deg)
        except ValueError as error:
            self.get_logger().fatal(str(error))
            raise SystemExit(2) from error
        self.wall_clock = Clock(clock_type=ClockType.SYSTEM_TIME)
        self.image_publisher = self.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
        self.info_publisher = self.create_publisher(CameraInfo, "camera/camera_info", NEWEST_ONLY)
        self.info = camera_info_to_msg(*self.reader.size, self.intrinsics, frame_id=self.frame_id)
        self.frames: queue.Queue[Image | None] = queue.Queue(maxsize=DECODE_AHEAD)
        self.stopping = threading.Event()
        self.published = self.late = self.loops = 0
        self.decode_ms = 0.0
        self.created = time.monotonic()
        self.started: float | None = None
        self.decoder = threading.Thread(target=self._decode, name="video_decoder", daemon=True)
        self.decoder.start()
        self.timer = self.create_timer(1.0 / self.rate_hz, self.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        width, height = self.reader.size
        self.get_logger().info(f"playing {video} ({self.reader.source_size[0]}x{self.reader.source_size[1]}, "
                               f"{self.reader.fps:g} fps) as {width}x{height} rgb8 at {self.rate_hz:g} Hz, "
                               f"fy {self.intrinsics[1, 1]:.1f} px (assumed {vertical_fov_deg:g} deg vertical FOV)")

    def _decode(self) -> None:
        """Decoder thread: fills `frames` with rgb8 messages (None at the end of a video that does not loop);
        the first pass's messages are kept while they fit in loop_cache_mb, and replayed if all of them did."""
        kept: list[Image] | None = [] if self.loop and self.loop_cache_bytes > 0 else None
        kept_bytes = 0
        while not self.stopping.is_set():
            started = time.perf_counter()
            rgb = self.reader.read()
            if rgb is None:
                if not self.loop:
                    self._put(None)
                    return
                self.loops += 1
                if kept:
                    self.get_logger().info(f"{len(kept)} frames ({kept_bytes / 1e6:.0f} MB) kept: later loops "
                                           f"are not decoded again")
                    self._replay(kept)
                    return
                self.reader.rewind()
                continue
            msg = array_to_image(rgb, frame_id=self.frame_id)
            self.decode_ms = 1e3 * (time.perf_counter() - started)
            if kept is not None:
                kept_bytes += len(msg.data)
                if kept_bytes <= self.loop_cache_bytes:
                    kept.append(msg)
                else:
                    kept = None
            self._put(msg)

    def _replay(self, kept: list[Image]) -> None:
        while not self.stopping.is_set():
            for msg in kept:
                self._put(msg)
            self.loops += 1

    def _put(self, item) -> None:
        while not self.stopping.is_set():
            try:
                self.frames.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def subscribers_ready(self) -> bool:
        if all(self.count_subscribers(topic) >= count for topic, count in self.wait_for):
            return True
        if time.monotonic() - self.created < self.wait_timeout_s:
            return False
        missing = [f"{topic} ({self.count_subscribers(topic)} of {count})" for topic, count in self.wait_for
                   if self.count_subscribers(topic) < count]
        self.diagnostics.warn(f"too few subscribers after {self.wait_timeout_s:.0f} s: {', '.join(missing)}; "
                              "starting anyway")
        return True

    def tick(self) -> None:
        if self.started is None:
            if not self.subscribers_ready():
                return
            self.started = time.monotonic()
        if self.duration_s > 0 and time.monotonic() - self.started >= self.duration_s:
            self.finish(f"duration_s {self.duration_s:g} reached")
            return
        try:
            msg = self.frames.get_nowait()
        except queue.Empty:
            self.late += 1
            return
        if msg is None:
            self.finish("end of the video")
            return
        stamp = self.wall_clock.now().to_msg()
        msg.header.stamp = self.info.header.stamp = stamp
        self.image_publisher.publish(msg)
        self.info_publisher.publish(self.info)
        self.published += 1
        self.diagnostics.ok(published=self.published, late=self.late, loops=self.loops,
                            decode_ms=f"{self.decode_ms:.1f}")

    def finish(self, reason: str) -> None:
        self.get_logger().info(f"{reason}: {self.published} frames published ({self.late} late ticks, "
                               f"{self.loops} loops); exiting")
        self.timer.cancel()
        self.stopping.set()
        rclpy.try_shutdown(context=self.context)

    def destroy_node(self) -> None:
        self.stopping.set()
        self.decoder.join(timeout=1.0)
        self.reader.close()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(VideoSource, argv)


if __name__ == "__main__":
    sys.exit(main())
