"""Drive an anny skeleton with SMPL-X parameters.

Works for any cha_core.body.kinematics.Skeleton whose bone names are anny's (rig "anny"),
e.g. the one stored in an AvatarModel, without loading anny.

Joint correspondence (SMPL-X joint -> the anny bone(s) it rotates, pivoting at the bone
head). Bones not listed follow their parent rigidly (identity in the parent's frame):
pelvis.L/R, spine05, spine04, neck02, neck03, clavicles, upperleg02, lowerleg02,
upperarm02, the metacarpals. The position column is the anny bone head reported for the
joint by smplx_joint_positions. Each joint drives one bone, the one whose head is nearest
the SMPL-X joint, so that the posed positions follow SMPL-X's kinematics exactly (spreading
a spine joint over several anny bones bends more smoothly but moved the wrists by up to
5 cm from SMPL-X's kinematics at 0.3 rad per joint).

    SMPL-X joint    anny bones                          position bone   height above pelvis (mean anny)
    pelvis          root                                root            0
    left_hip        upperleg01.L                        upperleg01.L
    spine1          spine03                             spine03         0.14 m
    left_knee       lowerleg01.L                        lowerleg01.L
    spine2          spine02                             spine02         0.21 m
    left_ankle      foot.L                              foot.L
    spine3          spine01                             spine01         0.34 m
    left_foot       toe1-1.L .. toe5-1.L                toe3-1.L
    neck            neck01                              neck01          0.51 m
    left_collar     shoulder01.L                        shoulder01.L
    head            head                                head            0.61 m
    left_shoulder   upperarm01.L                        upperarm01.L
    left_elbow      lowerarm01.L                        lowerarm01.L
    left_wrist      wrist.L                             wrist.L
    (right side the same with .R)
    hands: index -> finger2-*, middle -> finger3-*, ring -> finger4-*, pinky -> finger5-*,
           thumb -> finger1-* (joints 1, 2, 3 -> bones -1, -2, -3)
    eyes:  leye -> eye.L, reye -> eye.R.  The jaw is not carried: anny's rig has no jaw bone.

Rest alignment. SMPL-X rotations act on a T-pose whose joint frames are world-aligned;
anny rests in an A-pose with bent elbows. Each anny bone b gets a fixed world rotation
C_b taking it from its rest to its T-pose attitude, and its posed world rotation delta is

    A_b = Rw[j] · C_b

with j the SMPL-X joint driving b (that of its nearest listed ancestor for an unlisted
bone) and Rw the SMPL-X world rotations (Rw[j] = Rw[parent(j)] · exp(ω_j), ω_j the joint's
axis-angle). The bone's rotation in its rest
frame is then R_b = O_bᵀ A_pᵀ A_b O_b (O_b its rest orientation, p its parent bone).
C_b is the identity except on the arms: the upper arm and forearm are turned so that they
point along ±x with the elbow hinge (upper × fore arm) vertical, the hand so that it points
along ±x with the palm facing down, and the forearm twist bone (lowerarm02) takes half of
the forearm-to-hand twist. Legs, spine, neck and head keep anny's rest attitude (close to
SMPL-X's T-pose); fingers keep anny's relaxed rest curl at a zero hand pose.

Translation. The canonical pelvis (root bone head) is the origin of an anny avatar, so
SMPL-X ``transl`` is the pelvis position: the root bone head goes to
``transl + smplx_rest_pelvis`` (pass the rest pelvis joint of the producer's SMPL-X body
for its exact convention; zero by default).

Shape. SMPL-X betas are not mapped onto anny's phenotype: without SMPL-X model data
(license-gated, not shipped) no map betas -> phenotype can be fitted, and a guessed
per-coefficient map would distort the body. The avatar keeps its own phenotype; poses
transfer through this adapter.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cha_core.body.kinematics import Skeleton, axis_angle_to_matrix
from cha_core.body.smplx_layout import NUM_BODY_JOINTS, NUM_HAND_JOINTS, SMPLX_BODY_JOINTS, SMPLX_BODY_PARENTS

SMPLX_FINGERS: tuple[str, ...] = ("index", "middle", "pinky", "ring", "thumb")
"""Finger order of SMPL-X hand poses (15 joints = 5 fingers x 3)."""

_ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}


def _side(name: str, side: str) -> str:
    return name.replace("{s}", side)


def _body_table() -> dict[str, tuple[list[str], str]]:
    table: dict[str, tuple[list[str], str]] = {
        "pelvis": (["root"], "root"),
        "spine1": (["spine03"], "spine03"),
        "spine2": (["spine02"], "spine02"),
        "spine3": (["spine01"], "spine01"),
        "neck": (["neck01"], "neck01"),
        "head": (["head"], "head"),
    }
    sided = {
        "hip": (["upperleg01.{s}"], "upperleg01.{s}"),
        "knee": (["lowerleg01.{s}"], "lowerleg01.{s}"),
        "ankle": (["foot.{s}"], "foot.{s}"),
        "foot": ([f"toe{toe}-1.{{s}}" for toe in range(1, 6)], "toe3-1.{s}"),
        "collar": (["shoulder01.{s}"], "shoulder01.{s}"),
        "shoulder": (["upperarm01.{s}"], "upperarm01.{s}"),
        "elbow": (["lowerarm01.{s}"], "lowerarm01.{s}"),
        "wrist": (["wrist.{s}"], "wrist.{s}"),
    }
    for prefix, side in (("left", "L"), ("right", "R")):
        for joint, (bones, position) in sided.items():
            table[f"{prefix}_{joint}"] = ([_side(bone, side) for bone in bones], _side(position, side))
    return table


SMPLX_TO_ANNY: dict[str, tuple[list[str], str]] = _body_table()
"""SMPL-X body joint -> (anny bones it rotates, anny bone whose head is the joint position)."""


def _driven_joints() -> tuple[list[str], list[int], dict[str, list[str]]]:
    """All SMPL-X joints the adapter reads (body, hands, eyes), their parents, and the bones they drive."""
    names = list(SMPLX_BODY_JOINTS)
    parents = list(SMPLX_BODY_PARENTS)
    drives = {joint: bones for joint, (bones, _) in SMPLX_TO_ANNY.items()}
    for prefix, side in (("left", "L"), ("right", "R")):
        wrist = names.index(f"{prefix}_wrist")
        for finger in SMPLX_FINGERS:
            parent = wrist
            for segment in (1, 2, 3):
                joint = f"{prefix}_{finger}{segment}"
                names.append(joint)
                parents.append(parent)
                drives[joint] = [f"finger{_ANNY_FINGER[finger]}-{segment}.{side}"]
                parent = len(names) - 1
    head = names.index("head")
    for eye, side in (("leye", "L"), ("reye", "R")):
        names.append(eye)
        parents.append(head)
        drives[eye] = [f"eye.{side}"]
    return names, parents, drives


SMPLX_DRIVEN_JOINTS, SMPLX_DRIVEN_PARENTS, _DRIVES = _driven_joints()
_LEFT_HAND_START = len(SMPLX_BODY_JOINTS)
_RIGHT_HAND_START = _LEFT_HAND_START + NUM_HAND_JOINTS
_EYES_START = _RIGHT_HAND_START + NUM_HAND_JOINTS


def _unit(vector: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vector)
    if length < 1e-9:
        raise ValueError("degenerate skeleton: two bone heads coincide where a direction is needed")
    return vector / length


def _frame_rotation(source_primary, source_secondary, target_primary, target_secondary) -> np.ndarray:
    """Rotation taking source_primary to target_primary and source_secondary's perpendicular part
    to target_secondary's (both pairs non-parallel)."""
    def frame(primary, secondary):
        x = _unit(primary)
        y = _unit(secondary - np.dot(secondary, x) * x)
        return np.stack([x, y, np.cross(x, y)], axis=1)

    return frame(target_primary, target_secondary) @ frame(source_primary, source_secondary).T


