"""Node `hps`: body parameters (cha_msgs/BodyParams) for every valid camera image.

Backends (parameter `backend`):
- 'replay' publishes recorded parameters (`recorded/body_params`) re-stamped with the image
  they belong to; an image whose recorded parameters have not arrived yet waits briefly in a
  small pending buffer.
- 'mediapipe' estimates them from the image (cha_core.hps.mediapipe_backend: MediaPipe Pose
  landmarks fitted by the default anny body), in the camera optical frame; intrinsics come
  from `camera/camera_info` when it is published (pinhole), else an assumed field of view
  (weak perspective for square images). Frames without a detected person are dropped.
  Detection runs on a worker thread, on an image that arrives while it is idle; an image that
  arrives while it is busy gets the parameters predicted at its stamp from the last two detections
  (`mediapipe.predict_between`, cha_core.hps.predict: confidence 0, so no keyframe is chosen from
  it), published right after the running detection (up to WAITING_IMAGES held; an older one is
  predicted at once), so a camera faster than the detector still gives every image a body, in
  stamp order; /diagnostics counts detected and predicted images.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque

import numpy as np
from cha_msgs.msg import BodyParams
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from cha_core.hps import BodyEstimate, ReplayStore
from cha_ros.conversions import body_params_from_msg, body_params_to_msg, image_to_array, stamp_to_ns
from cha_ros.node_tools import (NEWEST_ONLY, RELIABLE_QUEUE, SENSOR_STREAM, Diagnostics, LatestWorker, declare,
                               declare_config, guarded, run_node)

BACKENDS = ("replay", "mediapipe")
WAITING_IMAGES = 3
"""Images held for the running detection (predicted once it lands); an older one is predicted at once."""
CAMERA_QOS = {"reliable": NEWEST_ONLY, "best_effort": SENSOR_STREAM}


def camera_qos(name: str):
    if name not in CAMERA_QOS:
        raise ValueError(f"camera_qos must be one of {', '.join(CAMERA_QOS)}, got {name!r}")
    return CAMERA_QOS[name]


def estimate_from_msg(msg: BodyParams) -> BodyEstimate:
    """BodyEstimate (parameters + camera) from cha_msgs/BodyParams; raises ValueError."""
    weak = np.asarray(msg.weak_perspective, dtype=np.float32)
    intrinsics = np.asarray(msg.intrinsics, dtype=np.float64)
    if weak.size not in (0, 3):
        raise ValueError(f"weak_perspective has {weak.size} values, expected 3 or none")
    if intrinsics.size not in (0, 9):
        raise ValueError(f"intrinsics has {intrinsics.size} values, expected 9 or none")
    estimate = BodyEstimate(params=body_params_from_msg(msg), camera_model=int(msg.camera_model),
                            weak_perspective=weak if weak.size else None,
                            intrinsics=intrinsics.reshape(3, 3) if intrinsics.size else None,
                            frame_id=msg.header.frame_id)
    estimate.validate()
    return estimate


def estimate_to_msg(estimate: BodyEstimate, stamp) -> BodyParams:
    return body_params_to_msg(estimate.params, stamp, estimate.frame_id, estimate.camera_model,
                              estimate.weak_perspective, estimate.intrinsics)


class HpsNode(Node):
    def __init__(self, **node_options):
        super().__init__("hps", **node_options)
        backend = declare(self, "backend", "replay", f"body estimator: {', '.join(BACKENDS)}")
        if backend not in BACKENDS:
            self.get_logger().fatal(f"unknown hps backend {backend!r}")
            raise ValueError(f"unknown hps backend {backend!r} (available: {', '.join(BACKENDS)})")
        image_qos = camera_qos(declare(self, "camera_qos", "reliable",
                                       "QoS of camera/image_raw: reliable (newest only) or best_effort"))
        self.diagnostics = Diagnostics(self)
        self.published = 0
        self.publisher = self.create_publisher(BodyParams, "body_params", NEWEST_ONLY)
        # Every backend's parameters are declared, so one parameter file serves all backends.
        self._init_replay(subscribe=backend == "replay")
        mediapipe_config = self._mediapipe_config()
        if backend == "replay":
            on_image = self.on_image
        else:
            self._init_mediapipe(mediapipe_config)
            on_image = self.on_image_mediapipe
        self.create_subscription(Image, "camera/image_raw", guarded(self.diagnostics, "image", on_image), image_qos)

    def _init_replay(self, subscribe: bool) -> None:
        self.tolerance_ns = int(1e6 * declare(self, "stamp_tolerance_ms", 1.0,
                                              "largest |image stamp - recorded stamp| that matches, ms"))
        self.wait_s = declare(self, "pending_wait_s", 0.5,
                              "how long an image waits for its recorded parameters, s")
        self.store = ReplayStore(declare(self, "replay_capacity", 600,
                                         "recorded parameter sets kept (oldest evicted)"))
        pending_images = declare(self, "pending_images", 4, "images waiting for parameters (oldest dropped)")
        if pending_images < 1:
            raise ValueError(f"pending_images must be >= 1, got {pending_images}")
        self.pending: deque[tuple[int, object, float]] = deque(maxlen=pending_images)
        if not subscribe:
            return
        self.create_subscription(BodyParams, "recorded/body_params",
                                 guarded(self.diagnostics, "recorded body_params", self.on_recorded),
                                 RELIABLE_QUEUE)
        self.create_timer(0.05, self.expire_pending)

    def _mediapipe_config(self):
        from cha_core.hps.mediapipe_backend import HpsConfig

        return declare_config(self, HpsConfig, prefix="mediapipe.")

    def _init_mediapipe(self, config) -> None:
        from cha_core.hps.mediapipe_backend import MediaPipeHps
        from cha_core.hps.predict import BodyPredictor

        self.camera_matrix: np.ndarray | None = None
        self.estimator = MediaPipeHps(config)
        self.predictor = BodyPredictor(config.prediction) if config.predict_between else None
        self.detected = self.predicted = self.skipped = 0
        self.last_published_ns: int | None = None
        self.detecting = False
        self.waiting: deque = deque(maxlen=WAITING_IMAGES)  # stamps of images that came while detecting
        self.publish_lock = threading.Lock()
        self.detector = LatestWorker("detector", self.detect, lambda error: self.diagnostics.drop("image", str(error)))
        self.create_subscription(CameraInfo, "camera/camera_info",
                                 guarded(self.diagnostics, "camera_info", self.on_camera_info), NEWEST_ONLY)

    def on_camera_info(self, msg: CameraInfo) -> None:
        matrix = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(matrix)) or matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
            raise ValueError("camera_info K has no positive focal lengths")
        self.camera_matrix = matrix

    def on_image_mediapipe(self, msg: Image) -> None:
        image = image_to_array(msg)
        with self.publish_lock:
            if not self.detecting:
                self.detecting = True
                self.detector.submit((image, msg.header.stamp, msg.header.frame_id or "camera", self.camera_matrix))
                return
            if self.predictor is None:
                self.skipped += 1  # the detector is busy and nothing is predicted
                return
            if len(self.waiting) == self.waiting.maxlen:
                self._publish_prediction(self.waiting.popleft())  # a long detection: do not hold images longer
            self.waiting.append(msg.header.stamp)

    def detect(self, _, item) -> None:
        """Detector thread: estimate one image; then (also when it raises) feed the predictor, publish it
        and the predictions of the images that arrived meanwhile, in stamp order."""
        image, stamp, frame_id, camera_matrix = item
        frame = None
        try:
            frame = self.estimator.estimate(image, intrinsics=camera_matrix, frame_id=frame_id)
        finally:
            self._publish_detection(frame, stamp)
        if frame is None:
            self.diagnostics.drop("image", f"no person detected in the image at stamp {stamp_to_ns(stamp)} ns")
            return
        self.diagnostics.ok(published=self.published, detected=self.detected, predicted=self.predicted,
                            skipped_busy=self.skipped, detect_ms=round(frame.detect_ms, 1),
                            fit_ms=round(frame.fit_ms, 1), full_fit=frame.full_fit)

    def _publish_detection(self, frame, stamp) -> None:
        with self.publish_lock:
            if frame is None:
                if self.predictor is not None:
                    self.predictor.reset()  # no person (or a failed estimate): nothing to carry on from
            else:
                if self.predictor is not None:
                    self.predictor.add(stamp_to_ns(stamp) * 1e-9, frame.estimate)
                if self._publish_in_order(frame.estimate, stamp):
                    self.detected += 1
            while self.waiting:
                self._publish_prediction(self.waiting.popleft())
            self.detecting = False

    def _publish_prediction(self, stamp) -> None:
        """(publish_lock held) The predicted estimate of an image that came while the detector was busy."""
        estimate = self.predictor.predict(stamp_to_ns(stamp) * 1e-9)
        if estimate is None:
            self.skipped += 1  # no detection to predict from yet
        elif self._publish_in_order(estimate, stamp):
            self.predicted += 1

    def _publish_in_order(self, estimate: BodyEstimate, stamp) -> bool:
        """(publish_lock held) Publish unless an estimate with a later stamp went out already (the
        dynamics needs increasing stamps)."""
        stamp_ns = stamp_to_ns(stamp)
        if self.last_published_ns is not None and stamp_ns <= self.last_published_ns:
            return False
        self.last_published_ns = stamp_ns
        self.publisher.publish(estimate_to_msg(estimate, stamp))
        self.published += 1
        return True

    def destroy_node(self) -> None:
        if hasattr(self, "detector"):
            self.detector.stop()
        super().destroy_node()

    def on_recorded(self, msg: BodyParams) -> None:
        self.store.add(stamp_to_ns(msg.header.stamp), estimate_from_msg(msg))
        waiting = list(self.pending)
        self.pending.clear()
        for stamp_ns, stamp, deadline in waiting:
            if not self.publish_for(stamp_ns, stamp):
                self.pending.append((stamp_ns, stamp, deadline))

    def on_image(self, msg: Image) -> None:
        image_to_array(msg)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if self.publish_for(stamp_ns, msg.header.stamp):
            return
        if len(self.pending) == self.pending.maxlen:
            oldest = self.pending.popleft()
            self.diagnostics.drop("image", f"pending buffer full; no recorded body parameters for stamp "
                                           f"{oldest[0]} ns")
        self.pending.append((stamp_ns, msg.header.stamp, time.monotonic() + self.wait_s))

    def publish_for(self, stamp_ns: int, stamp) -> bool:
        estimate = self.store.lookup(stamp_ns, self.tolerance_ns)
        if estimate is None:
            return False
        self.publisher.publish(estimate_to_msg(estimate, stamp))
        self.published += 1
        self.diagnostics.ok(published=self.published, recorded=len(self.store), pending=len(self.pending))
        return True

    def expire_pending(self) -> None:
        now = time.monotonic()
        while self.pending and self.pending[0][2] <= now:
            stamp_ns, _, _ = self.pending.popleft()
            self.diagnostics.drop("image", f"no recorded body parameters within "
                                           f"{self.tolerance_ns / 1e6:g} ms of stamp {stamp_ns} ns "
                                           f"after {self.wait_s:g} s")


def main(argv: list[str] | None = None) -> int:
    return run_node(HpsNode, argv)


if __name__ == "__main__":
    sys.exit(main())
