"""The embedded demo: a clothed subject turning around on the spot, then walking.

Everything here is deterministic from a seed: the subject (anny body + T-shirt + pants),
its motion (a synthesised 360° turn, then a walking stretch of the real CMU clip 131_01),
the fixed pinhole camera, and per-frame renders. cha_ros.demo_bag writes the result as
bags/demo (the README's default input).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cha_core.avatar import Avatar
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS, SmplxParams
from cha_core.render import CLASS_IDS, Camera, Mesh, orbit_camera

GARMENT_LABELS = {"tshirt": "upper_garment", "longsleeve": "upper_garment", "tanktop": "upper_garment",
                  "pants": "lower_garment", "shorts": "lower_garment", "skirt": "lower_garment",
                  "dress": "dress"}


@dataclass
class DemoConfig:
    """Demo sequence settings (defaults give the shipped bags/demo)."""

    seed: int = 7
    fps: float = 30.0
    turn_seconds: float = 4.0
    walk_clip: str = "cmu_131_01"
    walk_start_frame: int = 136   # at 30 fps: the straight walk, arms down (the stop raises an arm)
    walk_seconds: float = 1.6
    width: int = 320
    height: int = 256
    horizontal_fov_deg: float = 60.0
    camera_distance_m: float = 3.4
    camera_height_m: float = 1.1
    outfit: tuple[str, ...] = ("pants", "tshirt")
    ground_truth_every: int = 5

    @property
    def vertical_fov(self) -> float:
        focal = 0.5 * self.width / np.tan(0.5 * np.deg2rad(self.horizontal_fov_deg))
        return 2.0 * np.arctan(0.5 * self.height / focal)


@dataclass
class DemoSequence:
    """World-frame motion of the demo (y up, metres) plus the fixed camera."""

    params: list[SmplxParams]
    camera: Camera
    phases: list[str] = field(default_factory=list)


def build_subject(config: DemoConfig) -> Avatar:
    """The demo avatar: the default anny body wearing config.outfit (inner garments first)."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.garments import GarmentSize, make_garment

    avatar = make_body_avatar(None, avatar_id="demo_subject")
    rng = np.random.default_rng(config.seed)
    garments = []
    for garment_type in config.outfit:
        size = GarmentSize(ease_m=0.02 if garment_type in ("tshirt", "longsleeve") else 0.015)
        garments.append(make_garment(garment_type, avatar, size=size, material="cotton", rng=rng,
                                     inner=list(garments)))
    avatar.garments = garments
    avatar.validate()
    return avatar


def _relaxed_arms(frame: int, fps: float) -> np.ndarray:
    """(21, 3) body pose: arms lowered from the T-pose with a slight, slow sway."""
    pose = np.zeros((21, 3), np.float32)
    sway = 0.08 * np.sin(2 * np.pi * 0.5 * frame / fps)
    joint = {name: index - 1 for index, name in enumerate(SMPLX_BODY_JOINTS)}
    pose[joint["left_shoulder"]] = [0.0, 0.0, -1.15 + sway]
    pose[joint["right_shoulder"]] = [0.0, 0.0, 1.15 - sway]
    pose[joint["left_elbow"]] = [0.0, -0.25, 0.0]
    pose[joint["right_elbow"]] = [0.0, 0.25, 0.0]
    return pose


def _slerp_poses(first: np.ndarray, second: np.ndarray, fraction: float) -> np.ndarray:
    """(J, 3) axis-angle poses interpolated joint by joint on the rotation group."""
    relative = Rotation.from_rotvec(first).inv() * Rotation.from_rotvec(second)
    return (Rotation.from_rotvec(first) * Rotation.from_rotvec(relative.as_rotvec() * fraction)).as_rotvec().astype(np.float32)