def rest_alignment(skeleton: Skeleton) -> np.ndarray:
    """(B, 3, 3) world rotations C_b taking each bone from the skeleton's rest to the SMPL-X T-pose."""
    heads = skeleton.rest_transforms[:, :3, 3]

    def head(name: str) -> np.ndarray:
        return heads[skeleton.index(name)]

    alignment = np.repeat(np.eye(3)[None], skeleton.bone_count, axis=0)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        lateral = np.array([sign, 0.0, 0.0])
        hinge_target = np.array([0.0, -sign, 0.0])
        upper = head(f"lowerarm01.{side}") - head(f"upperarm01.{side}")
        fore = head(f"wrist.{side}") - head(f"lowerarm01.{side}")
        hinge = np.cross(_unit(upper), _unit(fore))
        if np.linalg.norm(hinge) < 1e-3:
            # A straight rest arm has no hinge: take the body's forward axis as the bend direction.
            hinge = np.cross(_unit(upper), np.array([0.0, 0.0, 1.0]))
        upper_alignment = _frame_rotation(upper, hinge, lateral, hinge_target)
        fore_alignment = _frame_rotation(fore, hinge, lateral, hinge_target)
        wrist = head(f"wrist.{side}")
        index_knuckle = head(f"finger2-1.{side}") - wrist
        pinky_knuckle = head(f"finger5-1.{side}") - wrist
        hand_direction = head(f"finger3-1.{side}") - wrist
        back_of_hand = sign * np.cross(index_knuckle, pinky_knuckle)
        hand_alignment = _frame_rotation(hand_direction, back_of_hand, lateral, np.array([0.0, 1.0, 0.0]))
        # Half of the hand's twist about the aligned forearm axis (swing-twist split of the quaternion).
        x, y, z, w = Rotation.from_matrix(hand_alignment @ fore_alignment.T).as_quat()
        twist_angle = 2.0 * np.arctan2(np.dot([x, y, z], lateral), w)
        twist_alignment = Rotation.from_rotvec(0.5 * twist_angle * lateral).as_matrix() @ fore_alignment
        assigned = {"upperarm01": upper_alignment, "lowerarm01": fore_alignment,
                    "lowerarm02": twist_alignment, "wrist": hand_alignment}
        for bone, rotation in assigned.items():
            alignment[skeleton.index(f"{bone}.{side}")] = rotation
    # Unassigned bones inherit their parent's alignment (they follow it rigidly at zero pose).
    assigned_bones = {skeleton.index(f"{bone}.{side}") for side in ("L", "R")
                      for bone in ("upperarm01", "lowerarm01", "lowerarm02", "wrist")}
    for bone, parent in enumerate(skeleton.parents):
        if parent >= 0 and bone not in assigned_bones:
            alignment[bone] = alignment[parent]
    return alignment


