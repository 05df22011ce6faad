"""Retarget a source skeleton's motion to SMPL-X body parameters.

Pipeline (all rotations float64):

1. Resample the source's local joint rotations to the output rate with quaternion
   slerp (root position: linear interpolation).
2. Forward kinematics of the source: world orientation W_j(t) and position of every
   source joint, in the SMPL-X world axes (x = left, y = up, z = forward; metres).
3. Anchor each of the 22 SMPL-X joints on the source (a JointMap: a source joint, or a
   point rigidly fixed in a source joint's frame for joints the source lacks).
4. World orientation G_k of each SMPL-X joint:
   - chain joint (one child c): G_k = W_s(t) · A_k, where s is the source frame that
     carries the bone k→c and A_k the rest alignment, the smallest rotation taking
     the SMPL-X T-pose bone direction to the source's rest bone direction (this
     absorbs A-pose / I-pose / splayed-leg rests); for the upper arm and forearm A_k also
     turns about the bone so that the target's elbow flexion axis lands on the source
     elbow's (ELBOW_HINGE_OF). A final swing makes G_k point the bone exactly along the
     source bone of this frame, keeping the source's twist.
   - collar (RIGID_REST_JOINTS): G_k = W_s(t) · A_parent; the source's clavicle rotation
     carries over and the bone keeps the target's own rest direction relative to spine3.
   - branch joint (several children: pelvis, spine3): K(t) · A_k, K(t) the least-squares
     rotation (Kabsch) taking the source's rest child offsets to this frame's and A_k the
     Kabsch fit of the target's rest child directions to the source's, exact on the bone to
     the next spine joint (BRANCH_PRIMARY_CHILD); at spine3 a final swing points that bone
     exactly along the source's (SWUNG_BRANCH_JOINTS).
   - leaf joint (head, feet, wrists): W_s(t) · A_parent, the frame of a named source
     joint with its parent bone's rest alignment.
5. Parent-relative SMPL-X rotations R_k = G_parent(k)ᵀ G_k as axis-angle;
   global_orient = G_pelvis; transl = the source pelvis anchor position.

The source rest pose must have every joint frame aligned with the world axes (true for
BVH and for the DeepMimic humanoid URDF), so a source joint's rest world orientation is
the identity.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix, matrix_to_axis_angle
from cha_core.body.smplx_layout import NUM_BODY_JOINTS, SMPLX_BODY_JOINTS, SMPLX_BODY_PARENTS, SmplxParams
from cha_core.metrics.alignment import similarity_align

OUTPUT_FPS = 30.0

_CHILDREN: list[list[int]] = [[c for c, p in enumerate(SMPLX_BODY_PARENTS) if p == k]
                              for k in range(len(SMPLX_BODY_JOINTS))]

CANONICAL_TPOSE_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "left_hip": (0.0, -1.0, 0.0), "right_hip": (0.0, -1.0, 0.0),
    "left_knee": (0.0, -1.0, 0.0), "right_knee": (0.0, -1.0, 0.0),
    "left_ankle": (0.0, -0.45, 1.0), "right_ankle": (0.0, -0.45, 1.0),
    "spine1": (0.0, 1.0, 0.0), "spine2": (0.0, 1.0, 0.0), "neck": (0.0, 1.0, 0.0),
    "left_collar": (1.0, 0.0, 0.0), "right_collar": (-1.0, 0.0, 0.0),
    "left_shoulder": (1.0, 0.0, 0.0), "right_shoulder": (-1.0, 0.0, 0.0),
    "left_elbow": (1.0, 0.0, 0.0), "right_elbow": (-1.0, 0.0, 0.0),
}
"""SMPL-X T-pose bone directions (joint -> its only child) used when no target body's
rest joints are given: legs straight down, feet forward and 24 deg down, spine and neck
up, collars and arms horizontal along ±x."""

RIGID_REST_JOINTS: tuple[str, ...] = ("left_collar", "right_collar")
"""Chain joints whose rotation is carried over from the source frame instead of pointing their bone
along the source's: where a rig puts its clavicle joint is a matter of definition (anny's
collar->shoulder bone points 35 deg down, CMU's 26 deg up, DeepMimic has none), so matching that
bone would turn the collar by ~60 deg and make the shoulder undo it."""

ELBOW_HINGE_OF: dict[str, str] = {"left_shoulder": "left_elbow", "left_elbow": "left_elbow",
                                  "right_shoulder": "right_elbow", "right_elbow": "right_elbow"}
"""Arm bones whose rest alignment also fixes the twist about the bone: the target's elbow flexion
axis goes onto the source elbow's (read from its motion). A rig whose rest elbow frame is turned
about the arm (CMU's by 30 deg) otherwise leaves that turn as upper-arm twist."""

BRANCH_PRIMARY_CHILD: dict[str, str] = {"pelvis": "spine1", "spine3": "neck"}
"""The child of each branch joint (the spine's next joint) whose rest bone the alignment matches exactly."""

SWUNG_BRANCH_JOINTS: tuple[str, ...] = ("spine3",)
"""Branch joints turned in every frame so that the primary bone points exactly along the source's.
Not the pelvis: a source whose lower back bends at the hip joint centre (CMU's lowerback) would then
tilt the hip line and shift the legs (by up to 6 cm on cmu_131_01)."""


@dataclass
class SourceMotion:
    """A source skeleton and its motion, already in the SMPL-X world axes and metres.

    Shapes: parents (J,), offsets (J, 3) rest offset of each joint in its parent's frame,
    rotations (F, J, 4) parent-relative quaternions (x, y, z, w), root_positions (F, 3)
    world position of joint 0, times (F,) seconds, increasing.
    """

    name: str
    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray
    root_positions: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        count, frames = len(self.joint_names), len(self.times)
        self.parents = np.asarray(self.parents, np.int64)
        self.offsets = np.asarray(self.offsets, np.float64)
        self.rotations = np.asarray(self.rotations, np.float64)
        self.root_positions = np.asarray(self.root_positions, np.float64)
        self.times = np.asarray(self.times, np.float64)
        if self.parents.shape != (count,) or self.offsets.shape != (count, 3):
            raise ValueError(f"{self.name}: parents {self.parents.shape} / offsets {self.offsets.shape} "
                             f"do not match {count} joints")
        if self.rotations.shape != (frames, count, 4) or self.root_positions.shape != (frames, 3):
            raise ValueError(f"{self.name}: rotations {self.rotations.shape} / root_positions "
                             f"{self.root_positions.shape} do not match {frames} frames of {count} joints")
        if frames < 2 or np.any(np.diff(self.times) <= 0):
            raise ValueError(f"{self.name}: needs >= 2 frames with increasing times")
        if np.any(self.parents >= np.arange(count)) or self.parents[0] != -1:
            raise ValueError(f"{self.name}: joint 0 must be the root and parents must precede children")
        for name in ("offsets", "rotations", "root_positions"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{self.name}: {name} contains NaN or inf")
        norms = np.linalg.norm(self.rotations, axis=-1, keepdims=True)
        if np.any(norms < 1e-6):
            raise ValueError(f"{self.name}: rotations contain a zero quaternion")
        self.rotations = self.rotations / norms

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def index(self, joint: str) -> int:
        return self.joint_names.index(joint)

    def resample(self, fps: float) -> "SourceMotion":
        """The motion at a fixed rate: slerp of each joint's quaternion, lerp of the root.

        Frames at times t0 + i/fps for every i with t0 + i/fps <= t_end + 0.01/fps (the
        tolerance keeps the last frame of clips whose frame times are rounded, e.g. 0.033332 s);
        times past t_end take the last source frame.
        """
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        count = int(np.floor(self.duration * fps + 0.01)) + 1
        times = self.times[0] + np.arange(count) / fps
        upper = np.clip(np.searchsorted(self.times, times, side="right"), 1, len(self.times) - 1)
        lower = upper - 1
        fraction = np.clip((times - self.times[lower]) / (self.times[upper] - self.times[lower]), 0.0, 1.0)
        rotations = quaternion_slerp(self.rotations[lower], self.rotations[upper], fraction[:, None])
        start, end = self.root_positions[lower], self.root_positions[upper]
        root = start + fraction[:, None] * (end - start)
        return SourceMotion(self.name, list(self.joint_names), self.parents.copy(), self.offsets.copy(),
                            rotations, root, times)

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint orientations (F, J, 3, 3) and positions (F, J, 3)."""
        local = Rotation.from_quat(self.rotations.reshape(-1, 4)).as_matrix().reshape(*self.rotations.shape[:2], 3, 3)
        world_rot = np.empty_like(local)
        world_pos = np.empty((len(self.times), len(self.joint_names), 3))
        world_rot[:, 0] = local[:, 0]
        world_pos[:, 0] = self.root_positions
        for joint in range(1, len(self.joint_names)):
            parent = self.parents[joint]
            world_rot[:, joint] = world_rot[:, parent] @ local[:, joint]
            world_pos[:, joint] = world_pos[:, parent] + world_rot[:, parent] @ self.offsets[joint]
        return world_rot, world_pos

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose with the root at the origin."""
        positions = np.zeros((len(self.joint_names), 3))
        for joint in range(1, len(self.joint_names)):
            positions[joint] = positions[self.parents[joint]] + self.offsets[joint]
        return positions


@dataclass(frozen=True)
class Anchor:
    """Where an SMPL-X joint sits on the source skeleton.

    The point is fixed in source joint `frame`: its rest offset from that joint is
    `toward_fraction` of the rest vector to joint `toward` plus `extra` (metres,
    SMPL-X axes). `orientation` names the source frame giving a leaf joint's rotation.
    """

    frame: str
    toward: str | None = None
    toward_fraction: float = 0.0
    extra: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: str | None = None


@dataclass(frozen=True)
class JointMap:
    """Anchors of the 22 SMPL-X body joints (keys: SMPLX_BODY_JOINTS) on one source skeleton."""

    anchors: dict[str, Anchor]

    def __post_init__(self) -> None:
        missing = set(SMPLX_BODY_JOINTS) - set(self.anchors)
        if missing:
            raise ValueError(f"joint map lacks SMPL-X joints {sorted(missing)}")
        for k, joint in enumerate(SMPLX_BODY_JOINTS):
            if not _CHILDREN[k] and self.anchors[joint].orientation is None:
                raise ValueError(f"leaf joint {joint} needs an orientation frame")


@dataclass
class MotionClip:
    """A motion as SMPL-X body parameters at a fixed rate, y-up world, metres.

    Shapes: global_orient (T, 3), body_pose (T, 21, 3) parent-relative axis-angle (rad),
    transl (T, 3) world position of the pelvis joint. source_joints (T, 22, 3) are the
    SMPL-X joint anchors on the source skeleton and rest_joints (22, 3) a T-pose with the
    source's bone lengths (pelvis at the origin) that reproduces them under this pose.
    """

    name: str
    fps: float
    global_orient: np.ndarray
    body_pose: np.ndarray
    transl: np.ndarray
    source_joints: np.ndarray = field(repr=False)
    rest_joints: np.ndarray = field(repr=False)

    @property
    def frame_count(self) -> int:
        return len(self.transl)

    @property
    def duration(self) -> float:
        return (self.frame_count - 1) / self.fps

    def params(self, frame: int) -> SmplxParams:
        """SmplxParams (float32) of one frame; other fields keep their defaults."""
        if not -self.frame_count <= frame < self.frame_count:
            raise IndexError(f"frame {frame} outside a clip of {self.frame_count} frames")
        params = SmplxParams(global_orient=self.global_orient[frame].astype(np.float32),
                             body_pose=self.body_pose[frame].astype(np.float32),
                             transl=self.transl[frame].astype(np.float32))
        params.validate()
        return params

    def full_pose(self) -> np.ndarray:
        """(T, 22, 3) axis-angle: global_orient then the 21 body joints."""
        return np.concatenate([self.global_orient[:, None], self.body_pose], axis=1)

    def peak_joint_speed(self) -> float:
        """Highest speed (m/s) of any source joint anchor between consecutive frames."""
        steps = np.linalg.norm(np.diff(self.source_joints, axis=0), axis=-1)
        return float(steps.max() * self.fps) if steps.size else 0.0


def quaternion_slerp(start: np.ndarray, end: np.ndarray, fraction: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4), shortest arc.

    fraction broadcasts against the leading dimensions (...); near-identical quaternions fall back to a
    normalised lerp (the slerp weights' sin(angle) denominator vanishes there).
    """
    end = np.where(np.sum(start * end, axis=-1, keepdims=True) < 0, -end, end)
    cosine = np.clip(np.sum(start * end, axis=-1, keepdims=True), -1.0, 1.0)
    sine = np.sqrt(np.maximum(1.0 - cosine * cosine, 0.0))
    angle = np.arctan2(sine, cosine)
    fraction = np.asarray(fraction, np.float64)[..., None]
    near = sine < 1e-6
    safe_sine = np.where(near, 1.0, sine)
    weight_start = np.where(near, 1.0 - fraction, np.sin((1.0 - fraction) * angle) / safe_sine)
    weight_end = np.where(near, fraction, np.sin(fraction * angle) / safe_sine)
    result = weight_start * start + weight_end * end
    return result / np.linalg.norm(result, axis=-1, keepdims=True)


def minimal_rotation(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(..., 3, 3) smallest rotations taking directions source (..., 3) onto target (..., 3).

    Zero-length inputs give the identity; opposite directions turn by pi about an axis
    perpendicular to source.
    """
    source_length = np.linalg.norm(source, axis=-1, keepdims=True)
    target_length = np.linalg.norm(target, axis=-1, keepdims=True)
    degenerate = (source_length < 1e-12) | (target_length < 1e-12)
    a = source / np.where(degenerate, 1.0, source_length)
    b = target / np.where(degenerate, 1.0, target_length)
    cross = np.cross(a, b)
    sine = np.linalg.norm(cross, axis=-1, keepdims=True)
    cosine = np.sum(a * b, axis=-1, keepdims=True)
    fallback = np.cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    fallback /= np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-12)
    axis = np.where(sine > 1e-12, cross / np.maximum(sine, 1e-12), fallback)
    angle = np.where(degenerate | ((sine <= 1e-12) & (cosine > 0)), 0.0, np.arctan2(sine, cosine))
    rotvec = axis * angle
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(*rotvec.shape[:-1], 3, 3)


def kabsch_rotation(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations R minimising sum_i |R source_i - target_i|^2.

    Args:
        source: (C, 3) vectors (fixed).
        target: (F, C, 3) vectors per frame.
    """
    covariance = np.einsum("fci,cj->fij", target, source)
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(u @ vt))
    sign = np.where(sign == 0, 1.0, sign)
    correction = np.broadcast_to(np.eye(3), covariance.shape).copy()
    correction[:, 2, 2] = sign
    return u @ correction @ vt


def hinge_axis(rotations: np.ndarray) -> np.ndarray | None:
    """Flexion axis (3,) of a hinge-like joint from its local quaternions (F, 4) (x, y, z, w).

    The dominant direction of the rotation vectors, signed so that the mean flexion is positive;
    None when the joint hardly bends (below 10 deg in every frame) and so shows no axis.
    """
    rotvecs = Rotation.from_quat(rotations).as_rotvec()
    if np.linalg.norm(rotvecs, axis=1).max() < np.radians(10.0):
        return None
    _, vectors = np.linalg.eigh(rotvecs.T @ rotvecs)
    axis = vectors[:, -1]
    return axis if np.mean(rotvecs @ axis) >= 0 else -axis


def twist_to_hinge(alignment: np.ndarray, target_direction: np.ndarray, source_bone: np.ndarray,
                   source_hinge: np.ndarray | None) -> np.ndarray:
    """A bone's rest alignment (3, 3) turned about the source bone so that the target's elbow
    flexion axis (target_direction x forward: the forearm bends forward) lands on source_hinge.

    Returns alignment unchanged where either axis is undefined (no hinge, bone along forward, or a
    hinge parallel to the bone).
    """
    bone = _unit_rows(source_bone)
    target_hinge = np.cross(target_direction, [0.0, 0.0, 1.0])
    if source_hinge is None or np.linalg.norm(target_hinge) < 1e-6:
        return alignment
    current = alignment @ target_hinge
    current = current - np.dot(current, bone) * bone
    wanted = source_hinge - np.dot(source_hinge, bone) * bone
    if np.linalg.norm(current) < 1e-6 or np.linalg.norm(wanted) < 1e-6:
        return alignment
    angle = np.arctan2(np.dot(bone, np.cross(current, wanted)), np.dot(current, wanted))
    return Rotation.from_rotvec(angle * bone).as_matrix() @ alignment


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    """vectors (..., 3) scaled to unit length (zero rows stay zero)."""
    lengths = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.maximum(lengths, 1e-12)


def anchor_offsets(source: SourceMotion, joint_map: JointMap) -> tuple[np.ndarray, np.ndarray]:
    """Frame index (22,) and offset in that frame (22, 3) of every SMPL-X joint anchor."""
    rest = source.rest_positions()
    frames = np.empty(len(SMPLX_BODY_JOINTS), np.int64)
    offsets = np.zeros((len(SMPLX_BODY_JOINTS), 3))
    for k, joint in enumerate(SMPLX_BODY_JOINTS):
        anchor = joint_map.anchors[joint]
        frames[k] = source.index(anchor.frame)
        offsets[k] = np.asarray(anchor.extra, np.float64)
        if anchor.toward is not None:
            offsets[k] += anchor.toward_fraction * (rest[source.index(anchor.toward)] - rest[frames[k]])
    return frames, offsets


def _carrying_frame(source: SourceMotion, anchor_frame: int, anchor_offset: np.ndarray) -> int:
    """Source frame in which an anchor point is rigid: its own joint if it has an offset,
    else the joint's parent (a joint origin moves rigidly with its parent's frame)."""
    if np.linalg.norm(anchor_offset) > 1e-9 or source.parents[anchor_frame] < 0:
        return int(anchor_frame)
    return int(source.parents[anchor_frame])


def retarget(source: SourceMotion, joint_map: JointMap, fps: float = OUTPUT_FPS,
             target_rest_joints: np.ndarray | None = None) -> MotionClip:
    """Retarget a source motion to SMPL-X parameters at `fps`.

    Args:
        source: the source skeleton and motion.
        joint_map: anchors of the 22 SMPL-X joints on the source.
        fps: output frame rate.
        target_rest_joints: (22, 3) T-pose joint positions of the body that will play the
            parameters; its chain bone directions define the rest alignment. None uses
            CANONICAL_TPOSE_DIRECTIONS.
    Returns:
        The MotionClip; rest_joints has the target's chain directions with the source's lengths.
    """
    joint_count = len(SMPLX_BODY_JOINTS)
    if target_rest_joints is not None:
        target_rest_joints = np.asarray(target_rest_joints, np.float64)
        if target_rest_joints.shape != (joint_count, 3) or not np.all(np.isfinite(target_rest_joints)):
            raise ValueError(f"target_rest_joints must be finite ({joint_count}, 3), got {target_rest_joints.shape}")
    motion = source.resample(fps)
    world_rot, world_pos = motion.forward_kinematics()
    anchor_frame, anchor_offset = anchor_offsets(motion, joint_map)
    joints = world_pos[:, anchor_frame] + np.einsum("fkij,kj->fki", world_rot[:, anchor_frame], anchor_offset)
    rest_anchor = motion.rest_positions()[anchor_frame] + anchor_offset

    global_rot = np.empty((len(motion.times), joint_count, 3, 3))
    rest_joints = np.zeros((joint_count, 3))
    alignment = np.tile(np.eye(3), (joint_count, 1, 1))
    for k, joint in enumerate(SMPLX_BODY_JOINTS):
        children = _CHILDREN[k]
        if joint in RIGID_REST_JOINTS:
            child = children[0]
            alignment[k] = alignment[SMPLX_BODY_PARENTS[k]]
            rest_joints[child] = rest_joints[k] + alignment[k].T @ (rest_anchor[child] - rest_anchor[k])
            carrier = _carrying_frame(motion, anchor_frame[child], anchor_offset[child])
            global_rot[:, k] = world_rot[:, carrier] @ alignment[k]
        elif len(children) == 1:
            child = children[0]
            source_bone = rest_anchor[child] - rest_anchor[k]
            if target_rest_joints is not None:
                target_direction = target_rest_joints[child] - target_rest_joints[k]
            else:
                target_direction = np.asarray(CANONICAL_TPOSE_DIRECTIONS[joint], np.float64)
            target_direction = target_direction / max(np.linalg.norm(target_direction), 1e-12)
            alignment[k] = minimal_rotation(target_direction, source_bone)
            if joint in ELBOW_HINGE_OF:
                hinge_source = anchor_frame[SMPLX_BODY_JOINTS.index(ELBOW_HINGE_OF[joint])]
                alignment[k] = twist_to_hinge(alignment[k], target_direction, source_bone,
                                              hinge_axis(motion.rotations[:, hinge_source]))
            rest_joints[child] = rest_joints[k] + np.linalg.norm(source_bone) * target_direction
            carrier = _carrying_frame(motion, anchor_frame[child], anchor_offset[child])
            first_guess = world_rot[:, carrier] @ alignment[k]
            swing = minimal_rotation(first_guess @ target_direction, joints[:, child] - joints[:, k])
            global_rot[:, k] = swing @ first_guess
        elif children:
            rest_vectors = rest_anchor[children] - rest_anchor[k]
            primary = children.index(SMPLX_BODY_JOINTS.index(BRANCH_PRIMARY_CHILD[joint]))
            if target_rest_joints is not None:
                target_vectors = target_rest_joints[children] - target_rest_joints[k]
                fit = kabsch_rotation(_unit_rows(target_vectors), _unit_rows(rest_vectors)[None])[0]
                alignment[k] = minimal_rotation(fit @ target_vectors[primary], rest_vectors[primary]) @ fit
            # A_k takes the target's primary bone exactly onto the source's, so the primary child's
            # rest offset is the target's direction with the source's length, as for chain joints.
            rest_joints[children] = rest_joints[k] + rest_vectors @ alignment[k]
            global_rot[:, k] = kabsch_rotation(rest_vectors, joints[:, children] - joints[:, k:k + 1]) @ alignment[k]
            if joint in SWUNG_BRANCH_JOINTS:
                # Point the primary bone exactly along this frame's source bone.
                primary_rest = rest_vectors[primary] @ alignment[k]
                global_rot[:, k] = minimal_rotation(global_rot[:, k] @ primary_rest,
                                                    joints[:, children[primary]] - joints[:, k]) @ global_rot[:, k]
        else:
            alignment[k] = alignment[SMPLX_BODY_PARENTS[k]]
            orientation = motion.index(joint_map.anchors[joint].orientation)
            global_rot[:, k] = world_rot[:, orientation] @ alignment[k]

    parents = np.asarray(SMPLX_BODY_PARENTS[1:])
    local = np.swapaxes(global_rot[:, parents], -1, -2) @ global_rot[:, 1:]
    return MotionClip(name=source.name, fps=float(fps),
                      global_orient=matrix_to_axis_angle(global_rot[:, 0]),
                      body_pose=matrix_to_axis_angle(local).reshape(-1, NUM_BODY_JOINTS, 3),
                      transl=joints[:, 0].copy(), source_joints=joints, rest_joints=rest_joints)


def rest_skeleton(rest_joints: np.ndarray) -> Skeleton:
    """SMPL-X-topology Skeleton with frames aligned to the model axes at rest_joints (22, 3)."""
    rest = np.tile(np.eye(4), (len(SMPLX_BODY_JOINTS), 1, 1))
    rest[:, :3, 3] = rest_joints
    return Skeleton(list(SMPLX_BODY_JOINTS), np.asarray(SMPLX_BODY_PARENTS), rest)


def clip_joint_positions(clip: MotionClip, rest_joints: np.ndarray | None = None) -> np.ndarray:
    """(T, 22, 3) joint positions of the clip's pose on an SMPL-X-topology skeleton.

    rest_joints (22, 3) default to clip.rest_joints; the pelvis lands at clip.transl.
    """
    rest_joints = clip.rest_joints if rest_joints is None else np.asarray(rest_joints, np.float64)
    skeleton = rest_skeleton(rest_joints)
    rotations = axis_angle_to_matrix(torch.as_tensor(clip.full_pose(), dtype=torch.float64))
    translation = torch.as_tensor(clip.transl - rest_joints[0], dtype=torch.float64)
    posed = skeleton.forward(rotations, translation)
    return posed[..., :3, 3].numpy()


def joint_errors_mm(points: np.ndarray, reference: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Joint position error of points (T, J, 3) against reference (T, J, 3), joint 0 the root.

    Both are taken relative to their root in every frame, then one similarity (scale,
    rotation, shift) for the whole clip maps points onto reference, so differing body
    sizes do not count but every per-frame difference in pose does.
    Returns mean and max over all joints and frames (mm) and the per-joint mean (J,) in mm.
    """
    if points.shape != reference.shape or points.ndim != 3:
        raise ValueError(f"points {points.shape} and reference {reference.shape} must both be (T, J, 3)")
    points = points - points[:, :1]
    reference = reference - reference[:, :1]
    distances = np.linalg.norm(similarity_align(points, reference) - reference, axis=-1) * 1000.0
    return float(distances.mean()), float(distances.max()), distances.mean(axis=0)


CHAIN_BONES: tuple[int, ...] = tuple(child for parent, children in enumerate(_CHILDREN) if len(children) == 1
                                     for child in children)
"""Child joint index of every bone whose parent joint has one child (its direction is retargeted exactly)."""


def bone_angle_errors_deg(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(21,) mean angle (deg) between bone parent->child of points (T, 22, 3) and of reference.

    Entry b - 1 belongs to the bone ending at joint b; size-independent, unlike position errors.
    """
    parents = np.asarray(SMPLX_BODY_PARENTS[1:])
    bones = points[:, 1:] - points[:, parents]
    reference_bones = reference[:, 1:] - reference[:, parents]
    cross = np.linalg.norm(np.cross(bones, reference_bones), axis=-1)
    dot = np.sum(bones * reference_bones, axis=-1)
    return np.degrees(np.arctan2(cross, dot)).mean(axis=0)
