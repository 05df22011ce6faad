"""Silhouette-true pose refinement of one frame: keypoints plus the person mask (numpy, float64).

Starts from the keypoint fit (cha_core.hps.fitting) placed in the camera frame and runs a few
robust Gauss-Newton iterations (cha_core.hps.silhouette.robust_gauss_newton) on the 22 SMPL-X
joint rotations (local increments) and the translation, with residuals:
- the fit's own 3D landmark term (MediaPipe world landmarks, scaled, shifted into the camera frame);
- the FIT_LANDMARKS projected vs MediaPipe's 2D landmarks (keypoint_sigma_px);
- silhouette inside and coverage terms on a fixed sample of body vertices (silhouette_sigma_px,
  coverage_sigma_px) against the person mask (MediaPipe's segmentation);
- a pull of every rotation towards the keypoint fit (deviation_weight per rad).

The body is a rigid-attachment surrogate for speed: each sampled vertex moves with the SMPL-X
joint that carries its dominant skin bone (offset from that joint at the zero pose), so the
points and Jacobians come from KeypointFitter's kinematics; blending near joints is left out.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cha_core.config import setting
from cha_core.hps.fitting import FitResult, KeypointFitter, _exp, _log
from cha_core.hps.silhouette import (SilhouetteTarget, coverage_residuals, inside_residuals, keypoint_residuals,
                                     robust_gauss_newton)


@dataclass
class RefineConfig:
    """Settings of the per-frame silhouette refinement (pixels, metres, radians)."""

    iterations: int = setting(4, "Gauss-Newton iterations per frame (warm-started from the keypoint fit)")
    vertex_samples: int = setting(800, "body vertices sampled for the outside-the-mask term")
    contour_samples: int = setting(200, "mask contour points sampled for the coverage term")
    keypoint_sigma_px: float = setting(4.0, "2D keypoint residual scale, px")
    silhouette_sigma_px: float = setting(2.0, "outside-the-mask residual scale, px")
    coverage_sigma_px: float = setting(4.0, "uncovered-mask residual scale, px")
    landmark_sigma_m: float = setting(0.05, "3D landmark residual scale, m")
    deviation_weight: float = setting(3.0, "residual per rad of a joint's rotation away from the keypoint fit")
    min_visibility: float = setting(0.3, "landmarks below this visibility are left out")
    seed: int = setting(0, "seed of the vertex and contour sampling")


@dataclass
class RefinedPose:
    """global_orient (3,), body_pose (21, 3), transl (3,) in the camera frame; landmarks (L, 3)
    camera-frame FIT_LANDMARKS; inside_px / coverage_px mean distances before and after; ms."""

    global_orient: np.ndarray
    body_pose: np.ndarray
    transl: np.ndarray
    landmarks: np.ndarray
    inside_px: tuple[float, float]
    coverage_px: tuple[float, float]
    ms: float


def vertex_attachments(avatar, keypoint_model, tpose_vertices: np.ndarray, count: int,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(joint (M,), offset (M, 3)) of `count` sampled body vertices attached to SMPL-X joints.

    avatar: the body's Avatar (anny skeleton, skin weights sorted by weight); tpose_vertices
    (V, 3) the body at the zero SMPL-X pose (keypoint_model_from_avatar's second value).
    """
    from cha_core.body.smplx_adapter import SmplxAdapter

    adapter = SmplxAdapter(avatar.skeleton)
    joint_of_bone = {bone: joint for joint, bone in enumerate(adapter.position_bones)}
    parents = avatar.skeleton.parents
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(len(tpose_vertices), size=min(count, len(tpose_vertices)), replace=False))
    dominant = avatar.body.skin_bones[rows, np.argmax(avatar.body.skin_weights[rows], axis=1)]
    joints = np.empty(len(rows), np.int64)
    for index, bone in enumerate(dominant):
        while bone >= 0 and bone not in joint_of_bone:
            bone = parents[bone]
        joints[index] = joint_of_bone.get(int(bone), 0)
    offsets = np.asarray(tpose_vertices, np.float64)[rows] - keypoint_model.rest_joints[joints]
    return joints, offsets


