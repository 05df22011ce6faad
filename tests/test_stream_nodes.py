"""stream_sender and stream_receiver in one process: the rebuilt frames match the sender's within
the codec's bound, and the receiver drops bad messages with their reason, reports a version
mismatch and waits for a keyframe after a lost frame, then resynchronises."""
from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.parameter import Parameter
from visualization_msgs.msg import Marker

from helpers import REPO, spin_until, walking_motion
from cha_core.avatar import load_avatar
from cha_core.drive.poser import AvatarPoser
from cha_core.stream import CODEC_NAME, StreamConfig, StreamEncoder
from cha_ros.conversions import (avatar_frame_to_msg, avatar_frame_vertices, avatar_to_msg, body_params_to_msg,
                                 get_message, ns_to_stamp)
from cha_ros.node_tools import LATCHED, NEWEST_ONLY
from cha_ros.stream_receiver import StreamReceiver
from cha_ros.stream_sender import STREAM_QOS, StreamSender

AvatarFrame = get_message("cha_msgs/AvatarFrame")
AvatarStream = get_message("cha_msgs/AvatarStream")
BASE_NS = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


@pytest.fixture(scope="module")
def avatar():
    return load_avatar(REPO / "bags" / "demo_avatar.npz")


@pytest.fixture(scope="module")
def motion(avatar):
    return walking_motion(avatar, 6)


class Probe:
    """Publishes the avatar (latched), body_params, avatar_frame and avatar_stream; collects the
    receiver's avatar_frame, avatar_marker and /diagnostics, and the sender's avatar_stream."""

    def __init__(self, context, executor, avatar):
        self.node = Node("probe", context=context)
        executor.add_node(self.node)
        self.frames, self.markers, self.streams, self.statuses = [], [], [], []
        self.avatar = self.node.create_publisher(get_message("cha_msgs/AvatarModel"), "avatar", LATCHED)
        self.params = self.node.create_publisher(get_message("cha_msgs/BodyParams"), "body_params", STREAM_QOS)
        self.source = self.node.create_publisher(AvatarFrame, "avatar_frame", STREAM_QOS)
        self.stream = self.node.create_publisher(AvatarStream, "avatar_stream", STREAM_QOS)
        self.node.create_subscription(AvatarFrame, "rebuilt/avatar_frame", self.frames.append, NEWEST_ONLY)
        self.node.create_subscription(Marker, "rebuilt/avatar_marker", self.markers.append, NEWEST_ONLY)
        self.node.create_subscription(AvatarStream, "avatar_stream", self.streams.append, STREAM_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda msg: self.statuses.extend(
            s for s in msg.status if s.name.endswith("/stream_receiver")), 50)
        self.avatar.publish(avatar_to_msg(avatar))

    def has(self, level: int, text: str) -> bool:
        return any(s.level == level and text in s.message for s in self.statuses)


def _receiver(context, executor) -> StreamReceiver:
    node = StreamReceiver(context=context, parameter_overrides=[Parameter("marker_rate_hz", value=20.0)],
                          cli_args=["--ros-args", "-r", "avatar_frame:=rebuilt/avatar_frame",
                                    "-r", "avatar_marker:=rebuilt/avatar_marker"])
    executor.add_node(node)
    return node


def test_sender_to_receiver_rebuilds_the_frames(rclpy_context, executor, avatar, motion):
    sender = StreamSender(context=rclpy_context, parameter_overrides=[Parameter("keyframe_interval", value=4)])
    executor.add_node(sender)
    receiver = _receiver(rclpy_context, executor)
    probe = Probe(rclpy_context, executor, avatar)
    assert spin_until(executor, lambda: sender.encoder is not None and receiver.decoder is not None, timeout=30.0)
    assert spin_until(executor, lambda: probe.source.get_subscription_count() > 0
                      and sender.publisher.get_subscription_count() > 1)
    poser = AvatarPoser(avatar)
    for index, (params, garments) in enumerate(motion):
        stamp = ns_to_stamp(BASE_NS + index * FRAME_NS)
        body, _ = poser.pose(params)
        frame = avatar_frame_to_msg(avatar, index, body, garments, ["posing"], [1.0], stamp, "camera")
        if index == 1:  # the frame before its body_params: it waits for them
            probe.source.publish(frame)
            assert spin_until(executor, lambda: len(sender.frames_waiting) == 1, timeout=5.0)
        probe.params.publish(body_params_to_msg(params, stamp))
        spin_until(executor, lambda: len(sender.params_by_stamp) > index, timeout=5.0)
        if index != 1:
            probe.source.publish(frame)
        assert spin_until(executor, lambda: len(probe.frames) > index, timeout=10.0), f"frame {index} not rebuilt"
    assert spin_until(executor, lambda: probe.markers)
    assert [s.keyframe for s in probe.streams] == [True, False, False, False, True, False]
    bound = StreamConfig().error_bound_m
    for index, frame in enumerate(probe.frames):
        assert frame.frame_index == index and frame.header.frame_id == "camera"
        assert frame.header.stamp == ns_to_stamp(BASE_NS + index * FRAME_NS)
        body, garments = avatar_frame_vertices(frame)
        error = np.linalg.norm(np.concatenate(garments) - np.concatenate(motion[index][1]), axis=1)
        assert error.max() <= bound + 1e-6 and error.mean() < 0.6 * bound
        assert np.abs(body - poser.pose(motion[index][0])[0]).max() < 1e-3
    # ~1-3 kB per frame against ~100 kB of raw float32 garment vertices
    assert max(len(s.payload) for s in probe.streams) < 0.1 * 12 * len(np.concatenate(motion[0][1]))
    assert receiver.state == "synced" and receiver.lost_frames == 0 and not sender.frames_waiting
    assert sender.diagnostics.dropped == 0
    assert spin_until(executor, lambda: probe.has(DiagnosticStatus.OK, "synced"))


