"""rerun_bridge node: logs the camera, keyframes and posed avatar to Rerun.

Modes (`mode`): 'save' writes an .rrd file (`output`); 'serve' starts a web viewer
(`rerun --serve-web`, bound to 127.0.0.1 only) and streams to it; 'connect' streams
to an existing viewer at `url`.

Topics: sub `camera/image_raw` (sensor_msgs/Image, SENSOR_STREAM), `keyframes`
(cha_msgs/KeyframeSet, LATCHED), `labelled_mesh` (cha_msgs/TriangleMesh with labels, LATCHED),
`avatar` (cha_msgs/AvatarModel, LATCHED), `avatar_frame` (cha_msgs/AvatarFrame, NEWEST_ONLY).

Entities: camera/image, keyframes/<i> (+ keyframes/<i>/yaw text), canonical/labelled_mesh (the
segmented reconstruction in the canonical frame, vertex colours by class), avatar/body,
avatar/garments/<name> (Mesh3D with vertex normals), timings/<stage> (Scalars, ms).
Timelines: `frame` (frame_index of the latest avatar frame) and `stamp`
(capture stamp of the message).
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
from rclpy.node import Node
from sensor_msgs.msg import Image

from cha_core.drive.mesh_ops import VertexNormals
from cha_ros.conversions import (avatar_frame_vertices, avatar_from_msg, get_message, image_to_array, mesh_from_msg,
                                 stamp_to_ns)
from cha_ros.marker import label_colors, mesh_colors
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, SENSOR_STREAM, Diagnostics, declare, guarded, run_node

MODES = ("save", "serve", "connect")
LOCALHOST = "127.0.0.1"


def downscale(pixels: np.ndarray, max_side: int) -> np.ndarray:
    """(H, W, 3) image shrunk (area filter) so that its longer side is at most max_side."""
    longest = max(pixels.shape[:2])
    if max_side <= 0 or longest <= max_side:
        return pixels
    scale = max_side / longest
    size = (max(1, round(pixels.shape[1] * scale)), max(1, round(pixels.shape[0] * scale)))
    return cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)


class _AvatarTopology:
    """Faces, colours and normal estimators of one avatar's meshes (body, then garments)."""

    def __init__(self, msg):
        avatar = avatar_from_msg(msg)
        self.key = (avatar.avatar_id, avatar.version)
        meshes = [avatar.body] + [garment.mesh for garment in avatar.garments]
        self.paths = ["avatar/body"] + [f"avatar/garments/{garment.name}" for garment in avatar.garments]
        self.faces = [mesh.faces.astype(np.uint32) for mesh in meshes]
        self.vertex_counts = [len(mesh.vertices) for mesh in meshes]
        self.normals = [VertexNormals(mesh.faces, len(mesh.vertices)) for mesh in meshes]
        self.colors = [tuple(int(round(255 * c)) for c in rgba) for rgba in mesh_colors(len(avatar.garments))]
        self.logged_topology = False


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
        self.log_images = declare(self, "log_images", True, "log camera and keyframe images")
        self.image_max_side = declare(self, "image_max_side", 640,
                                      "images are downscaled to this longer side, px (0 = full size)")
        self.application_id = declare(self, "application_id", "cha_ros", "Rerun application id")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        self.diagnostics = Diagnostics(self)
        self.viewer_process: subprocess.Popen | None = None
        self.recording = rr.RecordingStream(self.application_id)
        self._open_sink()
        self.topology: _AvatarTopology | None = None
        self.frame_index = 0
        self.logged_frames = 0
        if self.log_images:
            self.create_subscription(Image, "camera/image_raw",
                                     guarded(self.diagnostics, "image", self.on_image), SENSOR_STREAM)
        self.create_subscription(get_message("cha_msgs/KeyframeSet"), "keyframes",
                                 guarded(self.diagnostics, "keyframes", self.on_keyframes), LATCHED)
        self.create_subscription(get_message("cha_msgs/TriangleMesh"), "labelled_mesh",
                                 guarded(self.diagnostics, "labelled_mesh", self.on_labelled_mesh), LATCHED)
        self.create_subscription(get_message("cha_msgs/AvatarModel"), "avatar",
                                 guarded(self.diagnostics, "avatar", self.on_avatar), LATCHED)
        self.create_subscription(get_message("cha_msgs/AvatarFrame"), "avatar_frame",
                                 guarded(self.diagnostics, "avatar_frame", self.on_avatar_frame), NEWEST_ONLY)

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

    def _set_time(self, stamp) -> None:
        self.recording.set_time("frame", sequence=self.frame_index)
        self.recording.set_time("stamp", timestamp=np.datetime64(stamp_to_ns(stamp), "ns"))

    def on_image(self, msg) -> None:
        pixels = downscale(image_to_array(msg), self.image_max_side)
        self._set_time(msg.header.stamp)
        self.recording.log("camera/image", rr.Image(pixels))

    def on_keyframes(self, msg) -> None:
        count = len(msg.yaw)
        if len(msg.images) != count or len(msg.reasons) != count:
            raise ValueError(f"KeyframeSet has {len(msg.images)} images, {count} yaws and "
                             f"{len(msg.reasons)} reasons; they must match")
        images = [downscale(image_to_array(image), self.image_max_side) for image in msg.images] \
            if self.log_images else []
        self._set_time(msg.header.stamp)
        self.recording.log("keyframes", rr.Clear(recursive=True))
        for index in range(count):
            if images:
                self.recording.log(f"keyframes/{index}", rr.Image(images[index]))
            self.recording.log(f"keyframes/{index}/yaw", rr.TextDocument(
                f"yaw {math.degrees(msg.yaw[index]):.1f} deg: {msg.reasons[index]}"))
        self.get_logger().info(f"logged {count} keyframes")

    def on_labelled_mesh(self, msg) -> None:
        mesh = mesh_from_msg(msg)
        if mesh.labels is None:
            raise ValueError("labelled_mesh carries no labels")
        colors = label_colors(mesh.labels, mesh.class_names)
        self._set_time(msg.header.stamp)
        self.recording.log("canonical/labelled_mesh", rr.Mesh3D(
            vertex_positions=mesh.vertices, triangle_indices=mesh.faces.astype(np.uint32), vertex_colors=colors))
        self.get_logger().info(f"logged the labelled canonical mesh ({len(mesh.vertices)} vertices)")

    def on_avatar(self, msg) -> None:
        if self.topology is not None and self.topology.key == (msg.avatar_id, int(msg.version)):
            return
        self.topology = _AvatarTopology(msg)
        self.get_logger().info(f"avatar {msg.avatar_id!r} v{msg.version}: {len(self.topology.paths)} meshes")

    def on_avatar_frame(self, msg) -> None:
        topology = self.topology
        if topology is None or topology.key != (msg.avatar_id, int(msg.avatar_version)):
            raise ValueError(f"frame of avatar {msg.avatar_id!r} v{msg.avatar_version} but the current "
                             f"avatar is {None if topology is None else topology.key}")
        body, garments = avatar_frame_vertices(msg)
        vertices = [body, *garments]
        if [len(v) for v in vertices] != topology.vertex_counts:
            raise ValueError(f"frame vertex counts {[len(v) for v in vertices]} differ from the avatar's "
                             f"{topology.vertex_counts}")
        if len(msg.stage_names) != len(msg.stage_ms):
            raise ValueError(f"{len(msg.stage_names)} stage names but {len(msg.stage_ms)} timings")
        self.frame_index = int(msg.frame_index)
        self._set_time(msg.header.stamp)
        for path, positions, normals, faces, color in zip(topology.paths, vertices, topology.normals,
                                                          topology.faces, topology.colors):
            if topology.logged_topology:
                # Same topology as the last logged frame: send only what moves.
                self.recording.log(path, rr.Mesh3D.from_fields(vertex_positions=positions,
                                                               vertex_normals=normals(positions)))
            else:
                self.recording.log(path, rr.Mesh3D(vertex_positions=positions, triangle_indices=faces,
                                                   vertex_normals=normals(positions), albedo_factor=color))
        topology.logged_topology = True
        for stage, ms in zip(msg.stage_names, msg.stage_ms):
            self.recording.log(f"timings/{stage}", rr.Scalars(float(ms)))
        self.logged_frames += 1
        self.diagnostics.ok("logging", frames=self.logged_frames)

    def destroy_node(self) -> None:
        self.recording.flush()
        self.recording.disconnect()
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
