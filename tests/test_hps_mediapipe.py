"""MediaPipe HPS backend (cha_core.hps.mediapipe_backend) on rendered frames with known ground truth."""
import importlib.util

import numpy as np
import pytest


from cha_core.hps import CAMERA_PINHOLE, CAMERA_WEAK_PERSPECTIVE  # noqa: E402
from cha_core.hps.fitting import mpjpe_mm  # noqa: E402
from cha_core.hps.mediapipe_backend import (assumed_intrinsics, check_image, project, solve_translation,  # noqa: E402
                                            weak_perspective_fit)
from cha_core.selection.yaw import wrap_angle, yaw_from_global_orient  # noqa: E402

needs_mediapipe = pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None,
                                     reason="mediapipe is not installed (run scripts/install_mediapipe.sh)")


def test_bad_images_are_rejected():
    good = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert check_image(good).shape == (64, 64, 3)
    for bad, reason in ((good.astype(np.float32), "uint8"), (good[..., 0], "uint8"), (good[:16], "smaller"),
                        (np.zeros((64, 64, 3), np.uint8), "constant"), ([[1, 2]], "numpy")):
        with pytest.raises(ValueError, match=reason):
            check_image(bad)


def test_camera_solvers_recover_a_known_placement():
    rng = np.random.default_rng(1)
    points = rng.normal(0.0, 0.4, (20, 3))
    K = assumed_intrinsics(640, 480, 50.0)
    t = np.array([0.2, -0.1, 3.5])
    pixels = project(points + t, K)
    np.testing.assert_allclose(solve_translation(points, pixels, np.ones(20), K), t, atol=1e-2)
    scale, tx, ty = 0.6, 0.1, -0.2
    normalised = scale * (points[:, :2] + [tx, ty])
    square_pixels = (normalised + 1.0) * 256 - 0.5
    np.testing.assert_allclose(weak_perspective_fit(points, square_pixels, np.ones(20), 512, 512),
                               [scale, tx, ty], atol=1e-9)


@pytest.fixture(scope="module")
def rendered():
    from cha_core.motion.library import load_clip
    from cha_bench.hps import BodyScene

    clip = load_clip("deepmimic_walk")
    scene = BodyScene(seed=3)
    frames = {}
    for yaw in (0.0, 45.0, 90.0):
        frames[yaw] = []
        for index in (0, 2, 4):
            params = clip.params(index)
            params.transl = np.zeros(3, np.float32)
            frames[yaw].append(scene.render(params, np.deg2rad(yaw)))
    scene.close()
    return frames


@pytest.fixture(scope="module")
def backend():
    if importlib.util.find_spec("mediapipe") is None:
        pytest.skip("mediapipe is not installed (run scripts/install_mediapipe.sh)")
    from cha_core.hps.mediapipe_backend import HpsConfig, MediaPipeHps

    hps = MediaPipeHps(HpsConfig(model="full"))
    yield hps
    hps.close()


@needs_mediapipe
def test_backend_on_rendered_frames_gives_pose_camera_and_yaw(backend, rendered):
    for yaw, frames in rendered.items():
        backend.reset()
        results = [backend.estimate(frame.image, intrinsics=frame.intrinsics) for frame in frames]
        assert all(result is not None for result in results), f"no detection at yaw {yaw}"
        assert results[0].full_fit and not results[1].full_fit  # keyframe, then warm-started
        yaw_errors = []
        for frame, result in zip(frames, results):
            estimate = result.estimate
            assert estimate.camera_model == CAMERA_PINHOLE and estimate.frame_id == "camera"
            assert mpjpe_mm(result.fit.joints, frame.joints, procrustes=True) < 110.0
            # Pelvis placed from the 2D landmarks with the known intrinsics: within 0.35 m at 3 m.
            assert np.linalg.norm(estimate.params.transl - frame.joints[0]) < 0.35
            assert estimate.params.joint_confidence.shape == (22,) and 0 < estimate.params.confidence <= 1
            fitted = yaw_from_global_orient(estimate.params.global_orient, "camera")
            yaw_errors.append(abs(np.rad2deg(wrap_angle(fitted - frame.yaw))))
            reprojection = np.nanmedian(np.linalg.norm(result.projected - result.detection.image[_fit_rows()], axis=1))
            assert reprojection < 15.0  # pixels on a 512-pixel image
        # MediaPipe compresses depth: turned bodies come out more frontal (see the report of cha bench hps).
        assert np.median(yaw_errors) < {0.0: 15.0, 45.0: 20.0, 90.0: 30.0}[yaw], (yaw, yaw_errors)


def _fit_rows():
    from cha_core.hps.fitting import FIT_LANDMARKS, LANDMARK_INDEX

    return [LANDMARK_INDEX[name] for name in FIT_LANDMARKS]