def test_receiver_drops_bad_messages_and_resynchronises(rclpy_context, executor, avatar, motion):
    receiver = _receiver(rclpy_context, executor)
    probe = Probe(rclpy_context, executor, avatar)
    assert spin_until(executor, lambda: receiver.decoder is not None, timeout=30.0)
    assert spin_until(executor, lambda: probe.stream.get_subscription_count() > 0)
    encoder = StreamEncoder(avatar, StreamConfig(keyframe_interval=4))
    messages = []
    for index, (params, garments) in enumerate(motion):
        encoded = encoder.encode(params, garments)
        msg = AvatarStream(avatar_id=avatar.avatar_id, avatar_version=avatar.version, sequence=encoded.sequence,
                           keyframe=encoded.keyframe, codec=CODEC_NAME)
        msg.header.stamp = ns_to_stamp(BASE_NS + index * FRAME_NS)
        msg.payload = encoded.payload
        messages.append(msg)

    def send(msg) -> None:
        count = receiver.received_messages
        probe.stream.publish(msg)
        assert spin_until(executor, lambda: receiver.received_messages > count, timeout=10.0)

    send(messages[0])
    assert spin_until(executor, lambda: len(probe.frames) == 1)
    foreign = AvatarStream(avatar_id=avatar.avatar_id, avatar_version=avatar.version, sequence=1, codec="mpeg")
    corrupted = AvatarStream(avatar_id=avatar.avatar_id, avatar_version=avatar.version, sequence=1, codec=CODEC_NAME)
    corrupted.payload = messages[1].payload.tobytes()[:-3] + b"abc"
    lying = AvatarStream(avatar_id=avatar.avatar_id, avatar_version=avatar.version, sequence=7, codec=CODEC_NAME)
    lying.payload = messages[1].payload
    for bad in (foreign, corrupted, lying):
        send(bad)
    assert receiver.diagnostics.dropped == 3
    for reason in ("codec 'mpeg'", "CRC mismatch", "message says frame 7"):
        assert spin_until(executor, lambda: probe.has(DiagnosticStatus.ERROR, reason)), reason
    send(messages[1])
    other_version = AvatarStream(avatar_id=avatar.avatar_id, avatar_version=avatar.version + 1, sequence=2,
                                 codec=CODEC_NAME, payload=messages[2].payload)
    send(other_version)
    assert spin_until(executor, lambda: probe.has(DiagnosticStatus.WARN, "avatar version mismatch"))
    send(messages[3])  # frame 2 lost: 3 is predicted from it
    assert spin_until(executor, lambda: probe.has(DiagnosticStatus.WARN, "waiting for keyframe: frame 3 is predicted"))
    assert receiver.state == "waiting for keyframe" and receiver.lost_frames == 1
    send(messages[4])  # keyframe
    assert spin_until(executor, lambda: len(probe.frames) == 3)
    assert receiver.state == "synced" and receiver.resyncs == 1
    assert [frame.frame_index for frame in probe.frames] == [0, 1, 4]
    error = np.linalg.norm(np.concatenate(avatar_frame_vertices(probe.frames[-1])[1])
                           - np.concatenate(motion[4][1]), axis=1)
    assert error.max() <= StreamConfig().error_bound_m + 1e-6