@dataclass
class SmplxPoseBatch:
    """A batch of SMPL-X pose parameters as torch tensors (axis-angle, rad; metres).

    Shapes: global_orient (N, 3); body_pose (N, 21, 3); left/right_hand_pose (N, 15, 3) or
    None (zero hand pose); leye/reye_pose (N, 3) or None; transl (N, 3) or None.
    """

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    left_hand_pose: torch.Tensor | None = None
    right_hand_pose: torch.Tensor | None = None
    leye_pose: torch.Tensor | None = None
    reye_pose: torch.Tensor | None = None
    transl: torch.Tensor | None = None

    def joint_axis_angles(self) -> torch.Tensor:
        """(N, J, 3) axis-angles of every joint in SMPLX_DRIVEN_JOINTS order (zeros where absent)."""
        orient, body = self.global_orient, self.body_pose
        if orient.ndim != 2 or orient.shape[1] != 3:
            raise ValueError(f"global_orient must be (N, 3), got {tuple(orient.shape)}")
        batch = orient.shape[0]
        if body.shape != (batch, NUM_BODY_JOINTS, 3):
            raise ValueError(f"body_pose must be ({batch}, {NUM_BODY_JOINTS}, 3), got {tuple(body.shape)}")
        parts = [orient[:, None], body]
        for name, count in (("left_hand_pose", NUM_HAND_JOINTS), ("right_hand_pose", NUM_HAND_JOINTS),
                            ("leye_pose", None), ("reye_pose", None)):
            value = getattr(self, name)
            expected = (batch, count, 3) if count else (batch, 3)
            if value is None:
                value = orient.new_zeros(expected)
            elif value.shape != expected:
                raise ValueError(f"{name} must be {expected}, got {tuple(value.shape)}")
            parts.append(value if count else value[:, None])
        return torch.cat([part.to(orient.dtype) for part in parts], dim=1)


