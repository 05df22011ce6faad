"""rerun_bridge node: shows a session in Rerun (layout and entities: cha_ros.rerun_scene).

Modes (`mode`): 'save' writes an .rrd file (`output`); 'serve' starts a web viewer
(`rerun --serve-web`, bound to 127.0.0.1 only) and streams to it; 'connect' streams
to an existing viewer at `url`.

Topics: sub `camera/image_raw` (sensor_msgs/Image, SENSOR_STREAM; logged as JPEG at most
`image_rate_hz`), `camera/camera_info` (sensor_msgs/CameraInfo, NEWEST_ONLY) and `body_params`
(cha_msgs/BodyParams, NEWEST_ONLY; K of pinhole estimates where no camera_info is published): the
pinhole that projects the avatar over the image; `keyframes` (cha_msgs/KeyframeSet, LATCHED),
`labelled_mesh` (cha_msgs/TriangleMesh with labels, LATCHED), `avatar` and `preview_avatar`
(cha_msgs/AvatarModel, LATCHED; the preview is a body-only avatar shown until the real one
arrives), `avatar_frame` (cha_msgs/AvatarFrame, NEWEST_ONLY: drawn with the model its
avatar_id/version names), `/diagnostics` (a text log, and the build progress of statuses with
`stage` and `progress` values).

In 'save' mode the bridge reports the .rrd size per minute of session (from its first data
message) on /diagnostics (`recording_mb_per_min`) and at shutdown.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import rerun as rr
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image

from cha_ros.conversions import get_message, header_stamp_ns
from cha_ros.node_tools import (LATCHED, NEWEST_ONLY, SENSOR_STREAM, Diagnostics, declare, declare_config, guarded,
                               run_node)
from cha_ros.rerun_scene import RerunScene, SceneSettings, mb_per_minute

MODES = ("save", "serve", "connect")
LOCALHOST = "127.0.0.1"
DIAGNOSTICS_QOS_DEPTH = 20
"""/diagnostics as its publishers offer it (reliable, volatile); every node reports at 1 Hz and at
once on a drop, so a queue of 20 holds a burst from the whole graph."""


class RerunBridge(Node):
    def __init__(self, **node_options):
        super().__init__("rerun_bridge", **node_options)
        self.mode = declare(self, "mode", "save", "'save' (.rrd file), 'serve' (web viewer on 127.0.0.1) "
                                                  "or 'connect' (existing viewer at `url`)")
        self.output = declare(self, "output", "out/demo.rrd", "the .rrd file written in 'save' mode")
        self.url = declare(self, "url", f"rerun+http://{LOCALHOST}:9876/proxy",
                           "gRPC url of the viewer in 'connect' mode")
        self.grpc_port = declare(self, "grpc_port", 9876, "gRPC port of the served viewer ('serve' mode)")
        self.web_port = declare(self, "web_port", 9090, "HTTP port of the served web viewer ('serve' mode)")
        settings = declare_config(self, SceneSettings)
        self.application_id = declare(self, "application_id", "cha_ros", "Rerun application id")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        self.diagnostics = Diagnostics(self)
        self.viewer_process: subprocess.Popen | None = None
        self.recording = rr.RecordingStream(self.application_id)
        self._open_sink()
        self.scene = RerunScene(self.recording, settings)
        self.first_message_s: float | None = None
        if settings.log_images:
            # serialized: the stamp decides first, and only the images the image rate logs are deserialized
            self.create_subscription(Image, "camera/image_raw", self._guarded("image", self.on_serialized_image),
                                     SENSOR_STREAM, raw=True)
        subscriptions = [(CameraInfo, "camera/camera_info", self.scene.camera_info, NEWEST_ONLY),
                         (get_message("cha_msgs/BodyParams"), "body_params", self.scene.body_params, NEWEST_ONLY),
                         (get_message("cha_msgs/KeyframeSet"), "keyframes", self.scene.keyframes, LATCHED),
                         (get_message("cha_msgs/TriangleMesh"), "labelled_mesh", self.scene.labelled_mesh, LATCHED),
                         (get_message("cha_msgs/AvatarModel"), "avatar", self.on_avatar, LATCHED),
                         (get_message("cha_msgs/AvatarModel"), "preview_avatar", self.scene.preview_avatar, LATCHED),
                         (get_message("cha_msgs/AvatarFrame"), "avatar_frame", self.on_avatar_frame, NEWEST_ONLY),
                         (DiagnosticArray, "/diagnostics", self.scene.diagnostics, DIAGNOSTICS_QOS_DEPTH)]
        for message_type, topic, callback, qos in subscriptions:
            self.create_subscription(message_type, topic, self._guarded(topic, callback), qos)

    @property
    def logged_frames(self) -> int:
        return self.scene.logged_frames

    def _guarded(self, what: str, callback):
        """guarded(callback), also noting when the session's first data message arrived."""
        def started(msg):
            if self.first_message_s is None and what != "/diagnostics":
                self.first_message_s = time.monotonic()
            callback(msg)
        return guarded(self.diagnostics, what, started)

    def _open_sink(self) -> None:
        if self.mode == "save":
            Path(self.output).parent.mkdir(parents=True, exist_ok=True)
            self.recording.save(self.output)
            self.get_logger().info(f"recording to {self.output}")
        elif self.mode == "connect":
            self.recording.connect_grpc(self.url)
            self.get_logger().info(f"streaming to {self.url}")
        else:
            # The SDK's own web server binds 0.0.0.0; the CLI takes a bind address.
            rerun_cli = Path(sys.executable).with_name("rerun")
            self.viewer_process = subprocess.Popen(
                [str(rerun_cli), "--serve-web", "--bind", LOCALHOST, "--port", str(self.grpc_port),
                 "--web-viewer-port", str(self.web_port)],
                start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            url = f"rerun+http://{LOCALHOST}:{self.grpc_port}/proxy"
            self.recording.connect_grpc(url)
            self.get_logger().info(f"web viewer at http://{LOCALHOST}:{self.web_port}/?url={url}")

    def recording_rate(self) -> tuple[int, float, float] | None:
        """(bytes written, session seconds, MB per minute) of the .rrd file ('save' mode, after the
        first message); None otherwise."""
        if self.mode != "save" or self.first_message_s is None or not os.path.exists(self.output):
            return None
        size = os.path.getsize(self.output)
        seconds = time.monotonic() - self.first_message_s
        return size, seconds, mb_per_minute(size, seconds)

    def on_serialized_image(self, data: bytes) -> None:
        if self.scene.image_due(header_stamp_ns(data)):
            self.scene.image(deserialize_message(data, Image))

    def on_avatar(self, msg) -> None:
        self.scene.avatar(msg)
        self.get_logger().info(f"avatar {msg.avatar_id!r} v{msg.version}")

    def on_avatar_frame(self, msg) -> None:
        self.scene.avatar_frame(msg)
        rate = self.recording_rate()
        self.diagnostics.ok("logging", frames=self.scene.logged_frames, meshes=self.scene.logged_meshes,
                            images=self.scene.logged_images,
                            **({} if rate is None else {"recording_mb": f"{rate[0] / 1e6:.1f}",
                                                        "recording_mb_per_min": f"{rate[2]:.1f}"}))

    def destroy_node(self) -> None:
        self.recording.flush()
        self.recording.disconnect()
        rate = self.recording_rate()
        if rate is not None:
            summary = (f"{self.output}: {rate[0] / 1e6:.1f} MB in {rate[1] / 60:.2f} min = {rate[2]:.1f} MB/min, "
                       f"{self.scene.logged_frames} avatar frames, {self.scene.logged_images} images")
            if self.context.ok():
                self.get_logger().info(summary)
            else:  # after Ctrl-C the context is gone and rosout with it
                print(f"[rerun_bridge] {summary}", file=sys.stderr)
        if self.viewer_process is not None and self.viewer_process.poll() is None:
            os.killpg(self.viewer_process.pid, signal.SIGTERM)
            try:
                self.viewer_process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.viewer_process.pid, signal.SIGKILL)
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(RerunBridge, argv)


if __name__ == "__main__":
    sys.exit(main())