def demo_sequence(config: DemoConfig, avatar: Avatar) -> DemoSequence:
    """Turn on the spot (yaw 0 -> 360° and round to the walking direction), then walk across the view.

    The clip's root path is scaled by the ratio of the avatar's to the source's pelvis-to-ankle
    height (so strides fit the legs), and the whole sequence is lifted so that the lowest
    vertex of the median frame touches the ground (y = 0).
    """
    from cha_core.motion.library import load_clip
    from cha_core.body.smplx_adapter import smplx_joint_positions
    from cha_core.drive.poser import AvatarPoser

    clip = load_clip(config.walk_clip, fps=config.fps)
    walk_frames = int(round(config.walk_seconds * config.fps))
    if config.walk_start_frame + walk_frames > clip.frame_count:
        raise ValueError(f"{config.walk_clip} has {clip.frame_count} frames at {config.fps} fps, the walk "
                         f"needs frames {config.walk_start_frame}..{config.walk_start_frame + walk_frames}")
    walk = slice(config.walk_start_frame, config.walk_start_frame + walk_frames)
    ankles = [SMPLX_BODY_JOINTS.index("left_ankle"), SMPLX_BODY_JOINTS.index("right_ankle")]
    zeros = torch.zeros(1, 3)
    avatar_joints = smplx_joint_positions(avatar.skeleton, zeros, torch.zeros(1, 21, 3))[0].numpy()
    avatar_leg = avatar_joints[0, 1] - avatar_joints[ankles, 1].mean()
    source_leg = clip.rest_joints[0, 1] - clip.rest_joints[ankles, 1].mean()
    transl = clip.transl[walk].astype(np.float64) * (avatar_leg / max(source_leg, 1e-6))
    heading = transl[-1] - transl[0]
    heading_yaw = np.arctan2(heading[0], heading[2])
    # Turn the clip so that it walks along +x, centred in front of the camera.
    align = Rotation.from_rotvec([0.0, np.pi / 2 - heading_yaw, 0.0])
    centre = np.array([transl[:, 0].mean(), 0.0, transl[:, 2].mean()])
    walk_transl = align.apply(transl - centre)
    walk_orient = (align * Rotation.from_rotvec(clip.global_orient[walk])).as_rotvec()

    params, phases = [], []
    turn_frames = int(round(config.turn_seconds * config.fps))
    blend_frames = min(15, turn_frames)
    start = walk_transl[0]
    walk_start_yaw = Rotation.from_rotvec(walk_orient[0]).as_euler("YXZ")[0]
    # One full turn plus the way round to the walking direction, so the walk starts smoothly.
    total_yaw = 2 * np.pi + np.mod(walk_start_yaw, 2 * np.pi)
    for frame in range(turn_frames):
        pose = _relaxed_arms(frame, config.fps)
        blend = (frame - (turn_frames - blend_frames)) / blend_frames
        if blend > 0:
            pose = _slerp_poses(pose, clip.body_pose[walk][0], blend)
        params.append(SmplxParams(global_orient=np.array([0.0, total_yaw * frame / turn_frames, 0.0], np.float32),
                                  body_pose=pose, transl=start.astype(np.float32)))
        phases.append("turn")
    for index in range(walk_frames):
        params.append(SmplxParams(global_orient=walk_orient[index].astype(np.float32),
                                  body_pose=clip.body_pose[walk][index].astype(np.float32),
                                  transl=walk_transl[index].astype(np.float32)))
        phases.append("walk")
    poser = AvatarPoser(avatar)
    lowest = np.median([poser.pose(item)[0][:, 1].min() for item in params])
    for item in params:
        item.transl[1] -= lowest
        item.validate()
    target = np.array([0.0, config.camera_height_m - 0.2, 0.0])
    camera = orbit_camera(target, yaw=0.0, distance=config.camera_distance_m, width=config.width,
                          height=config.height, elevation=np.arctan2(0.2, config.camera_distance_m),
                          vertical_fov=config.vertical_fov)
    return DemoSequence(params=params, camera=camera, phases=phases)


def to_camera_frame(params: SmplxParams, camera: Camera) -> SmplxParams:
    """The same body in the camera's optical frame (x right, y down, z forward), as an HPS reports it.

    The pelvis moves by the world-to-camera transform; global_orient is pre-multiplied by its rotation.
    """
    rotation = np.asarray(camera.rotation, np.float64)
    orient = Rotation.from_matrix(rotation) * Rotation.from_rotvec(params.global_orient)
    transl = rotation @ params.transl.astype(np.float64) + np.asarray(camera.translation, np.float64)
    return SmplxParams(betas=params.betas, global_orient=orient.as_rotvec().astype(np.float32),
                       body_pose=params.body_pose, transl=transl.astype(np.float32),
                       joint_confidence=params.joint_confidence, confidence=params.confidence,
                       gender=params.gender)


def scene_meshes(avatar: Avatar, body: np.ndarray, garments: list[np.ndarray]) -> list[Mesh]:
    """Render meshes of a posed avatar; patterns follow the cloth through rest-pose texcoords."""
    meshes = [Mesh(body, avatar.body.faces, labels=CLASS_IDS["skin"], texcoords=avatar.body.vertices,
                   two_sided=False)]
    for garment, vertices in zip(avatar.garments, garments):
        meshes.append(Mesh(vertices, garment.mesh.faces, labels=CLASS_IDS[GARMENT_LABELS[garment.garment_type]],
                           texcoords=garment.mesh.vertices))
    return meshes
