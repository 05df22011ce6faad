"""Node `frame_selector`: picks the N camera frames that best cover the body's yaw and
publishes them as a latched cha_msgs/KeyframeSet.

Images and body parameters are paired by stamp in small bounded buffers; every paired
frame is offered to cha_core.selection.KeyframeSelector, and only the frames that are
still candidates keep their image, camera info and parameters.

One build per person (cha_core.selection.RebuildPolicy): after the first set, a new one is
published only when it shrinks the largest uncovered yaw gap by `min_gap_reduction_deg`, so a
looping video or a person turning again does not rebuild the avatar; once no set could do that,
the node stops pairing frames. A rebuild is asked for on the `~/rebuild` service
(std_srvs/Trigger) or the `rebuild` topic (std_msgs/Empty, recordable and scriptable): the node
forgets its frames and publishes the next ready set from the frames that follow.
"""
from __future__ import annotations

import math
import sys
from collections import OrderedDict

import numpy as np
from cha_msgs.msg import BodyParams, KeyframeSet
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Empty
from std_srvs.srv import Trigger

from cha_core.selection import (FRAME_CONVENTIONS, KeyframeSelector, RebuildConfig, RebuildPolicy, Selection,
                                 SelectorConfig, yaw_from_global_orient)
from cha_ros.conversions import body_params_from_msg, image_to_array, ns_to_stamp, stamp_to_ns
from cha_ros.hps_node import camera_qos
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, Diagnostics, declare, declare_config, guarded, run_node