class SilhouetteRefiner:
    """Refines keypoint fits against a person mask (see the module docstring).

    Args:
        avatar: the body Avatar the fit drives; keypoint_model / tpose_vertices: its
            keypoint_model_from_avatar() values; config: settings.
    """

    def __init__(self, avatar, keypoint_model, tpose_vertices: np.ndarray, config: RefineConfig | None = None):
        self.config = config or RefineConfig()
        self.landmarks = KeypointFitter(keypoint_model)
        self.surface = KeypointFitter(keypoint_model, attachments=vertex_attachments(
            avatar, keypoint_model, tpose_vertices, self.config.vertex_samples, self.config.seed))

    def refine(self, fit: FitResult, offset: np.ndarray, targets: np.ndarray, confidence: np.ndarray,
               pixels: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray) -> RefinedPose:
        """The fit's pose refined in the camera frame.

        fit: the keypoint fit (landmark frame); offset (3,) its camera translation
        (solve_translation); targets (L, 3) / confidence (L,) the FIT_LANDMARKS world landmarks
        and visibility (unscaled; fit.scale is applied); pixels (L, 2) their image landmarks;
        mask (H, W) person probability or bool; intrinsics (3, 3).
        """
        start = time.perf_counter()
        config = self.config
        target = SilhouetteTarget.from_mask(mask, intrinsics, config.contour_samples, seed=config.seed)
        rest = _exp(np.concatenate([fit.global_orient[None], fit.body_pose]))
        transl = np.asarray(fit.transl, np.float64) + offset
        world_targets = np.asarray(targets, np.float64) * fit.scale + offset
        used = np.where(confidence >= config.min_visibility, confidence, 0.0)
        sqrt_used = np.sqrt(used)

        def evaluate(x):
            rotations = rest @ _exp(x[:66].reshape(22, 3))
            translation = transl + x[66:]
            points, point_jacobian = self.landmarks.point_jacobian(rotations, translation)
            surface, surface_jacobian = self.surface.point_jacobian(rotations, translation)
            landmark = ((points - world_targets) * sqrt_used[:, None] / config.landmark_sigma_m).ravel()
            landmark_jacobian = (point_jacobian * (sqrt_used / config.landmark_sigma_m)[:, None, None]).reshape(-1, 69)
            keys, keys_jacobian = keypoint_residuals(points, point_jacobian, pixels, sqrt_used, intrinsics,
                                                     config.keypoint_sigma_px)
            inside, inside_jacobian = inside_residuals(surface, surface_jacobian, target, config.silhouette_sigma_px)
            balance = np.sqrt(len(target.contour) / len(surface))
            cover, cover_jacobian = coverage_residuals(surface, surface_jacobian, target, config.coverage_sigma_px)
            deviation_jacobian = np.zeros((66, 69))
            deviation_jacobian[:, :66] = config.deviation_weight * np.eye(66)
            residuals = np.concatenate([landmark, keys, balance * inside, cover, config.deviation_weight * x[:66]])
            jacobian = np.concatenate([landmark_jacobian, keys_jacobian, balance * inside_jacobian, cover_jacobian,
                                       deviation_jacobian])
            return residuals, jacobian, (config.silhouette_sigma_px * inside.mean(), config.coverage_sigma_px * cover.mean())

        limit = np.full(69, np.inf)
        before = evaluate(np.zeros(69))[2]
        x, _ = robust_gauss_newton(lambda z: evaluate(z)[:2], np.zeros(69), -limit, limit, config.iterations)
        after = evaluate(x)[2]
        rotations = rest @ _exp(x[:66].reshape(22, 3))
        translation = transl + x[66:]
        pose = _log(rotations)
        landmarks = self.landmarks.forward(rotations, translation)[2]
        return RefinedPose(pose[0], pose[1:], translation, landmarks, (before[0], after[0]), (before[1], after[1]),
                           1000.0 * (time.perf_counter() - start))
