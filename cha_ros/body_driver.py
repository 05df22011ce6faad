"""body_driver node: poses the current avatar with each frame's body parameters.

Topics: sub `avatar` (cha_msgs/AvatarModel, LATCHED), sub `body_params`
(cha_msgs/BodyParams, NEWEST_ONLY); pub `avatar_frame` (cha_msgs/AvatarFrame,
NEWEST_ONLY) with the posed body and garments (skinning baseline) and pub
`avatar_marker` (visualization_msgs/Marker TRIANGLE_LIST, decimated preview at
`marker_rate_hz`).
"""
from __future__ import annotations

import sys
import time

import torch
from rclpy.node import Node
from visualization_msgs.msg import Marker

from cha_core.drive.poser import AvatarPoser
from cha_ros.conversions import avatar_frame_to_msg, avatar_from_msg, body_params_from_msg, get_message
from cha_ros.marker import AvatarMarkerBuilder
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, Diagnostics, declare, guarded, run_node

STAGE_NAME = "body_driver"
NO_AVATAR_WARN_PERIOD_S = 2.0
READY_MESSAGE = "ready: waiting for `avatar` and `body_params`"


class BodyDriver(Node):
    def __init__(self, **node_options):
        super().__init__("body_driver", **node_options)
        self.marker_rate_hz = declare(self, "marker_rate_hz", 5.0,
                                      "rate of the avatar_marker preview, Hz (0 = no marker)")
        self.marker_max_triangles = declare(self, "marker_max_triangles", 6000,
                                            "triangle budget of the marker preview (body + garments)")
        self.default_frame_id = declare(self, "frame_id", "world",
                                        "frame_id of the output when body_params carry none")
        torch_threads = declare(self, "torch_threads", 1,
                                "torch intra-op threads (per-frame tensors are tiny: 2 threads on a "
                                "loaded 2-core machine took 44 ms/frame against 1.6 ms with 1)")
        if torch_threads > 0:
            torch.set_num_threads(torch_threads)
        self.diagnostics = Diagnostics(self)
        self.poser: AvatarPoser | None = None
        self.marker_builder: AvatarMarkerBuilder | None = None
        self.avatar_key: tuple[str, int] | None = None
        self.received_frames = 0
        self.published_frames = 0
        self.pending_marker = None
        self.last_no_avatar_warning = -float("inf")
        self.frame_publisher = self.create_publisher(get_message("cha_msgs/AvatarFrame"), "avatar_frame",
                                                     NEWEST_ONLY)
        self.create_subscription(get_message("cha_msgs/AvatarModel"), "avatar",
                                 guarded(self.diagnostics, "avatar", self.on_avatar), LATCHED)
        self.create_subscription(get_message("cha_msgs/BodyParams"), "body_params",
                                 guarded(self.diagnostics, "body_params", self.on_body_params), NEWEST_ONLY)
        if self.marker_rate_hz > 0:
            self.marker_publisher = self.create_publisher(Marker, "avatar_marker", NEWEST_ONLY)
            self.create_timer(1.0 / self.marker_rate_hz, self.publish_marker)
        self.get_logger().info(READY_MESSAGE)

    def on_avatar(self, msg) -> None:
        key = (msg.avatar_id, int(msg.version))
        if key == self.avatar_key:
            return
        avatar = avatar_from_msg(msg)
        self.poser = AvatarPoser(avatar)
        self.marker_builder = AvatarMarkerBuilder(avatar, self.marker_max_triangles)
        self.avatar_key = key
        self.pending_marker = None
        self.get_logger().info(
            f"avatar {key[0]!r} v{key[1]}: {len(avatar.body.vertices)} body vertices, "
            f"{len(avatar.garments)} garments, marker {self.marker_builder.triangle_count} triangles")
        self.diagnostics.ok("avatar received", avatar_id=key[0], avatar_version=key[1])

    def on_body_params(self, msg) -> None:
        start = time.perf_counter()
        frame_index = self.received_frames
        self.received_frames += 1
        if self.poser is None:
            now = time.monotonic()
            if now - self.last_no_avatar_warning >= NO_AVATAR_WARN_PERIOD_S:
                self.last_no_avatar_warning = now
                self.diagnostics.warn(f"no avatar yet: dropping body_params frame {frame_index} "
                                      f"(waiting for `avatar`)")
            return
        params = body_params_from_msg(msg)
        body, garments = self.poser.pose(params)
        frame_id = msg.header.frame_id or self.default_frame_id
        elapsed_ms = (time.perf_counter() - start) * 1e3
        out = avatar_frame_to_msg(self.poser.avatar, frame_index, body, garments, [STAGE_NAME], [elapsed_ms],
                                  msg.header.stamp, frame_id)
        self.frame_publisher.publish(out)
        self.published_frames += 1
        self.pending_marker = (body, garments, msg.header.stamp, frame_id)
        self.diagnostics.ok("streaming", frames=self.published_frames, last_ms=f"{elapsed_ms:.2f}")

    def publish_marker(self) -> None:
        if self.pending_marker is None or self.marker_builder is None:
            return
        body, garments, stamp, frame_id = self.pending_marker
        self.pending_marker = None
        self.marker_publisher.publish(self.marker_builder.build(body, garments, stamp, frame_id))


def main(argv: list[str] | None = None) -> int:
    return run_node(BodyDriver, argv)


if __name__ == "__main__":
    sys.exit(main())
