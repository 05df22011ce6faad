"""Fitting the body model's SMPL-X joints to MediaPipe pose landmarks (numpy; torch only to build the model).

Landmarks. MediaPipe Pose gives 33 landmarks (MEDIAPIPE_LANDMARKS). Its world landmarks are
metres with the origin at the centre of the hips and axes aligned with the camera (x right,
y down, z away from the camera), so a body fitted in that frame has its global_orient in the
camera optical frame directly. "left" is the person's left, as in SMPL-X.

Model landmarks. Each MediaPipe landmark used by the fit is a point rigidly attached to one
SMPL-X joint of the default anny body (BodyKeypointModel): shoulders, elbows, wrists, hips,
knees and ankles are the joints themselves; heels and toe tips (foot_index) are mesh points
attached to the ankle and foot joints; nose, eyes and ears are mesh / eye-bone points attached
to the head. Positions follow SMPL-X kinematics (p_child = p_parent + R_parent · d, d the
offset at the zero SMPL-X pose), which is exactly how cha_core.body.smplx_adapter drives
anny's joints (tests check the two agree).

SMPL-X joints from landmarks (landmarks_to_smplx, the table the per-joint confidence and the
landmark baseline use; v = visibility):

    SMPL-X joint          from MediaPipe landmarks                    confidence
    pelvis                midpoint of left_hip, right_hip             min v(hips)
    left/right_hip        left/right_hip                              v
    left/right_knee       left/right_knee                             v
    left/right_ankle      left/right_ankle                            v
    left/right_foot       0.3 heel + 0.7 foot_index (toe base)        min v
    left/right_shoulder   left/right_shoulder                         v
    left/right_elbow      left/right_elbow                            v
    left/right_wrist      left/right_wrist                            v
    head                  midpoint of ears + the model's rest         min v(ears, nose)
                          ear-midpoint -> head offset (torso-rotated)
    neck, spine1-3,       the model's rest joint carried by the       0.5 min v(hips, shoulders)
    left/right_collar     similarity aligning the rest hips+shoulders
                          onto the observed ones (neck is NOT the
                          shoulder midpoint: anny's neck01 sits 9 cm
                          above it)

Fit. Levenberg-Marquardt on (global_orient, body_pose 21x3, transl) with residuals:
confidence-weighted landmark distances (targets scaled by the ratio of the model's to the
observed limb lengths, so the default body fits any person's proportions), a per-joint
quadratic pose prior towards the zero pose (strong on the unobserved spine, neck and
collars, and on the limbs' twist), one-sided knee/elbow hyper-extension limits, and in
warm-started frames a term towards the previous frame. A full fit (keyframes) starts from the
torso's Kabsch rotation; a warm-started fit runs a few iterations from the previous result.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cha_core.config import setting
from cha_core.body.smplx_layout import NUM_BODY_JOINTS, SMPLX_BODY_JOINTS, SMPLX_BODY_PARENTS
from cha_core.metrics.alignment import similarity_align, similarity_transform

MEDIAPIPE_LANDMARKS: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_pinky", "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
"""The 33 MediaPipe Pose landmarks, in MediaPipe's order."""

LANDMARK_INDEX = {name: index for index, name in enumerate(MEDIAPIPE_LANDMARKS)}
JOINT_INDEX = {name: index for index, name in enumerate(SMPLX_BODY_JOINTS)}

_JOINT_LANDMARKS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
FIT_LANDMARKS: tuple[str, ...] = tuple(
    f"{side}_{part}" for part in _JOINT_LANDMARKS for side in ("left", "right")) + (
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
    "nose", "left_eye", "right_eye", "left_ear", "right_ear")
"""MediaPipe landmarks the fit uses (hands' pinky/index/thumb and mouth are left out)."""