@needs_mediapipe
def test_square_image_without_intrinsics_gets_weak_perspective(backend, rendered):
    frame = rendered[0.0][0]
    backend.reset()
    result = backend.estimate(frame.image)
    assert result is not None and result.estimate.camera_model == CAMERA_WEAK_PERSPECTIVE
    scale, tx, ty = result.estimate.weak_perspective
    points = result.fit.landmarks + (result.estimate.params.transl - result.fit.transl)
    normalised = scale * (points[:, :2] + [tx, ty])
    pixels = (normalised + 1.0) * 256 - 0.5
    assert np.median(np.linalg.norm(pixels - result.detection.image[_fit_rows()], axis=1)) < 15.0


@needs_mediapipe
def test_no_person_and_bad_input(backend):
    noise = np.random.default_rng(4).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    backend.reset()
    assert backend.estimate(noise) is None
    with pytest.raises(ValueError, match="uint8"):
        backend.estimate(noise.astype(np.float64))
    with pytest.raises(ValueError, match="intrinsics"):
        backend.estimate(noise, intrinsics=np.zeros((3, 3)))


@needs_mediapipe
def test_hps_node_mediapipe_backend_publishes_body_params(rclpy_context, rendered):
    import time

    import rclpy
    from cha_msgs.msg import BodyParams
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from cha_ros.conversions import array_to_image
    from cha_ros.hps_node import HpsNode
    from cha_ros.node_tools import NEWEST_ONLY

    node = HpsNode(context=rclpy_context, parameter_overrides=[Parameter("backend", value="mediapipe")])
    probe = rclpy.create_node("hps_probe", context=rclpy_context)
    received = []
    probe.create_subscription(BodyParams, "body_params", received.append, NEWEST_ONLY)
    images = probe.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        deadline = time.monotonic() + 15.0
        while (images.get_subscription_count() == 0 or node.publisher.get_subscription_count() == 0) \
                and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert images.get_subscription_count() > 0, "hps node did not subscribe to camera/image_raw"
        images.publish(array_to_image(rendered[0.0][0].image, frame_id="camera"))
        deadline = time.monotonic() + 15.0
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert received, "no BodyParams published for a rendered person"
        msg = received[0]
        assert msg.header.frame_id == "camera" and msg.camera_model == CAMERA_WEAK_PERSPECTIVE
        assert len(msg.body_pose) == 63 and len(msg.joint_confidence) == 22
        assert abs(np.rad2deg(yaw_from_global_orient(np.asarray(msg.global_orient), "camera"))) < 15.0
    finally:
        executor.shutdown()
        node.estimator.close()
        node.destroy_node()
        probe.destroy_node()


@needs_mediapipe
def test_images_that_arrive_while_the_detector_is_busy_get_predicted_parameters_in_stamp_order(
        rclpy_context, rendered):
    import time

    import rclpy
    from cha_msgs.msg import BodyParams
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from cha_ros.conversions import array_to_image, ns_to_stamp, stamp_to_ns
    from cha_ros.hps_node import HpsNode
    from cha_ros.node_tools import RELIABLE_QUEUE

    node = HpsNode(context=rclpy_context, parameter_overrides=[Parameter("backend", value="mediapipe")])
    probe = rclpy.create_node("hps_probe", context=rclpy_context)
    received = []
    probe.create_subscription(BodyParams, "body_params", received.append, RELIABLE_QUEUE)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    executor.add_node(probe)

    def spin_until(condition, timeout=20.0):
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        return condition()

    def image(index):
        msg = array_to_image(rendered[0.0][min(index, len(rendered[0.0]) - 1)].image, frame_id="camera")
        msg.header.stamp = ns_to_stamp(1_000_000_000 + index * 33_333_333)
        return msg

    try:
        assert spin_until(lambda: node.publisher.get_subscription_count() > 0)
        node.on_image_mediapipe(image(0))
        assert spin_until(lambda: node.detected == 1 and not node.detecting), "the first image was not detected"
        for index in range(1, 5):  # back to back: the detector (tens of ms) is busy with the first of them
            node.on_image_mediapipe(image(index))
        assert spin_until(lambda: not node.detecting and len(received) >= node.published)
        # every image has its estimate: the first and the second detected, the three that came meanwhile predicted
        assert (node.detected, node.predicted) == (2, 3) and node.published == len(received) == 5
        stamps = [stamp_to_ns(msg.header.stamp) for msg in received]
        assert stamps == sorted(set(stamps)), "estimates out of stamp order"
        for msg in received:
            predicted = msg.confidence == 0.0
            assert predicted == (not any(msg.joint_confidence)), "a prediction observed nothing, a detection something"
            assert np.all(np.isfinite(msg.body_pose)) and np.all(np.isfinite(msg.transl))
        assert received[0].confidence > 0.0
    finally:
        executor.shutdown()
        node.detector.stop()
        node.estimator.close()
        node.destroy_node()
        probe.destroy_node()