class SmplxAdapter:
    """Precomputed SMPL-X -> anny mapping for one skeleton (build once, call per frame).

    Args:
        skeleton: a Skeleton with anny's bone names (any phenotype, canonical frame).
        smplx_rest_pelvis: (3,) rest position of the producer's SMPL-X pelvis joint; the root
            bone head is placed at transl + smplx_rest_pelvis.
    """

    def __init__(self, skeleton: Skeleton, smplx_rest_pelvis: np.ndarray | None = None) -> None:
        missing = [bone for bones in _DRIVES.values() for bone in bones if bone not in skeleton.names]
        if missing or skeleton.names[0] != "root":
            raise ValueError(f"skeleton is not an anny skeleton: missing bones {missing[:6]}"
                             + ("" if skeleton.names[0] == "root" else ", first bone is not 'root'"))
        self.skeleton = skeleton
        count = skeleton.bone_count
        joint_index = {name: index for index, name in enumerate(SMPLX_DRIVEN_JOINTS)}
        driver = np.full(count, -1, dtype=np.int64)
        for joint, bones in _DRIVES.items():
            for bone in bones:
                driver[skeleton.index(bone)] = joint_index[joint]
        # Unlisted bones take their parent's driver: identity relative to it.
        for bone, parent in enumerate(skeleton.parents):
            if driver[bone] < 0:
                if parent < 0:
                    raise ValueError(f"root bone {skeleton.names[bone]!r} has no SMPL-X joint")
                driver[bone] = driver[parent]
        joint_parents = np.asarray(SMPLX_DRIVEN_PARENTS)
        self._driver = torch.as_tensor(driver)
        orientation = skeleton.rest_transforms[:, :3, :3]
        self._alignment = torch.as_tensor(rest_alignment(skeleton))
        self._orientation = torch.as_tensor(orientation)
        self._orientation_t = torch.as_tensor(np.ascontiguousarray(orientation.transpose(0, 2, 1)))
        self._bone_parent = torch.as_tensor(np.where(skeleton.parents < 0, count, skeleton.parents))
        depth = np.zeros(len(SMPLX_DRIVEN_JOINTS), dtype=np.int64)
        for joint, parent in enumerate(joint_parents):
            depth[joint] = 0 if parent < 0 else depth[parent] + 1
        self._joint_levels = [(torch.as_tensor(np.flatnonzero(depth == level)),
                               torch.as_tensor(joint_parents[depth == level]))
                              for level in range(1, int(depth.max()) + 1)]
        pelvis = np.zeros(3) if smplx_rest_pelvis is None else np.asarray(smplx_rest_pelvis, np.float64)
        if pelvis.shape != (3,):
            raise ValueError(f"smplx_rest_pelvis must be (3,), got {pelvis.shape}")
        self._root_offset = torch.as_tensor(pelvis - skeleton.rest_transforms[0, :3, 3])
        self.position_bones = [skeleton.index(SMPLX_TO_ANNY[joint][1]) for joint in SMPLX_BODY_JOINTS]
        self._cast_cache: dict = {}

    def _constants(self, dtype: torch.dtype, device: torch.device):
        key = (dtype, device)
        if key not in self._cast_cache:
            self._cast_cache[key] = tuple(tensor.to(device=device, dtype=dtype) if tensor.is_floating_point()
                                          else tensor.to(device) for tensor in (
                self._alignment, self._orientation, self._orientation_t, self._root_offset))
        return self._cast_cache[key]

    def bone_rotations(self, pose: SmplxPoseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Bone rotations and root translation for Skeleton.forward.

        Returns:
            rotations (N, B, 3, 3) in each bone's rest frame and translation (N, 3), dtype of
            pose.global_orient (use float32 on the per-frame path).
        """
        axis_angles = pose.joint_axis_angles()
        batch, dtype, device = axis_angles.shape[0], axis_angles.dtype, axis_angles.device
        alignment, orientation, orientation_t, root_offset = self._constants(dtype, device)
        world = axis_angle_to_matrix(axis_angles)
        for joints, parents in self._joint_levels:
            world[:, joints] = world[:, parents] @ world[:, joints]
        delta = world[:, self._driver] @ alignment
        eye = torch.eye(3, dtype=dtype, device=device).expand(batch, 1, 3, 3)
        delta_parent = torch.cat([delta, eye], dim=1)[:, self._bone_parent]
        rotations = orientation_t @ delta_parent.transpose(-1, -2) @ delta @ orientation
        translation = root_offset.expand(batch, 3)
        if pose.transl is not None:
            if pose.transl.shape != (batch, 3):
                raise ValueError(f"transl must be ({batch}, 3), got {tuple(pose.transl.shape)}")
            translation = translation + pose.transl.to(dtype)
        return rotations, translation

    def joint_positions(self, pose: SmplxPoseBatch) -> torch.Tensor:
        """(N, 22, 3) posed heads of the anny bones standing for the 22 SMPL-X body joints."""
        rotations, translation = self.bone_rotations(pose)
        posed = self.skeleton.forward(rotations, translation)
        return posed[:, self.position_bones, :3, 3]


_ADAPTERS: dict[int, tuple[weakref.ref, SmplxAdapter]] = {}


def adapter_for(skeleton: Skeleton) -> SmplxAdapter:
    """The cached SmplxAdapter of a skeleton (default smplx_rest_pelvis); built on first use."""
    entry = _ADAPTERS.get(id(skeleton))
    if entry is None or entry[0]() is not skeleton:
        entry = (weakref.ref(skeleton), SmplxAdapter(skeleton))
        _ADAPTERS[id(skeleton)] = entry
    return entry[1]


def smplx_to_bone_rotations(skeleton: Skeleton, global_orient: torch.Tensor, body_pose: torch.Tensor,
                            left_hand_pose: torch.Tensor | None = None,
                            right_hand_pose: torch.Tensor | None = None,
                            leye_pose: torch.Tensor | None = None, reye_pose: torch.Tensor | None = None,
                            transl: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """SMPL-X pose parameters -> (rotations (N, B, 3, 3), translation (N, 3)) for skeleton.forward.

    Args:
        skeleton: a Skeleton with anny's bone names.
        global_orient: (N, 3); body_pose: (N, 21, 3); hand poses (N, 15, 3); eye poses (N, 3);
            transl (N, 3) pelvis position, or None. Axis-angle in radians, metres.
    """
    pose = SmplxPoseBatch(global_orient, body_pose, left_hand_pose, right_hand_pose, leye_pose, reye_pose, transl)
    return adapter_for(skeleton).bone_rotations(pose)


def smplx_joint_positions(skeleton: Skeleton, global_orient: torch.Tensor, body_pose: torch.Tensor,
                          left_hand_pose: torch.Tensor | None = None,
                          right_hand_pose: torch.Tensor | None = None,
                          transl: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 22, 3) positions, in SMPL-X body-joint order, of the anny bones matching the SMPL-X joints
    (see SMPLX_TO_ANNY) when the skeleton is driven by these parameters."""
    pose = SmplxPoseBatch(global_orient, body_pose, left_hand_pose, right_hand_pose, transl=transl)
    return adapter_for(skeleton).joint_positions(pose)