class StampBuffer:
    """The newest `capacity` messages keyed by stamp (ns)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.items: OrderedDict[int, object] = OrderedDict()

    def put(self, stamp_ns: int, item) -> None:
        self.items[stamp_ns] = item
        self.items.move_to_end(stamp_ns)
        while len(self.items) > self.capacity:
            self.items.popitem(last=False)

    def take(self, stamp_ns: int, tolerance_ns: int):
        """Remove and return the item nearest to stamp_ns within tolerance, else None."""
        best = min(self.items, key=lambda key: abs(key - stamp_ns), default=None)
        if best is None or abs(best - stamp_ns) > tolerance_ns:
            return None
        return self.items.pop(best)


def validate_camera_info(msg: CameraInfo) -> None:
    if msg.width == 0 or msg.height == 0:
        raise ValueError(f"camera info has zero size {msg.width}x{msg.height}")
    if not np.all(np.isfinite(np.asarray(msg.k, dtype=np.float64))):
        raise ValueError("camera info K contains NaN or inf")


class FrameSelectorNode(Node):
    def __init__(self, **node_options):
        super().__init__("frame_selector", **node_options)
        self.selector = KeyframeSelector(declare_config(self, SelectorConfig))
        self.policy = RebuildPolicy(self.selector.config.num_keyframes, declare_config(self, RebuildConfig))
        self.yaw_frame = declare(self, "yaw_frame", "camera",
                                 "frame of global_orient: camera (optical, y down) or world (y up)")
        if self.yaw_frame not in FRAME_CONVENTIONS:
            raise ValueError(f"yaw_frame must be one of {FRAME_CONVENTIONS}, got {self.yaw_frame!r}")
        self.tolerance_ns = int(1e6 * declare(self, "stamp_tolerance_ms", 1.0,
                                              "largest stamp difference that pairs image and params, ms"))
        pair_buffer = declare(self, "pair_buffer", 10, "unpaired images / params kept while waiting")
        image_qos = camera_qos(declare(self, "camera_qos", "reliable",
                                       "QoS of camera topics: reliable (newest only) or best_effort"))
        self.images = StampBuffer(pair_buffer)
        self.params = StampBuffer(pair_buffer)
        self.camera_infos = StampBuffer(pair_buffer)
        self.latest_camera_info: CameraInfo | None = None
        self.frames: dict[int, tuple[Image, BodyParams, CameraInfo]] = {}
        self.next_index = 0
        self.sets_published = 0
        self.diagnostics = Diagnostics(self)
        self.publisher = self.create_publisher(KeyframeSet, "keyframes", LATCHED)
        # raw: an image is deserialized only while frames are collected (once a set is final, images cost nothing)
        self.create_subscription(Image, "camera/image_raw",
                                 guarded(self.diagnostics, "image", self.on_serialized_image), image_qos, raw=True)
        self.create_subscription(CameraInfo, "camera/camera_info",
                                 guarded(self.diagnostics, "camera_info", self.on_camera_info), image_qos)
        self.create_subscription(BodyParams, "body_params",
                                 guarded(self.diagnostics, "body_params", self.on_params), NEWEST_ONLY)
        self.create_subscription(Empty, "rebuild", lambda _: self.request_rebuild("the rebuild topic"), NEWEST_ONLY)
        self.create_service(Trigger, "~/rebuild", self.on_rebuild_service)

    @property
    def finished(self) -> bool:
        """No later frame could change what is published (until a rebuild request)."""
        return not self.policy.wants_frames

    def on_rebuild_service(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.request_rebuild("the rebuild service")
        response.success = True
        response.message = "collecting a new keyframe set: the next ready one is published"
        return response

    def request_rebuild(self, source: str) -> None:
        self.selector.reset()
        self.frames.clear()
        self.policy.request_rebuild()
        self.get_logger().info(f"rebuild asked for on {source}: collecting a new keyframe set")
        self.diagnostics.ok("collecting a new keyframe set (rebuild requested)", frames=0, candidates=0)
        self.diagnostics.publish()

    def on_camera_info(self, msg: CameraInfo) -> None:
        validate_camera_info(msg)
        self.camera_infos.put(stamp_to_ns(msg.header.stamp), msg)
        self.latest_camera_info = msg

    def on_serialized_image(self, data: bytes) -> None:
        if not self.finished:
            self.on_image(deserialize_message(data, Image))

    def on_image(self, msg: Image) -> None:
        image_to_array(msg)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        params = self.params.take(stamp_ns, self.tolerance_ns)
        if params is None:
            self.images.put(stamp_ns, msg)
        else:
            self.add_frame(msg, *params)

    def on_params(self, msg: BodyParams) -> None:
        if self.finished:
            return
        params = body_params_from_msg(msg)
        if not 0.0 <= params.confidence <= 1.0:
            raise ValueError(f"confidence {params.confidence} is outside [0, 1]")
        yaw = yaw_from_global_orient(params.global_orient, self.yaw_frame)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        image = self.images.take(stamp_ns, self.tolerance_ns)
        if image is None:
            self.params.put(stamp_ns, (msg, yaw, params.confidence))
        else:
            self.add_frame(image, msg, yaw, params.confidence)

    def add_frame(self, image: Image, params: BodyParams, yaw: float, confidence: float) -> None:
        index = self.next_index
        self.next_index += 1
        stamp_ns = stamp_to_ns(image.header.stamp)
        if self.selector.add(index, stamp_ns, yaw, confidence):
            info = self.camera_infos.take(stamp_ns, self.tolerance_ns) or self.latest_camera_info or CameraInfo()
            self.frames[index] = (image, params, info)
            kept = set(self.selector.candidate_indices)
            self.frames = {key: value for key, value in self.frames.items() if key in kept}
        self.diagnostics.ok(frames=self.selector.frames_seen, candidates=len(self.frames))
        if not self.selector.ready():
            return
        selection = self.selector.select()
        if self.policy.should_publish(selection):
            self.publish_selection(selection)

    def publish_selection(self, selection: Selection) -> None:
        msg = KeyframeSet()
        msg.header.stamp = self.get_clock().now().to_msg()
        for index, stamp_ns, yaw, reason in zip(selection.indices, selection.stamps_ns, selection.yaws,
                                                selection.reasons):
            image, params, info = self.frames[index]
            msg.images.append(image)
            msg.body_params.append(params)
            msg.camera_infos.append(info)
            msg.source_stamps.append(ns_to_stamp(stamp_ns))
            msg.source_indices.append(index)
            msg.yaw.append(float(yaw))
            msg.reasons.append(reason)
        msg.max_gap = float(selection.max_gap)
        self.publisher.publish(msg)
        self.policy.published(selection)
        self.sets_published += 1
        self.diagnostics.ok(sets_published=self.sets_published,
                            published_max_gap_deg=f"{math.degrees(selection.max_gap):.1f}")
        self.get_logger().info(f"published {len(selection.indices)} keyframes, largest yaw gap "
                               f"{math.degrees(selection.max_gap):.0f}°: " + " | ".join(selection.reasons))


def main(argv: list[str] | None = None) -> int:
    return run_node(FrameSelectorNode, argv)


if __name__ == "__main__":
    sys.exit(main())
