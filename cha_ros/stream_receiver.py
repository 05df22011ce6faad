"""stream_receiver node: rebuilds full avatar frames from the compact telepresence stream.

Topics: sub `avatar` (cha_msgs/AvatarModel, LATCHED: rest garments, skeleton, skin weights), sub
`avatar_stream` (cha_msgs/AvatarStream, STREAM_QOS); pub `avatar_frame` (cha_msgs/AvatarFrame,
NEWEST_ONLY, for rerun_bridge and other AvatarFrame consumers) and `avatar_marker`
(visualization_msgs/Marker TRIANGLE_LIST at `marker_rate_hz`, for RViz / Foxglove).

The algorithm is cha_core.stream.StreamDecoder. The state goes to /diagnostics: `waiting for
avatar`, `avatar version mismatch` (the stream animates another avatar id/version than the latched
one: its frames are dropped until the right avatar arrives), `waiting for keyframe` (joined late,
or a frame was lost: predicted frames are dropped until the next keyframe) and `synced`, with the
frames rebuilt, frames lost (sequence gaps), resynchronisations and the last one's duration, and
the latency from the capture stamp. A malformed message (unknown codec, short or corrupted
payload, sequence or keyframe flag contradicting the payload) is dropped with its reason.
"""
from __future__ import annotations

import sys
import time

from rclpy.node import Node

from cha_core.stream import CODEC_NAME, StreamDecoder, parse_header
from cha_ros.conversions import avatar_frame_to_msg, avatar_from_msg, get_message, stamp_to_ns
from cha_ros.marker import MarkerMirror
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, Diagnostics, guarded, run_node
from cha_ros.stream_sender import STREAM_QOS

WAITING_FOR_AVATAR = "waiting for avatar"
VERSION_MISMATCH = "avatar version mismatch"
SEQUENCE_MODULUS = 2**32


class StreamReceiver(Node):
    def __init__(self, **node_options):
        super().__init__("stream_receiver", **node_options)
        self.marker = MarkerMirror(self)
        self.diagnostics = Diagnostics(self)
        self.decoder: StreamDecoder | None = None
        self.state = WAITING_FOR_AVATAR
        self.received_messages = 0
        self.rebuilt_frames = 0
        self.lost_frames = 0
        self.resyncs = 0
        self.last_resync_s: float | None = None
        self.unsynced_since: float | None = None
        self.last_sequence: int | None = None
        self.frame_publisher = self.create_publisher(get_message("cha_msgs/AvatarFrame"), "avatar_frame",
                                                     NEWEST_ONLY)
        self.create_subscription(get_message("cha_msgs/AvatarModel"), "avatar",
                                 guarded(self.diagnostics, "avatar", self.on_avatar), LATCHED)
        self.create_subscription(get_message("cha_msgs/AvatarStream"), "avatar_stream",
                                 guarded(self.diagnostics, "avatar_stream", self.on_stream), STREAM_QOS)
        self.diagnostics.warn(WAITING_FOR_AVATAR)

    @property
    def avatar_key(self) -> tuple[str, int] | None:
        return None if self.decoder is None else (self.decoder.avatar.avatar_id, int(self.decoder.avatar.version))

    def _set_state(self, state: str, detail: str = "") -> None:
        """Report a state change at once (WARN unless synced)."""
        if state == self.state:
            return
        now = time.monotonic()
        if state == StreamDecoder.SYNCED:
            if self.unsynced_since is not None and self.rebuilt_frames:
                self.resyncs += 1
                self.last_resync_s = now - self.unsynced_since
            self.unsynced_since = None
        elif self.unsynced_since is None:
            self.unsynced_since = now
        self.state = state
        if state == StreamDecoder.SYNCED:
            self.get_logger().info(f"synced at frame {self.decoder.last_sequence}" + (
                f" after {self.last_resync_s:.2f} s without" if self.last_resync_s is not None else ""))
            self.diagnostics.ok(state, state=state)
            self.diagnostics.publish()
        else:
            self.diagnostics.warn(state + (f": {detail}" if detail else ""))

    def on_avatar(self, msg) -> None:
        if (msg.avatar_id, int(msg.version)) == self.avatar_key:
            return
        avatar = avatar_from_msg(msg)
        self.decoder = StreamDecoder(avatar)
        self.marker.set_avatar(avatar)
        self.get_logger().info(f"avatar {avatar.avatar_id!r} v{avatar.version}: waiting for a keyframe")
        self._set_state(StreamDecoder.WAITING)

    def on_stream(self, msg) -> None:
        started = time.perf_counter()
        self.received_messages += 1
        if msg.codec != CODEC_NAME:
            raise ValueError(f"codec {msg.codec!r}, this receiver decodes {CODEC_NAME!r}")
        if self.decoder is None:
            self._set_state(WAITING_FOR_AVATAR)
            return
        if (msg.avatar_id, int(msg.avatar_version)) != self.avatar_key:
            self._set_state(VERSION_MISMATCH, f"stream of {msg.avatar_id!r} v{msg.avatar_version}, latched avatar "
                                              f"{self.avatar_key[0]!r} v{self.avatar_key[1]}")
            return
        payload = msg.payload.tobytes()
        header = parse_header(payload)
        if header.sequence != msg.sequence or header.keyframe != msg.keyframe:
            raise ValueError(f"message says frame {msg.sequence} (keyframe {msg.keyframe}), its payload frame "
                             f"{header.sequence} (keyframe {header.keyframe})")
        if self.last_sequence is not None:
            gap = (header.sequence - self.last_sequence - 1) % SEQUENCE_MODULUS
            if gap < SEQUENCE_MODULUS // 2:
                self.lost_frames += gap
        self.last_sequence = header.sequence
        frame = self.decoder.decode(payload)
        if frame is None:
            self._set_state(StreamDecoder.WAITING, f"frame {header.sequence} is predicted from one not received")
            return
        self._set_state(StreamDecoder.SYNCED)
        decode_ms = 1e3 * (time.perf_counter() - started)
        effects = [f"stream: {CODEC_NAME} {'keyframe' if frame.keyframe else 'predicted frame'} {frame.sequence}"]
        out = avatar_frame_to_msg(self.decoder.avatar, frame.sequence, frame.body, frame.garments, ["stream_decode"],
                                  [decode_ms], msg.header.stamp, msg.header.frame_id, effects)
        self.frame_publisher.publish(out)
        self.rebuilt_frames += 1
        self.marker.offer(frame.body, frame.garments, msg.header.stamp, msg.header.frame_id)
        latency_ms = 1e-6 * (self.get_clock().now().nanoseconds - stamp_to_ns(msg.header.stamp))
        self.diagnostics.ok(StreamDecoder.SYNCED, state=self.state, frames=self.rebuilt_frames,
                            lost_frames=self.lost_frames, resyncs=self.resyncs,
                            last_resync_s="-" if self.last_resync_s is None else f"{self.last_resync_s:.2f}",
                            decode_ms=f"{decode_ms:.2f}", latency_ms=f"{latency_ms:.1f}")


def main(argv: list[str] | None = None) -> int:
    return run_node(StreamReceiver, argv)


if __name__ == "__main__":
    sys.exit(main())
