"""Image-based body estimation: MediaPipe Pose landmarks -> SMPL-X parameters of the default anny body.

Per frame: MediaPipe Pose (mediapipe 0.10.21 `solutions.pose`, models lite/full/heavy; install
with scripts/install_mediapipe.sh) gives 33 image landmarks (normalised x, y) and 33 world
landmarks (metres, hip-centred, camera-aligned axes: x right, y down, z away from the camera)
with per-landmark visibility. cha_core.hps.fitting fits the body's joints to the world
landmarks: a full fit on keyframes (the first frame, every `keyframe_interval` frames, after
a lost detection, or when a warm fit's residual exceeds `refit_rms_mm`), a few warm-started
iterations otherwise. The fitted orientation is already in the camera optical frame.

Camera. The fitted landmarks (model scale) are matched to the 2D image landmarks:
- with known intrinsics K (CameraInfo), the translation solves the linearised pinhole
  reprojection least squares: camera_model PINHOLE, transl in metres in the optical frame;
- without K, the same solve uses an assumed K (focal from `assumed_vertical_fov_deg`, centred
  principal point) so that transl is a plausible placement; square images then publish
  WEAK_PERSPECTIVE [s, tx, ty] (cha_msgs/BodyParams convention) fitted to the 2D landmarks,
  non-square ones PINHOLE with the assumed K (one weak-perspective scale s cannot span
  different normalised width and height).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cha_core.config import setting
from cha_core.body.smplx_layout import SmplxParams
from cha_core.hps.fitting import (FIT_LANDMARKS, LANDMARK_INDEX, MEDIAPIPE_LANDMARKS, BodyKeypointModel, FitConfig,
                                  FitResult, KeypointFitter, keypoint_model_from_avatar, landmark_targets,
                                  landmarks_to_smplx)
from cha_core.hps.predict import PredictionConfig
from cha_core.hps.refine import RefineConfig, RefinedPose, SilhouetteRefiner
from cha_core.hps.replay import CAMERA_PINHOLE, CAMERA_WEAK_PERSPECTIVE, BodyEstimate

MIN_IMAGE_SIDE = 32
"""Smaller images are rejected (MediaPipe's detector input is 224 px; below 32 px nothing is found)."""

MODEL_COMPLEXITIES = {"lite": 0, "full": 1, "heavy": 2}


def check_image(image: np.ndarray) -> np.ndarray:
    """The image as a contiguous (H, W, 3) uint8 RGB array; raises ValueError for a bad one.

    Rejected: wrong dtype or shape, a side under MIN_IMAGE_SIDE, a constant image (no content).
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    if min(image.shape[:2]) < MIN_IMAGE_SIDE:
        raise ValueError(f"image of {image.shape[1]}x{image.shape[0]} is smaller than {MIN_IMAGE_SIDE} px")
    if int(image.max()) == int(image.min()):
        raise ValueError("image is constant (no content)")
    return np.ascontiguousarray(image)


DEFAULT_VERTICAL_FOV_DEG = 50.0
"""Vertical field of view assumed for a camera that gives no intrinsics (no CameraInfo), deg."""


@dataclass
class PoseDetection:
    """MediaPipe's output for one person.

    image: (33, 2) pixel coordinates (u, v) with pixel centres at integers (OpenCV);
    world: (33, 3) metres, hip-centred, x right, y down, z away from the camera;
    visibility: (33,) in [0, 1];
    mask: (H, W) float32 person probability in [0, 1] (MediaPipe's segmentation), or None when
    the detector runs without segmentation.
    """

    image: np.ndarray
    world: np.ndarray
    visibility: np.ndarray
    mask: np.ndarray | None = None


class MediaPipePose:
    """MediaPipe Pose on RGB frames (one person).

    Args:
        model: 'lite', 'full' or 'heavy'.
        static_image_mode: detect in every frame (True) or track between frames (False, video).
        min_detection_confidence, min_tracking_confidence: MediaPipe's thresholds.
        segmentation: also return MediaPipe's person mask (PoseDetection.mask).
    """

    def __init__(self, model: str = "full", static_image_mode: bool = False,
                 min_detection_confidence: float = 0.5, min_tracking_confidence: float = 0.5,
                 segmentation: bool = False):
        if model not in MODEL_COMPLEXITIES:
            raise ValueError(f"model must be one of {', '.join(MODEL_COMPLEXITIES)}, got {model!r}")
        try:
            from mediapipe.python.solutions import pose
        except ImportError as error:
            raise ImportError("mediapipe is not installed: run scripts/install_mediapipe.sh") from error
        self._pose = pose.Pose(static_image_mode=static_image_mode, model_complexity=MODEL_COMPLEXITIES[model],
                               smooth_landmarks=not static_image_mode, enable_segmentation=segmentation,
                               min_detection_confidence=min_detection_confidence,
                               min_tracking_confidence=min_tracking_confidence)

    def close(self) -> None:
        self._pose.close()

    def __enter__(self) -> "MediaPipePose":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def detect(self, image: np.ndarray) -> PoseDetection | None:
        """Landmarks of the person in an (H, W, 3) uint8 RGB image, or None if nobody is found."""
        image = check_image(image)
        result = self._pose.process(image)
        if result.pose_landmarks is None or result.pose_world_landmarks is None:
            return None
        height, width = image.shape[:2]
        normalised = np.array([[p.x, p.y] for p in result.pose_landmarks.landmark], np.float64)
        world = np.array([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark], np.float64)
        visibility = np.array([p.visibility for p in result.pose_landmarks.landmark], np.float64)
        # MediaPipe's normalised x spans the image width with 0 at the left edge.
        pixels = normalised * np.array([width, height]) - 0.5
        if world.shape != (len(MEDIAPIPE_LANDMARKS), 3) or not np.all(np.isfinite(world)):
            return None
        mask = None if result.segmentation_mask is None else np.asarray(result.segmentation_mask, np.float32)
        return PoseDetection(pixels, world, np.clip(visibility, 0.0, 1.0), mask)


@dataclass
class HpsConfig:
    """Settings of the MediaPipe HPS backend."""

    model: str = setting("full", "MediaPipe pose model: lite, full or heavy")
    static_image_mode: bool = setting(False, "detect in every frame instead of tracking between frames")
    min_detection_confidence: float = setting(0.5, "MediaPipe person detection threshold, [0, 1]")
    min_tracking_confidence: float = setting(0.5, "MediaPipe landmark tracking threshold, [0, 1]")
    keyframe_interval: int = setting(30, "a full fit every this many frames (warm-started fits in between)")
    refit_rms_mm: float = setting(60.0, "a warm fit whose landmark residual exceeds this (mm) is redone in full")
    assumed_vertical_fov_deg: float = setting(DEFAULT_VERTICAL_FOV_DEG, "vertical field of view assumed for the translation when no "
                                                    "intrinsics are given, deg")
    segmentation: bool = setting(False, "also run MediaPipe's person segmentation (the mask the shape estimate "
                                        "and the silhouette refinement use)")
    refine_silhouette: bool = setting(False, "refine every frame's pose against MediaPipe's person mask "
                                             "(cha_core.hps.refine; needs segmentation)")
    fit: FitConfig = setting(factory=FitConfig, description="the keypoint fit of the body model")
    refine: RefineConfig = setting(factory=RefineConfig, description="the silhouette refinement")
    predict_between: bool = setting(True, "live: images that arrive while the detector is busy get body parameters "
                                          "predicted from the last two detections (cha_core.hps.predict; off: "
                                          "they are dropped)")
    prediction: PredictionConfig = setting(factory=PredictionConfig, description="the prediction between "
                                                                                  "detections")


@dataclass
class HpsFrame:
    """One frame's result: the estimate plus what produced it.

    intrinsics_used: (3, 3) K the translation was solved with (given or assumed);
    projected: (L, 2) pixels of the fitted FIT_LANDMARKS; detect_ms / fit_ms wall-clock times;
    full_fit: whether this frame ran a full (keyframe) fit; refined: the silhouette refinement
    (its ms included in fit_ms) or None.
    """

    estimate: BodyEstimate
    detection: PoseDetection
    fit: FitResult
    intrinsics_used: np.ndarray
    projected: np.ndarray
    detect_ms: float
    fit_ms: float
    full_fit: bool
    refined: RefinedPose | None = None


def assumed_intrinsics(width: int, height: int, vertical_fov_deg: float = DEFAULT_VERTICAL_FOV_DEG) -> np.ndarray:
    """(3, 3) pinhole K with square pixels, centred principal point and the given vertical FOV."""
    if not 1.0 < vertical_fov_deg < 179.0:
        raise ValueError(f"vertical_fov_deg must lie in (1, 179), got {vertical_fov_deg}")
    focal = 0.5 * height / np.tan(0.5 * np.deg2rad(vertical_fov_deg))
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def solve_translation(points: np.ndarray, pixels: np.ndarray, weights: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(3,) t minimising the linearised pinhole reprojection error of points + t.

    points (N, 3) camera-aligned metres, pixels (N, 2), weights (N,) >= 0, intrinsics (3, 3).
    Each point gives fx tx + skew ty - (u - cx) tz = (u - cx) Z - fx X - skew Y and
    fy ty - (v - cy) tz = (v - cy) Z - fy Y (multiplied out by the depth).
    """
    fx, skew, cx = intrinsics[0]
    fy, cy = intrinsics[1, 1], intrinsics[1, 2]
    du, dv = pixels[:, 0] - cx, pixels[:, 1] - cy
    X, Y, Z = points.T
    zeros, ones = np.zeros_like(du), np.ones_like(du)
    rows = np.concatenate([np.stack([fx * ones, skew * ones, -du], 1), np.stack([zeros, fy * ones, -dv], 1)])
    rhs = np.concatenate([du * Z - fx * X - skew * Y, dv * Z - fy * Y])
    w = np.sqrt(np.concatenate([weights, weights]))
    if np.count_nonzero(weights) < 2:
        raise ValueError("at least 2 weighted points are needed to place the body")
    solution, *_ = np.linalg.lstsq(rows * w[:, None], rhs * w, rcond=None)
    return solution


def project(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of camera-frame points (N, 3) (NaN behind the camera)."""
    depth = np.where(points[:, 2] > 1e-6, points[:, 2], np.nan)
    homogeneous = points @ np.asarray(intrinsics, np.float64).T
    return homogeneous[:, :2] / depth[:, None]


def weak_perspective_fit(points: np.ndarray, pixels: np.ndarray, weights: np.ndarray, width: int,
                         height: int) -> np.ndarray:
    """[s, tx, ty] with normalised image coordinates (2(u+1/2)/W - 1, 2(v+1/2)/H - 1) ≈ s (X + tx, Y + ty).

    points (N, 3) camera-frame metres, pixels (N, 2), weights (N,); weighted least squares.
    """
    normalised = np.stack([2.0 * (pixels[:, 0] + 0.5) / width - 1.0, 2.0 * (pixels[:, 1] + 0.5) / height - 1.0], 1)
    w = np.asarray(weights, np.float64)
    total = w.sum()
    if total <= 1e-12:
        raise ValueError("weak_perspective_fit needs positive total weight")
    mean_points = (w[:, None] * points[:, :2]).sum(0) / total
    mean_image = (w[:, None] * normalised).sum(0) / total
    centred_points = points[:, :2] - mean_points
    centred_image = normalised - mean_image
    spread = (w * (centred_points ** 2).sum(1)).sum()
    if spread <= 1e-12:
        raise ValueError("points are degenerate: no weak-perspective scale")
    scale = float((w * (centred_points * centred_image).sum(1)).sum() / spread)
    if scale <= 0:
        raise ValueError("weak-perspective scale is not positive (mirrored landmarks)")
    tx, ty = mean_image / scale - mean_points
    return np.array([scale, tx, ty])


class MediaPipeHps:
    """The HPS backend: RGB frames -> BodyEstimate (camera optical frame), one person.

    Args:
        config: backend settings.
        keypoint_model: the body's keypoint model; built from the default anny body if None
            (loads anny, ~1-3 s).
        detector: a MediaPipePose to use (built from config if None).
        refiner: the SilhouetteRefiner of keypoint_model's body (config.refine_silhouette); built
            from the default body when both are None.
    """

    def __init__(self, config: HpsConfig | None = None, keypoint_model: BodyKeypointModel | None = None,
                 detector: MediaPipePose | None = None, refiner: SilhouetteRefiner | None = None):
        self.config = config or HpsConfig()
        if self.config.keyframe_interval < 1:
            raise ValueError(f"keyframe_interval must be >= 1, got {self.config.keyframe_interval}")
        if self.config.refine_silhouette and not self.config.segmentation:
            raise ValueError("refine_silhouette needs segmentation (the person mask)")
        if self.config.refine_silhouette and refiner is None and keypoint_model is not None:
            raise ValueError("refine_silhouette with a given keypoint_model needs the refiner of that body")
        if keypoint_model is None:
            from cha_core.avatar.body_avatar import make_body_avatar

            avatar = make_body_avatar(None, "hps-default")
            keypoint_model, tpose_vertices = keypoint_model_from_avatar(avatar)
            if self.config.refine_silhouette and refiner is None:
                refiner = SilhouetteRefiner(avatar, keypoint_model, tpose_vertices, self.config.refine)
        self.keypoint_model = keypoint_model
        self.refiner = refiner if self.config.refine_silhouette else None
        self.fitter = KeypointFitter(keypoint_model, self.config.fit)
        self.detector = detector or MediaPipePose(self.config.model, self.config.static_image_mode,
                                                  self.config.min_detection_confidence,
                                                  self.config.min_tracking_confidence,
                                                  self.config.segmentation)
        self.previous: FitResult | None = None
        self.frames_since_keyframe = 0

    def close(self) -> None:
        self.detector.close()

    def reset(self) -> None:
        """Forget the previous frame (the next frame runs a full fit)."""
        self.previous = None
        self.frames_since_keyframe = 0

    def estimate(self, image: np.ndarray, intrinsics: np.ndarray | None = None,
                 frame_id: str = "camera") -> HpsFrame | None:
        """Body parameters for one (H, W, 3) uint8 RGB frame; None when no person is detected.

        intrinsics: (3, 3) K of the camera (pixels) or None. Raises ValueError for a bad image
        or intrinsics.
        """
        image = check_image(image)
        height, width = image.shape[:2]
        if intrinsics is not None:
            intrinsics = np.asarray(intrinsics, np.float64)
            if intrinsics.shape != (3, 3) or not np.all(np.isfinite(intrinsics)) or intrinsics[0, 0] <= 0 \
                    or intrinsics[1, 1] <= 0:
                raise ValueError("intrinsics must be a finite (3, 3) K with positive focal lengths")
        start = time.perf_counter()
        detection = self.detector.detect(image)
        detect_ms = 1000.0 * (time.perf_counter() - start)
        if detection is None:
            self.reset()
            return None
        start = time.perf_counter()
        fit, full = self._fit(detection)
        return self._frame(detection, fit, full, intrinsics, width, height, frame_id, detect_ms, start)

    def _fit(self, detection: PoseDetection) -> tuple[FitResult, bool]:
        targets, confidence = landmark_targets(detection.world, detection.visibility)
        keyframe = self.previous is None or self.frames_since_keyframe >= self.config.keyframe_interval
        fit = None
        if not keyframe:
            fit = self.fitter.fit(targets, confidence, previous=self.previous)
            keyframe = fit.rms_mm > self.config.refit_rms_mm
        if keyframe:
            fit = self.fitter.fit(targets, confidence)
            self.frames_since_keyframe = 0
        self.frames_since_keyframe += 1
        self.previous = fit
        return fit, keyframe

    def _frame(self, detection: PoseDetection, fit: FitResult, full: bool, intrinsics: np.ndarray | None,
               width: int, height: int, frame_id: str, detect_ms: float, fit_start: float) -> HpsFrame:
        targets, confidence = landmark_targets(detection.world, detection.visibility)
        rows = [LANDMARK_INDEX[name] for name in FIT_LANDMARKS]
        pixels = detection.image[rows]
        weights = np.where(confidence >= self.config.fit.min_confidence, confidence, 0.0)
        camera = intrinsics if intrinsics is not None else assumed_intrinsics(
            width, height, self.config.assumed_vertical_fov_deg)
        offset = solve_translation(fit.landmarks, pixels, weights, camera)
        points, transl = fit.landmarks + offset, fit.transl + offset
        global_orient, body_pose, refined = fit.global_orient, fit.body_pose, None
        if self.refiner is not None and detection.mask is not None:
            refined = self.refiner.refine(fit, offset, targets, confidence, pixels, detection.mask, camera)
            points, transl = refined.landmarks, refined.transl
            global_orient, body_pose = refined.global_orient, refined.body_pose
        fit_ms = 1000.0 * (time.perf_counter() - fit_start)
        _, joint_confidence = landmarks_to_smplx(detection.world, detection.visibility, self.keypoint_model)
        overall = float(np.median(joint_confidence) * np.exp(-fit.rms_mm / 100.0))
        params = SmplxParams(global_orient=global_orient.astype(np.float32),
                             body_pose=body_pose.astype(np.float32), transl=transl.astype(np.float32),
                             joint_confidence=joint_confidence.astype(np.float32), confidence=overall)
        if intrinsics is None and width == height:
            weak = weak_perspective_fit(points, pixels, weights, width, height).astype(np.float32)
            estimate = BodyEstimate(params, CAMERA_WEAK_PERSPECTIVE, weak_perspective=weak, frame_id=frame_id)
        else:
            estimate = BodyEstimate(params, CAMERA_PINHOLE, intrinsics=camera, frame_id=frame_id)
        estimate.validate()
        return HpsFrame(estimate, detection, fit, camera, project(points, camera), detect_ms, fit_ms, full, refined)
