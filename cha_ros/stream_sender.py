"""stream_sender node: codes each animated frame into the compact telepresence stream.

Topics: sub `avatar` (cha_msgs/AvatarModel, LATCHED), sub `body_params` (cha_msgs/BodyParams,
STREAM_QOS: the pose of each frame, paired with its avatar_frame by header.stamp), sub
`avatar_frame` (cha_msgs/AvatarFrame, NEWEST_ONLY: a sender that falls behind skips frames rather
than queueing them and adding latency); pub `avatar_stream` (cha_msgs/AvatarStream,
STREAM_QOS): ~2 kB per frame instead of AvatarFrame's ~270 kB.

The algorithm is cha_core.stream.StreamEncoder (its StreamConfig fields are this node's
parameters); a new avatar id/version starts a new stream with a keyframe. A frame of another
avatar version is dropped with its reason; a frame whose body_params have not arrived yet waits
for them (up to `pairing_depth` frames, then it is dropped with its reason).
"""
from __future__ import annotations

import sys
import time
from collections import OrderedDict

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cha_core.stream import CODEC_NAME, StreamConfig, StreamEncoder
from cha_ros.conversions import avatar_frame_vertices, avatar_from_msg, body_params_from_msg, get_message, stamp_to_ns
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, Diagnostics, declare, declare_config, guarded, run_node

STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
"""The compact stream and its inputs: reliable (a lost predicted frame costs the receiver every
frame up to the next keyframe) with a short queue: frames are ~2 kB, and a receiver that lags a
few frames still gets each one instead of only the newest."""
NO_AVATAR_WARN_PERIOD_S = 2.0


class StreamSender(Node):
    def __init__(self, **node_options):
        super().__init__("stream_sender", **node_options)
        self.config = declare_config(self, StreamConfig)
        self.pairing_depth = declare(self, "pairing_depth", 60,
                                     "body_params kept to pair with the avatar_frame of the same stamp, and "
                                     "avatar_frames kept waiting for theirs")
        self.diagnostics = Diagnostics(self)
        self.encoder: StreamEncoder | None = None
        self.params_by_stamp: OrderedDict[int, object] = OrderedDict()
        self.frames_waiting: OrderedDict[int, object] = OrderedDict()
        self.sent_frames = 0
        self.sent_bytes = 0
        self.last_no_avatar_warning = -float("inf")
        self.stream_message = get_message("cha_msgs/AvatarStream")
        self.publisher = self.create_publisher(self.stream_message, "avatar_stream", STREAM_QOS)
        self.create_subscription(get_message("cha_msgs/AvatarModel"), "avatar",
                                 guarded(self.diagnostics, "avatar", self.on_avatar), LATCHED)
        self.create_subscription(get_message("cha_msgs/BodyParams"), "body_params",
                                 guarded(self.diagnostics, "body_params", self.on_body_params), STREAM_QOS)
        self.create_subscription(get_message("cha_msgs/AvatarFrame"), "avatar_frame",
                                 guarded(self.diagnostics, "avatar_frame", self.on_avatar_frame), NEWEST_ONLY)
        self.get_logger().info(f"{CODEC_NAME}: {self.config}")

    @property
    def avatar_key(self) -> tuple[str, int] | None:
        return None if self.encoder is None else (self.encoder.avatar.avatar_id, int(self.encoder.avatar.version))

    def on_avatar(self, msg) -> None:
        if (msg.avatar_id, int(msg.version)) == self.avatar_key:
            return
        self.encoder = StreamEncoder(avatar_from_msg(msg), self.config)
        self.get_logger().info(f"streaming avatar {msg.avatar_id!r} v{msg.version}")
        self.diagnostics.ok("avatar received", avatar_id=msg.avatar_id, avatar_version=msg.version)

    def on_body_params(self, msg) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        self.params_by_stamp[stamp] = body_params_from_msg(msg)
        while len(self.params_by_stamp) > self.pairing_depth:
            self.params_by_stamp.popitem(last=False)
        waiting = self.frames_waiting.pop(stamp, None)
        if waiting is not None:
            guarded(self.diagnostics, "avatar_frame", self.on_avatar_frame)(waiting)

    def on_avatar_frame(self, msg) -> None:
        started = time.perf_counter()
        if self.encoder is None:
            now = time.monotonic()
            if now - self.last_no_avatar_warning >= NO_AVATAR_WARN_PERIOD_S:
                self.last_no_avatar_warning = now
                self.diagnostics.warn("no avatar yet: dropping avatar_frame (waiting for `avatar`)")
            return
        if (msg.avatar_id, int(msg.avatar_version)) != self.avatar_key:
            raise ValueError(f"frame of avatar {msg.avatar_id!r} v{msg.avatar_version}, the stream's avatar is "
                             f"{self.avatar_key[0]!r} v{self.avatar_key[1]}")
        stamp = stamp_to_ns(msg.header.stamp)
        params = self.params_by_stamp.get(stamp)
        if params is None:  # its body_params may still be on the way (two topics: no order between them)
            self.frames_waiting[stamp] = msg
            if len(self.frames_waiting) > self.pairing_depth:
                oldest, _ = self.frames_waiting.popitem(last=False)
                raise ValueError(f"no body_params with the stamp {oldest} ns of an avatar_frame "
                                 f"(the pose it was animated with) within {self.pairing_depth} frames")
            return
        _, garments = avatar_frame_vertices(msg)
        encoded = self.encoder.encode(params, garments)
        out = self.stream_message(avatar_id=msg.avatar_id, avatar_version=msg.avatar_version,
                                  sequence=encoded.sequence, keyframe=encoded.keyframe, codec=CODEC_NAME)
        out.header = msg.header
        out.payload = encoded.payload
        self.publisher.publish(out)
        self.sent_frames += 1
        self.sent_bytes += len(encoded.payload)
        self.diagnostics.ok("streaming", frames=self.sent_frames, last_bytes=len(encoded.payload),
                            mean_bytes=f"{self.sent_bytes / self.sent_frames:.0f}",
                            last_ms=f"{1e3 * (time.perf_counter() - started):.2f}")


def main(argv: list[str] | None = None) -> int:
    return run_node(StreamSender, argv)


if __name__ == "__main__":
    sys.exit(main())