LIMB_SEGMENTS: tuple[tuple[str, str], ...] = tuple(
    (f"{side}_{a}", f"{side}_{b}") for side in ("left", "right")
    for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"), ("knee", "ankle"))) + (
    ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"),
    ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"))
"""Landmark pairs whose lengths set the target scale."""

_TORSO_LANDMARKS = ("left_hip", "right_hip", "left_shoulder", "right_shoulder")
_CARRIED_JOINTS = ("spine1", "spine2", "spine3", "neck", "left_collar", "right_collar")


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.maximum(length, 1e-9)


@dataclass
class BodyKeypointModel:
    """The default body's joints and MediaPipe-equivalent points at the zero SMPL-X pose.

    rest_joints: (22, 3) SMPL-X joint positions (smplx_joint_positions at zero pose, pelvis at
    the origin, x = body's left, y up, z forward). landmark_joint: (L,) SMPL-X joint each of
    FIT_LANDMARKS is attached to; landmark_offset: (L, 3) its offset from that joint at zero pose.
    """

    rest_joints: np.ndarray
    landmark_joint: np.ndarray
    landmark_offset: np.ndarray

    def __post_init__(self) -> None:
        self.rest_joints = np.asarray(self.rest_joints, np.float64)
        self.landmark_joint = np.asarray(self.landmark_joint, np.int64)
        self.landmark_offset = np.asarray(self.landmark_offset, np.float64)
        count = len(FIT_LANDMARKS)
        if self.rest_joints.shape != (len(SMPLX_BODY_JOINTS), 3):
            raise ValueError(f"rest_joints must be (22, 3), got {self.rest_joints.shape}")
        if self.landmark_joint.shape != (count,) or self.landmark_offset.shape != (count, 3):
            raise ValueError(f"landmark_joint/offset must be ({count},)/({count}, 3)")

    @classmethod
    def from_tpose(cls, rest_joints: np.ndarray, vertices: np.ndarray, eye_centres: np.ndarray) -> "BodyKeypointModel":
        """Build from the body at the zero SMPL-X pose.

        rest_joints (22, 3); vertices (V, 3) of the posed mesh; eye_centres (2, 3) left, right
        eye-bone heads. Heels, toe tips, nose and ears are picked as extreme mesh vertices.
        """
        joints = np.asarray(rest_joints, np.float64)
        vertices = np.asarray(vertices, np.float64)
        head = joints[JOINT_INDEX["head"]]
        eye_height = float(np.mean(eye_centres[:, 1]))
        points: dict[str, np.ndarray] = {}
        for side, sign in (("left", 1.0), ("right", -1.0)):
            ankle = joints[JOINT_INDEX[f"{side}_ankle"]]
            near_foot = vertices[(np.abs(vertices[:, 0] - ankle[0]) < 0.07) & (vertices[:, 1] < ankle[1] + 0.03)]
            if len(near_foot) == 0:
                raise ValueError(f"no mesh vertices around the {side} foot")
            points[f"{side}_heel"] = near_foot[np.argmin(near_foot[:, 2])]
            points[f"{side}_foot_index"] = near_foot[np.argmax(near_foot[:, 2])]
            ear_band = vertices[(np.abs(vertices[:, 1] - (eye_height - 0.02)) < 0.02)
                                & (vertices[:, 2] < eye_centres[0, 2] - 0.03) & (vertices[:, 2] > head[2] - 0.1)
                                & (sign * vertices[:, 0] > 0)]
            if len(ear_band) == 0:
                raise ValueError(f"no mesh vertices around the {side} ear")
            points[f"{side}_ear"] = ear_band[np.argmax(sign * ear_band[:, 0])]
        points["left_eye"], points["right_eye"] = eye_centres[0], eye_centres[1]
        nose_band = vertices[(np.abs(vertices[:, 0]) < 0.015) & (vertices[:, 1] < eye_height)
                             & (vertices[:, 1] > eye_height - 0.07)]
        if len(nose_band) == 0:
            raise ValueError("no mesh vertices around the nose")
        points["nose"] = nose_band[np.argmax(nose_band[:, 2])]
        attach = {"heel": "ankle", "foot_index": "foot"}
        landmark_joint, landmark_offset = [], []
        for name in FIT_LANDMARKS:
            side, _, part = name.partition("_")
            if part in _JOINT_LANDMARKS:
                joint, offset = name, np.zeros(3)
            elif part in attach:
                joint = f"{side}_{attach[part]}"
                offset = points[name] - joints[JOINT_INDEX[joint]]
            else:
                joint, offset = "head", points[name] - head
            landmark_joint.append(JOINT_INDEX[joint])
            landmark_offset.append(offset)
        return cls(joints, np.array(landmark_joint), np.array(landmark_offset))

    def rest_landmarks(self) -> np.ndarray:
        """(L, 3) FIT_LANDMARKS positions at the zero pose."""
        return self.rest_joints[self.landmark_joint] + self.landmark_offset


def joint_attachments() -> tuple[np.ndarray, np.ndarray]:
    """KeypointFitter attachments of the 22 SMPL-X joints themselves (for fitting joint positions)."""
    return np.arange(len(SMPLX_BODY_JOINTS)), np.zeros((len(SMPLX_BODY_JOINTS), 3))


def landmark_targets(world: np.ndarray, visibility: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FIT_LANDMARKS rows of MediaPipe world landmarks: ((L, 3) positions, (L,) visibility in [0, 1])."""
    world, visibility = _check_landmarks(world, visibility)
    rows = [LANDMARK_INDEX[name] for name in FIT_LANDMARKS]
    return world[rows], np.clip(visibility[rows], 0.0, 1.0)


def _check_landmarks(world, visibility) -> tuple[np.ndarray, np.ndarray]:
    world = np.asarray(world, np.float64)
    visibility = np.asarray(visibility, np.float64)
    if world.shape != (len(MEDIAPIPE_LANDMARKS), 3) or visibility.shape != (len(MEDIAPIPE_LANDMARKS),):
        raise ValueError(f"expected (33, 3) landmarks and (33,) visibility, got {world.shape}, {visibility.shape}")
    if not (np.all(np.isfinite(world)) and np.all(np.isfinite(visibility))):
        raise ValueError("landmarks contain NaN or inf")
    return world, visibility


def target_scale(model: BodyKeypointModel, targets: np.ndarray, confidence: np.ndarray) -> float:
    """Ratio of the model's to the observed LIMB_SEGMENTS lengths (confidence weighted); 1 if unknown."""
    rest = model.rest_landmarks()
    index = {name: i for i, name in enumerate(FIT_LANDMARKS)}
    model_length = observed_length = 0.0
    for a, b in LIMB_SEGMENTS:
        weight = min(confidence[index[a]], confidence[index[b]])
        model_length += weight * np.linalg.norm(rest[index[a]] - rest[index[b]])
        observed_length += weight * np.linalg.norm(targets[index[a]] - targets[index[b]])
    return model_length / observed_length if observed_length > 1e-6 else 1.0


def landmarks_to_smplx(world: np.ndarray, visibility: np.ndarray,
                       model: BodyKeypointModel) -> tuple[np.ndarray, np.ndarray]:
    """SMPL-X body joints from MediaPipe world landmarks (the table in the module docstring).

    world: (33, 3) metres; visibility: (33,) in [0, 1]; model: gives the rest offsets of the
    joints MediaPipe does not observe. Returns (22, 3) joints in the landmarks' frame and
    (22,) confidence in [0, 1].
    """
    world, visibility = _check_landmarks(world, visibility)
    visibility = np.clip(visibility, 0.0, 1.0)

    def lm(name: str) -> np.ndarray:
        return world[LANDMARK_INDEX[name]]

    def vis(*names: str) -> float:
        return float(min(visibility[LANDMARK_INDEX[name]] for name in names))

    joints = np.zeros((len(SMPLX_BODY_JOINTS), 3))
    confidence = np.zeros(len(SMPLX_BODY_JOINTS))
    joints[0] = 0.5 * (lm("left_hip") + lm("right_hip"))
    confidence[0] = vis("left_hip", "right_hip")
    for side in ("left", "right"):
        for part in _JOINT_LANDMARKS:
            joints[JOINT_INDEX[f"{side}_{part}"]] = lm(f"{side}_{part}")
            confidence[JOINT_INDEX[f"{side}_{part}"]] = vis(f"{side}_{part}")
        joints[JOINT_INDEX[f"{side}_foot"]] = 0.3 * lm(f"{side}_heel") + 0.7 * lm(f"{side}_foot_index")
        confidence[JOINT_INDEX[f"{side}_foot"]] = vis(f"{side}_heel", f"{side}_foot_index")
    rest = model.rest_joints
    rest_torso = np.stack([rest[JOINT_INDEX[name]] for name in _TORSO_LANDMARKS])
    scale, rotation, translation = similarity_transform(rest_torso, np.stack([lm(n) for n in _TORSO_LANDMARKS]))
    torso_confidence = vis(*_TORSO_LANDMARKS)
    for name in _CARRIED_JOINTS:
        joints[JOINT_INDEX[name]] = scale * rotation @ rest[JOINT_INDEX[name]] + translation
        confidence[JOINT_INDEX[name]] = 0.5 * torso_confidence
    rest_landmarks = {name: point for name, point in zip(FIT_LANDMARKS, model.rest_landmarks())}
    rest_ear_mid = 0.5 * (rest_landmarks["left_ear"] + rest_landmarks["right_ear"])
    ear_mid = 0.5 * (lm("left_ear") + lm("right_ear"))
    joints[JOINT_INDEX["head"]] = ear_mid + scale * rotation @ (rest[JOINT_INDEX["head"]] - rest_ear_mid)
    confidence[JOINT_INDEX["head"]] = vis("left_ear", "right_ear", "nose")
    return joints, confidence


@dataclass
class FitConfig:
    """Weights and iteration counts of the keypoint fit (residuals are metres or radians)."""

    full_iterations: int = setting(25, "Levenberg-Marquardt iterations of a full fit (keyframes)")
    warm_iterations: int = setting(3, "iterations of a fit warm-started from the previous frame")
    landmark_weight: float = setting(1.0, "weight of the landmark residuals (m)")
    prior_weight: float = setting(3e-4, "pose prior on observed limb joints (per rad)")
    torso_prior_weight: float = setting(5e-3, "pose prior on the spine, neck and collars (not observed directly)")
    twist_prior_weight: float = setting(2e-3, "prior on the limbs' rotation about their bone axis (not observable "
                                              "from joint positions)")
    limit_weight: float = setting(1.0, "knee / elbow hyper-extension penalty")
    temporal_weight: float = setting(0.01, "pull towards the previous frame's pose in warm-started fits")
    min_confidence: float = setting(0.2, "landmarks below this visibility are left out of the fit")
    damping: float = setting(1e-3, "initial Levenberg-Marquardt damping (relative to the normal matrix diagonal)")


@dataclass
class FitResult:
    """A fitted pose. global_orient (3,), body_pose (21, 3), transl (3,) in the landmarks' frame;
    joints (22, 3) fitted SMPL-X joints there; scale: targets were multiplied by it (model/observed);
    rms_mm: confidence-weighted landmark residual after scaling; iterations run."""

    global_orient: np.ndarray
    body_pose: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    scale: float
    rms_mm: float
    iterations: int
    landmarks: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    """(L, 3) fitted FIT_LANDMARKS positions (model scale)."""


def _prior_weights(config: FitConfig) -> np.ndarray:
    """(21, 3) per-axis prior weights of body_pose."""
    weights = np.full((NUM_BODY_JOINTS, 3), config.prior_weight)
    for name in ("spine1", "spine2", "spine3", "neck", "left_collar", "right_collar"):
        weights[JOINT_INDEX[name] - 1] = config.torso_prior_weight
    for side in ("left", "right"):
        # Arms lie along x at the zero pose, legs along y: those axes are the twist.
        for part in ("shoulder", "elbow"):
            weights[JOINT_INDEX[f"{side}_{part}"] - 1, 0] = config.twist_prior_weight
        for part in ("hip", "knee"):
            weights[JOINT_INDEX[f"{side}_{part}"] - 1, 1] = config.twist_prior_weight
        # The knee is a hinge about x; wrists and feet are barely observed.
        weights[JOINT_INDEX[f"{side}_knee"] - 1, 2] = config.torso_prior_weight
        for part in ("wrist", "foot", "ankle"):
            weights[JOINT_INDEX[f"{side}_{part}"] - 1] = config.torso_prior_weight
    return weights


def _skew(vectors: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(vectors, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*vectors.shape[:-1], 3, 3)


def _exp(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues, series near zero)."""
    angle_sq = (rotvecs ** 2).sum(-1)[..., None, None]
    angle = np.sqrt(angle_sq)
    small = angle_sq < 1e-10
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle_sq / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle_sq / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    cross = _skew(rotvecs)
    return np.eye(3) + a * cross + b * (cross @ cross)


def _log(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle, angle in [0, pi] (atan2 of sine and cosine)."""
    from scipy.spatial.transform import Rotation

    flat = rotations.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(*rotations.shape[:-2], 3)


def _inverse_right_jacobian(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3, 3) d log(exp(w) exp(d)) / dd at d = 0 (inverse right Jacobian of SO(3))."""
    angle = np.linalg.norm(rotvecs, axis=-1)[..., None, None]
    cross = _skew(rotvecs)
    small = angle < 1e-4
    safe = np.where(small, 1.0, angle)
    half = 0.5 * safe
    # 1/theta^2 - (1 + cos)/(2 theta sin) written with the half angle: stable up to theta ~ pi.
    coefficient = np.where(small, 1.0 / 12.0, (1.0 - half * np.cos(half) / np.maximum(np.sin(half), 1e-12))
                           / (safe * safe))
    return np.eye(3) + 0.5 * cross + coefficient * (cross @ cross)


class KeypointFitter:
    """Fits SMPL-X pose parameters of the default body to 3D points attached to its joints.

    Levenberg-Marquardt on rotation matrices with local increments R_j <- R_j exp(d_j) and
    analytic Jacobians (float64 numpy, about 0.2 ms per iteration).

    Args:
        model: the body's keypoint model.
        config: weights and iteration counts.
        attachments: (joint (P,), offset (P, 3)) of the fitted points; the MediaPipe
            FIT_LANDMARKS of the model by default (joint_attachments() for the 22 joints).
    """

    PARAMETERS = 3 + 3 * NUM_BODY_JOINTS + 3

    def __init__(self, model: BodyKeypointModel, config: FitConfig | None = None,
                 attachments: tuple[np.ndarray, np.ndarray] | None = None):
        self.model = model
        self.config = config or FitConfig()
        joint, offset = attachments if attachments is not None else (model.landmark_joint, model.landmark_offset)
        self.point_joint = np.asarray(joint, np.int64)
        self.point_offset = np.asarray(offset, np.float64)
        if self.point_offset.shape != (len(self.point_joint), 3):
            raise ValueError("attachments need (P,) joints and (P, 3) offsets")
        parents = np.asarray(SMPLX_BODY_PARENTS)
        offsets = model.rest_joints - model.rest_joints[np.maximum(parents, 0)]
        offsets[0] = model.rest_joints[0]
        self._offsets = offsets
        ancestors = np.zeros((len(SMPLX_BODY_JOINTS), len(SMPLX_BODY_JOINTS)), bool)
        for j in range(len(SMPLX_BODY_JOINTS)):
            k = j
            while k >= 0:
                ancestors[j, k] = True
                k = parents[k]
        # A point moves with every joint from the root to the joint it is attached to.
        self._moves = ancestors[self.point_joint]
        self._prior = np.sqrt(_prior_weights(self.config))
        limits = np.zeros((NUM_BODY_JOINTS, 3))
        for side, elbow_flexion in (("left", -1.0), ("right", 1.0)):
            # Knee flexion is +x; elbow flexion turns the forearm forward: -y (left), +y (right).
            limits[JOINT_INDEX[f"{side}_knee"] - 1, 0] = 1.0
            limits[JOINT_INDEX[f"{side}_elbow"] - 1, 1] = elbow_flexion
        self._limit_sign = limits

    def forward(self, rotations: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rotations (22, 3, 3) local, transl (3,) -> (joints (22, 3), world rotations (22, 3, 3), points (P, 3))."""
        world = np.empty_like(rotations)
        joints = np.empty((len(SMPLX_BODY_JOINTS), 3))
        world[0] = rotations[0]
        joints[0] = self._offsets[0] + transl
        for joint in range(1, len(SMPLX_BODY_JOINTS)):
            parent = SMPLX_BODY_PARENTS[joint]
            world[joint] = world[parent] @ rotations[joint]
            joints[joint] = joints[parent] + world[parent] @ self._offsets[joint]
        points = joints[self.point_joint] + np.einsum("pij,pj->pi", world[self.point_joint], self.point_offset)
        return joints, world, points

    def point_jacobian(self, rotations: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (P, 3) and their Jacobian (P, 3, 69) with respect to the local rotation increments
        R_j <- R_j exp(d_j) of the 22 joints (66) and transl (3)."""
        joints, world, points = self.forward(rotations, transl)
        lever = points[:, None, :] - joints[None, :, :]
        # d point / d d_j = -[p - p_j]x R_j (world rotation of joint j) for the joints it moves with.
        rotation_jacobian = -_skew(lever) @ world[None]
        rotation_jacobian *= self._moves[:, :, None, None]
        jacobian = np.empty((len(points), 3, self.PARAMETERS))
        jacobian[:, :, :66] = rotation_jacobian.transpose(0, 2, 1, 3).reshape(len(points), 3, 66)
        jacobian[:, :, 66:] = np.eye(3)
        return points, jacobian

    def points(self, global_orient: np.ndarray, body_pose: np.ndarray, transl: np.ndarray) -> np.ndarray:
        """(P, 3) fitted points for axis-angle parameters (global_orient (3,), body_pose (21, 3), transl (3,))."""
        pose = np.concatenate([np.reshape(global_orient, (1, 3)), np.reshape(body_pose, (21, 3))])
        return self.forward(_exp(pose), np.asarray(transl, np.float64))[2]

    def _pose_terms(self, pose: np.ndarray, previous: np.ndarray, temporal: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-joint pose residual scales (K, 22, 3) and values (K, 22, 3): prior, limits, temporal."""
        scales = np.zeros((3, 22, 3))
        values = np.zeros((3, 22, 3))
        body = pose[1:]
        scales[0, 1:] = self._prior
        values[0, 1:] = body
        bent_wrong = (self._limit_sign * body) < 0.0
        scales[1, 1:] = np.sqrt(self.config.limit_weight) * bent_wrong
        values[1, 1:] = body
        # Difference of axis-angles (not the geodesic): consistent with the prior's parameters.
        scales[2] = temporal
        values[2] = pose - previous
        return scales, values

    def _cost(self, rotations, transl, targets, sqrt_weights, previous, temporal) -> float:
        points = self.forward(rotations, transl)[2]
        scales, values = self._pose_terms(_log(rotations), previous, temporal)
        return float((((points - targets) * sqrt_weights[:, None]) ** 2).sum() + ((scales * values) ** 2).sum())

    def _linearise(self, rotations, transl, targets, sqrt_weights, previous, temporal):
        """Gauss-Newton normal matrix (69, 69), gradient (69,) and cost at the current pose.

        Parameters are the local rotation increments of the 22 joints (66) and transl (3).
        """
        points, data_jacobian = self.point_jacobian(rotations, transl)
        data_jacobian = data_jacobian * sqrt_weights[:, None, None]
        data_jacobian = data_jacobian.reshape(-1, self.PARAMETERS)
        data_residual = ((points - targets) * sqrt_weights[:, None]).reshape(-1)
        # einsum, not BLAS: these products are small, and threaded BLAS stalls on a busy machine.
        normal = np.einsum("ri,rj->ij", data_jacobian, data_jacobian)
        gradient = np.einsum("ri,r->i", data_jacobian, data_residual)
        pose = _log(rotations)
        log_jacobian = _inverse_right_jacobian(pose)
        scales, values = self._pose_terms(pose, previous, temporal)
        # Each pose term touches one joint: its normal-matrix block is 3x3 on the diagonal.
        blocks = scales[:, :, :, None] * log_jacobian[None]
        block_normal = np.einsum("kjai,kjab->jib", blocks, blocks)
        block_gradient = np.einsum("kjai,kja->ji", blocks, scales * values)
        joints_index = np.arange(22)
        normal_view = normal[:66, :66].reshape(22, 3, 22, 3)
        normal_view[joints_index, :, joints_index, :] += block_normal
        normal[:66, :66] = normal_view.reshape(66, 66)
        gradient[:66] += block_gradient.reshape(-1)
        cost = float(data_residual @ data_residual + ((scales * values) ** 2).sum())
        return normal, gradient, cost

    def initial_params(self, targets: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rotations (22, 3, 3), transl (3,)): zero body pose, the root from the torso's rotation."""
        rotations = np.repeat(np.eye(3)[None], 22, axis=0)
        index = self._torso_points()
        rest = self.forward(rotations, np.zeros(3))[2][index]
        weights = np.maximum(confidence[index], 1e-3)
        _, rotation, translation = similarity_transform(rest, targets[index], weights)
        rotations[0] = rotation
        return rotations, translation

    def fit(self, targets: np.ndarray, confidence: np.ndarray, previous: FitResult | None = None,
            iterations: int | None = None, scale: float | None = None) -> FitResult:
        """Fit the points to targets.

        targets: (P, 3) metres in any frame (the MediaPipe world frame); confidence: (P,) in [0, 1].
        previous: warm start (fewer iterations, pulled towards it); None for a full fit.
        iterations: overrides the config's count. scale: multiplies the targets (default:
        target_scale() for MediaPipe landmarks, 1 for other attachments).
        """
        targets = np.asarray(targets, np.float64)
        confidence = np.asarray(confidence, np.float64)
        count_points = len(self.point_joint)
        if targets.shape != (count_points, 3) or confidence.shape != (count_points,):
            raise ValueError(f"targets must be ({count_points}, 3) and confidence ({count_points},), "
                             f"got {targets.shape} and {confidence.shape}")
        if not (np.all(np.isfinite(targets)) and np.all(np.isfinite(confidence))):
            raise ValueError("targets or confidence contain NaN or inf")
        used = np.where(confidence >= self.config.min_confidence, np.clip(confidence, 0.0, 1.0), 0.0)
        landmark_mode = np.array_equal(self.point_joint, self.model.landmark_joint)
        if scale is None:
            scale = target_scale(self.model, targets, used) if landmark_mode else 1.0
        scaled = targets * scale
        if previous is None:
            rotations, transl = self.initial_params(scaled, used)
            if np.count_nonzero(used[self._torso_points()]) < 3:
                raise ValueError("fewer than 3 of the hips and shoulders are visible: the torso cannot be placed")
            count = self.config.full_iterations if iterations is None else iterations
            temporal, previous_pose = 0.0, np.zeros((22, 3))
        else:
            previous_pose = np.concatenate([previous.global_orient[None], previous.body_pose])
            rotations, transl = _exp(previous_pose), previous.transl.astype(np.float64)
            count = self.config.warm_iterations if iterations is None else iterations
            temporal = np.sqrt(self.config.temporal_weight)
        sqrt_weights = np.sqrt(self.config.landmark_weight * used)
        arguments = (scaled, sqrt_weights, previous_pose, temporal)
        damping = self.config.damping
        normal, gradient, cost = self._linearise(rotations, transl, *arguments)
        identity = np.eye(self.PARAMETERS)
        for _ in range(count):
            diagonal = np.diag(np.diagonal(normal)) + 1e-9 * identity
            while True:
                step = np.linalg.solve(normal + damping * diagonal, -gradient)
                candidate = (rotations @ _exp(step[:66].reshape(22, 3)), transl + step[66:])
                candidate_cost = self._cost(*candidate, *arguments)
                if candidate_cost <= cost or damping > 1e8:
                    break
                damping *= 10.0
            if candidate_cost > cost:
                break
            rotations, transl = candidate
            normal, gradient, cost = self._linearise(rotations, transl, *arguments)
            damping = max(damping / 3.0, 1e-9)
        joints, _, points = self.forward(rotations, transl)
        error = (points - scaled) * np.sqrt(used)[:, None]
        rms = 1000.0 * float(np.sqrt((error ** 2).sum() / max(used.sum(), 1e-9)))
        pose = _log(rotations)
        return FitResult(global_orient=pose[0].copy(), body_pose=pose[1:].copy(), transl=transl.copy(),
                         joints=joints, scale=float(scale), rms_mm=rms, iterations=count, landmarks=points)

    def _torso_points(self) -> list[int]:
        """Rows of the hip and shoulder points (every attachment set has the four joints)."""
        if np.array_equal(self.point_joint, self.model.landmark_joint):
            return [FIT_LANDMARKS.index(name) for name in _TORSO_LANDMARKS]
        rows = []
        for name in _TORSO_LANDMARKS:
            matches = np.flatnonzero((self.point_joint == JOINT_INDEX[name]) & (np.abs(self.point_offset).sum(1) == 0))
            if len(matches) == 0:
                raise ValueError(f"the fitted points do not include the {name} joint")
            rows.append(int(matches[0]))
        return rows


def mpjpe_mm(points: np.ndarray, reference: np.ndarray, procrustes: bool = False) -> float:
    """Mean per-joint position error in mm, pelvis-aligned (row 0) or after Procrustes."""
    points = np.asarray(points, np.float64)
    reference = np.asarray(reference, np.float64)
    if points.shape != reference.shape or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points {points.shape} and reference {reference.shape} must both be (N, 3)")
    if procrustes:
        points = similarity_align(points, reference)
    else:
        points = points - points[0] + reference[0]
    return 1000.0 * float(np.linalg.norm(points - reference, axis=1).mean())


def keypoint_model_from_avatar(avatar) -> tuple[BodyKeypointModel, np.ndarray]:
    """(BodyKeypointModel, (V, 3) body vertices at the zero SMPL-X pose) of an Avatar with an anny skeleton."""
    from cha_core.body.smplx_adapter import SmplxPoseBatch
    from cha_core.body.smplx_layout import SmplxParams
    from cha_core.drive.poser import AvatarPoser

    poser = AvatarPoser(avatar)
    vertices, _ = poser.pose(SmplxParams())
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    with torch.no_grad():
        rotations, translation = poser.adapter.bone_rotations(
            SmplxPoseBatch(zeros, torch.zeros(1, NUM_BODY_JOINTS, 3, dtype=torch.float64)))
        posed = avatar.skeleton.forward(rotations, translation)[0].numpy()
    joints = posed[poser.adapter.position_bones, :3, 3]
    eyes = np.stack([posed[avatar.skeleton.index(f"eye.{side}"), :3, 3] for side in ("L", "R")])
    return BodyKeypointModel.from_tpose(joints, vertices, eyes), np.asarray(vertices, np.float64)
