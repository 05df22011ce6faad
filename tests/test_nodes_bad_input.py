"""The hps and frame_selector nodes drop malformed input with an ERROR on /diagnostics
and keep processing the good messages that follow (nodes run in-process)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("rclpy")
pytest.importorskip("cha_msgs")

from cha_msgs.msg import BodyParams, KeyframeSet  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import Empty  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from cha_core.body.smplx_layout import SmplxParams  # noqa: E402
from cha_ros.conversions import array_to_image, body_params_to_msg, ns_to_stamp, stamp_to_ns  # noqa: E402
from cha_ros.selection_node import FrameSelectorNode  # noqa: E402
from cha_ros.hps_node import HpsNode  # noqa: E402
from cha_ros.node_tools import LATCHED, NEWEST_ONLY, RELIABLE_QUEUE  # noqa: E402

TIMEOUT_S = 10.0
FRAME_NS = 33_333_333


def good_image(stamp_ns: int) -> Image:
    return array_to_image(np.full((8, 6, 3), 100, np.uint8), ns_to_stamp(stamp_ns))


def bad_images(stamp_ns: int) -> list[tuple[str, Image]]:
    """(expected reason, image) pairs."""
    wrong_encoding = good_image(stamp_ns)
    wrong_encoding.encoding = "32FC1"
    short_step = good_image(stamp_ns)
    short_step.step = 10
    long_step = good_image(stamp_ns)
    long_step.step = 20  # data no longer step * height
    zero = Image(height=0, width=6, encoding="rgb8", step=18)
    huge = Image(height=20000, width=20000, encoding="rgb8", step=60000, data=bytes(12))
    for image in (zero, huge):
        image.header.stamp = ns_to_stamp(stamp_ns)
    return [("unsupported image encoding", wrong_encoding), ("smaller than width", short_step),
            ("step*height", long_step), ("zero size", zero), ("pixel limit", huge)]


def params_msg(stamp_ns: int, yaw_deg: float = 0.0, confidence: float = 0.9) -> BodyParams:
    params = SmplxParams(confidence=confidence)
    turn = Rotation.from_rotvec([0.0, -math.radians(yaw_deg), 0.0])
    params.global_orient = (turn * Rotation.from_rotvec([math.pi, 0.0, 0.0])).as_rotvec().astype(np.float32)
    params.transl = np.array([0.0, 0.0, 2.5], np.float32)
    return body_params_to_msg(params, ns_to_stamp(stamp_ns), frame_id="camera")


def bad_params(stamp_ns: int) -> list[tuple[str, BodyParams]]:
    nan = params_msg(stamp_ns)
    nan.body_pose[4] = math.nan
    inf = params_msg(stamp_ns)
    inf.transl[1] = math.inf
    short = params_msg(stamp_ns)
    short.global_orient = short.global_orient[:2]
    return [("body_pose contains NaN", nan), ("transl contains NaN or inf", inf),
            ("global_orient has 2 values", short)]


class Probe:
    """Publishers and recorders around one node under test, spun by one executor."""

    def __init__(self, context, node_under_test: Node):
        self.node_under_test = node_under_test
        self.node = Node("probe", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node_under_test)
        self.executor.add_node(self.node)
        self.statuses: list[DiagnosticStatus] = []
        self.received: dict[str, list] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.statuses.extend(s for s in msg.status if s.name == self.node_under_test.get_fully_qualified_name())

    def record(self, msg_type, topic: str, qos) -> list:
        self.received[topic] = []
        self.node.create_subscription(msg_type, topic, self.received[topic].append, qos)
        return self.received[topic]

    def spin_until(self, condition, what: str, timeout_s: float = TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def wait_matched(self, publishers, subscriptions_of_node_under_test) -> None:
        self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in publishers)
                        and all(p.get_subscription_count() > 0 for p in subscriptions_of_node_under_test),
                        "topic matching")

    def expect_error(self, reason: str) -> DiagnosticStatus:
        def found():
            return any(s.level == DiagnosticStatus.ERROR and reason in s.message for s in self.statuses)
        self.spin_until(found, f"an ERROR on /diagnostics containing {reason!r}")
        return next(s for s in self.statuses if s.level == DiagnosticStatus.ERROR and reason in s.message)

    def close(self) -> None:
        self.executor.shutdown()
        self.node_under_test.destroy_node()
        self.node.destroy_node()


def feed_frames(probe, selector, params, images, yaws, confidences, first_index=0):
    """Publish body parameters then the image of each frame, waiting until it is paired."""
    for k, (yaw, confidence) in enumerate(zip(yaws, confidences), start=first_index):
        stamp = (k + 1) * FRAME_NS
        seen = selector.selector.frames_seen
        params.publish(params_msg(stamp, yaw, confidence))
        probe.spin_until(lambda: selector.params.items or selector.selector.frames_seen > seen, "the parameters")
        images.publish(good_image(stamp))
        probe.spin_until(lambda: selector.selector.frames_seen == seen + 1, f"frame {k} to pair")


def test_hps_node_drops_bad_input_and_keeps_publishing(rclpy_context):
    hps = HpsNode(context=rclpy_context, parameter_overrides=[Parameter("pending_wait_s", value=0.3)])
    probe = Probe(rclpy_context, hps)
    try:
        images = probe.node.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
        recorded = probe.node.create_publisher(BodyParams, "recorded/body_params", RELIABLE_QUEUE)
        outputs = probe.record(BodyParams, "body_params", NEWEST_ONLY)
        probe.wait_matched([images, recorded, hps.publisher], [])
        probe.spin_until(lambda: probe.statuses, "the first /diagnostics report")

        stamp = 10 * FRAME_NS
        for reason, msg in bad_params(stamp):
            recorded.publish(msg)
            status = probe.expect_error(reason)
            assert "recorded body_params" in status.message
        assert len(hps.store) == 0
        recorded.publish(params_msg(stamp, yaw_deg=30.0))
        probe.spin_until(lambda: len(hps.store) == 1, "the good recorded parameters")

        for reason, msg in bad_images(stamp):
            images.publish(msg)
            probe.expect_error(reason)
            probe.spin_for(0.05)
            assert outputs == [], f"a malformed image ({reason}) produced body_params"
        images.publish(good_image(stamp))
        probe.spin_until(lambda: len(outputs) == 1, "body_params for the good image")
        assert stamp_to_ns(outputs[0].header.stamp) == stamp
        assert outputs[0].header.frame_id == "camera"
        assert np.allclose(np.asarray(outputs[0].transl), [0.0, 0.0, 2.5])

        # An image waits for parameters recorded after it ...
        images.publish(good_image(stamp + FRAME_NS))
        probe.spin_until(lambda: len(hps.pending) == 1, "the image to wait")
        recorded.publish(params_msg(stamp + FRAME_NS))
        probe.spin_until(lambda: len(outputs) == 2, "body_params for the waiting image")
        assert stamp_to_ns(outputs[1].header.stamp) == stamp + FRAME_NS
        # ... and is dropped with a reason when none arrive.
        images.publish(good_image(stamp + 5 * FRAME_NS))
        probe.expect_error("no recorded body parameters within 1 ms")
        assert len(outputs) == 2 and not hps.pending
        assert hps.diagnostics.dropped == len(bad_params(stamp)) + len(bad_images(stamp)) + 1
    finally:
        probe.close()


def test_hps_node_rejects_unknown_backend(rclpy_context):
    with pytest.raises(ValueError, match="unknown hps backend 'no_such_backend'"):
        HpsNode(context=rclpy_context, parameter_overrides=[Parameter("backend", value="no_such_backend")])


def test_frame_selector_drops_bad_input_and_publishes_keyframes(rclpy_context):
    selector = FrameSelectorNode(context=rclpy_context, parameter_overrides=[
        Parameter("num_keyframes", value=4), Parameter("republish_on_improvement", value=False)])
    probe = Probe(rclpy_context, selector)
    try:
        images = probe.node.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
        infos = probe.node.create_publisher(CameraInfo, "camera/camera_info", NEWEST_ONLY)
        params = probe.node.create_publisher(BodyParams, "body_params", NEWEST_ONLY)
        keyframes = probe.record(KeyframeSet, "keyframes", LATCHED)
        probe.wait_matched([images, infos, params, selector.publisher], [])
        probe.spin_until(lambda: probe.statuses, "the first /diagnostics report")

        info = CameraInfo(width=6, height=8, k=[500.0, 0.0, 3.0, 0.0, 500.0, 4.0, 0.0, 0.0, 1.0])
        info.header.stamp = ns_to_stamp(FRAME_NS)
        infos.publish(info)
        probe.spin_until(lambda: selector.latest_camera_info is not None, "the camera info")
        nan_info = CameraInfo(width=6, height=8, k=[math.nan] * 9)
        infos.publish(nan_info)
        probe.expect_error("K contains NaN")

        for reason, msg in bad_images(FRAME_NS):
            images.publish(msg)
            probe.expect_error(reason)
        assert not selector.images.items
        upright = params_msg(FRAME_NS)
        upright.global_orient = np.array([math.pi / 2, 0.0, 0.0], np.float32)
        for reason, msg in bad_params(FRAME_NS) + [("yaw is undefined", upright),
                                                   ("outside [0, 1]", params_msg(FRAME_NS, confidence=1.5))]:
            params.publish(msg)
            probe.expect_error(reason)
        assert not selector.params.items and selector.selector.frames_seen == 0

        # Four good frames about a quarter turn apart (largest gap 95° <= 90° + 10°) cover the yaw;
        # the low-confidence frame at 95° is ignored.
        yaws = [0.0, 95.0, 85.0, 180.0, -90.0]
        confidences = [0.9, 0.2, 0.9, 0.9, 0.9]
        feed_frames(probe, selector, params, images, yaws, confidences)
        probe.spin_until(lambda: keyframes, "the keyframe set")
        result = keyframes[0]
        assert list(result.source_indices) == [4, 0, 2, 3]
        assert np.degrees(np.asarray(result.yaw)) == pytest.approx([-90.0, 0.0, 85.0, 180.0], abs=1e-3)
        assert math.degrees(result.max_gap) == pytest.approx(95.0, abs=1e-3)
        assert [stamp_to_ns(s) for s in result.source_stamps] == [5 * FRAME_NS, FRAME_NS, 3 * FRAME_NS,
                                                                   4 * FRAME_NS]
        assert len(result.images) == len(result.body_params) == len(result.camera_infos) == 4
        assert result.camera_infos[1].k[0] == 500.0
        assert result.reasons[1].startswith("front, yaw=+0°")
        assert result.reasons[0].startswith("left side, yaw=-90°")
        assert stamp_to_ns(result.body_params[2].header.stamp) == 3 * FRAME_NS

        # Without republish_on_improvement the node stops: a better frame publishes nothing new.
        params.publish(params_msg(6 * FRAME_NS, 90.0))
        images.publish(good_image(6 * FRAME_NS))
        probe.spin_for(0.3)
        assert len(keyframes) == 1 and selector.selector.frames_seen == 5
    finally:
        probe.close()


def selector_under_test(context, **parameters):
    """(frame_selector with these parameters, a Probe around it, the probe's image and body_params
    publishers, the keyframe sets it received)."""
    selector = FrameSelectorNode(context=context, parameter_overrides=[
        Parameter(name, value=value) for name, value in parameters.items()])
    probe = Probe(context, selector)
    images = probe.node.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
    params = probe.node.create_publisher(BodyParams, "body_params", NEWEST_ONLY)
    return selector, probe, images, params, probe.record(KeyframeSet, "keyframes", LATCHED)


def test_frame_selector_republishes_on_improvement(rclpy_context):
    selector, probe, images, params, keyframes = selector_under_test(rclpy_context, num_keyframes=4,
                                                                     min_gap_reduction_deg=3.0)
    try:
        probe.wait_matched([images, params, selector.publisher], [])
        feed_frames(probe, selector, params, images, [0.0, 85.0, 180.0, -90.0], [0.9] * 4)
        probe.spin_until(lambda: keyframes, "the first keyframe set")
        assert math.degrees(keyframes[0].max_gap) == pytest.approx(95.0, abs=1e-3)
        # A more confident frame at 87° replaces 85° (within the 4° de-duplication): the largest
        # gap shrinks by 2° only, not by min_gap_reduction_deg; then 90° (more confident again) by 5°.
        feed_frames(probe, selector, params, images, [87.0], [0.95], first_index=4)
        probe.spin_for(0.2)
        assert len(keyframes) == 1 and 4 in selector.selector.candidate_indices
        feed_frames(probe, selector, params, images, [90.0], [0.97], first_index=5)
        probe.spin_until(lambda: len(keyframes) == 2, "the improved keyframe set")
        assert math.degrees(keyframes[1].max_gap) == pytest.approx(90.0, abs=1e-3)
        assert list(keyframes[1].source_indices) == [3, 0, 5, 2]
        assert camera_infos_empty(keyframes[1])
    finally:
        probe.close()


def test_frame_selector_publishes_one_set_per_loop_of_the_same_frames_and_rebuilds_when_asked(rclpy_context):
    # Complete at 90° + 20°: the set's 108° gap leaves room for a 15° gain, so the node keeps
    # pairing frames after it (the looped frames are seen, not skipped).
    selector, probe, images, params, keyframes = selector_under_test(rclpy_context, num_keyframes=4,
                                                                     coverage_tolerance_deg=20.0)
    try:
        rebuild_topic = probe.node.create_publisher(Empty, "rebuild", NEWEST_ONLY)
        rebuild_service = probe.node.create_client(Trigger, "/frame_selector/rebuild")
        probe.wait_matched([images, params, rebuild_topic, selector.publisher], [])
        probe.spin_until(rebuild_service.service_is_ready, "the rebuild service")
        loop = [0.0, 108.0, 180.0, -90.0]
        feed_frames(probe, selector, params, images, loop, [0.9] * 4)
        probe.spin_until(lambda: keyframes, "the first keyframe set")
        # The second loop as a live HPS sees it: each yaw within 2° and more confident, so every
        # frame replaces its twin; the largest gap shrinks 108° -> 105°, less than 15°.
        feed_frames(probe, selector, params, images, [1.0, 106.0, 181.0, -91.0], [0.95] * 4, first_index=4)
        probe.spin_for(0.3)
        assert len(keyframes) == 1 and selector.selector.frames_seen == 8 and not selector.finished
        assert sorted(selector.selector.candidate_indices) == [4, 5, 6, 7]
        assert math.degrees(selector.selector.select().max_gap) == pytest.approx(105.0, abs=1e-3)
        assert math.degrees(keyframes[0].max_gap) == pytest.approx(108.0, abs=1e-3)
        assert list(keyframes[0].source_indices) == [3, 0, 1, 2]

        future = rebuild_service.call_async(Trigger.Request())
        probe.spin_until(future.done, "the rebuild service's answer")
        assert future.result().success and selector.selector.frames_seen == 0 and not selector.frames
        feed_frames(probe, selector, params, images, loop, [0.9] * 4, first_index=8)
        probe.spin_until(lambda: len(keyframes) == 2, "the keyframe set after the rebuild service")
        assert list(keyframes[1].source_indices) == [11, 8, 9, 10]   # the frames after the request

        rebuild_topic.publish(Empty())
        probe.spin_until(lambda: selector.selector.frames_seen == 0, "the rebuild topic")
        feed_frames(probe, selector, params, images, loop, [0.9] * 4, first_index=12)
        probe.spin_until(lambda: len(keyframes) == 3, "the keyframe set after the rebuild topic")
        assert list(keyframes[2].source_indices) == [15, 12, 13, 14]
        assert any(s.message.startswith("collecting a new keyframe set") for s in probe.statuses)
    finally:
        probe.close()


def camera_infos_empty(keyframe_set: KeyframeSet) -> bool:
    """No camera info was published: every entry is an empty CameraInfo."""
    return all(info.width == 0 and len(info.k) == 9 and info.k[8] == 0.0 for info in keyframe_set.camera_infos)
