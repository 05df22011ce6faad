"""Posed, multi-view frames of a subject: poses from motion clips, orbit cameras, rendered channels.

Every array a set stores for a subject comes from render_subject(): for P poses (the A-pose
first, then random frames of motion clips retargeted to the subject's skeleton) and N
cameras per pose on an orbit around the posed body (evenly spaced yaws with a random
offset, jittered elevation), the posed merged vertices, SMPL-X parameters, cameras and the
requested render channels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cha_core.motion.library import load_clip
from cha_core.body.smplx_layout import SmplxParams
from cha_core.data.subjects import Subject, a_pose_params, tpose_joints
from cha_core.drive.poser import AvatarPoser
from cha_core.render import Camera, Renderer, orbit_camera

UPRIGHT_CLIPS = ("cmu_131_01", "cmu_131_02", "deepmimic_dance_a", "deepmimic_dance_b", "deepmimic_jump",
                 "deepmimic_kick", "deepmimic_punch", "deepmimic_run", "deepmimic_spin",
                 "deepmimic_spinkick", "deepmimic_walk")
"""Clips whose frames are standing poses (no crawling, rolling or flips): the pose pool for images."""

FRAME_CHANNELS = {"recon": ("rgb", "normal", "depth", "labels", "visibility"),
                  "seg": ("rgb", "labels", "visibility")}
VERTICAL_FOV_RAD = np.deg2rad(40.0)


@dataclass(frozen=True)
class PoseSample:
    """One pose: its source ("a-pose" or a clip name), the clip frame (-1 for the A-pose), parameters."""

    source: str
    frame: int
    params: SmplxParams


def sample_poses(rng: np.random.Generator, subject: Subject, count: int,
                 clips: list[str] | None = None) -> list[PoseSample]:
    """The A-pose, then `count` random frames of random clips retargeted to the subject's body."""
    clips = list(UPRIGHT_CLIPS) if clips is None else clips
    if count > 0 and not clips:
        raise ValueError("no motion clips given to pose the subject")
    poses = [PoseSample("a-pose", -1, a_pose_params())]
    rest_joints = tpose_joints(subject.avatar)
    loaded = {}
    for _ in range(count):
        name = str(rng.choice(clips))
        if name not in loaded:
            loaded[name] = load_clip(name, target_rest_joints=rest_joints)
        frame = int(rng.integers(loaded[name].frame_count))
        poses.append(PoseSample(name, frame, loaded[name].params(frame)))
    return poses


def orbit_cameras(rng: np.random.Generator, vertices: np.ndarray, views: int, resolution: int,
                  elevation_jitter_rad: float = np.deg2rad(10.0)) -> list[Camera]:
    """`views` pinhole cameras around the vertices' bounding box (yaws evenly spaced, random
    offset; elevation uniform in +-jitter), far enough that the whole body fits the image."""
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low + high)
    half_extent = 0.5 * max(high[1] - low[1], float(np.hypot(high[0] - low[0], high[2] - low[2])))
    distance = 1.1 * half_extent / np.tan(0.5 * VERTICAL_FOV_RAD) + 0.3
    offset = rng.uniform(0.0, 2.0 * np.pi / views)
    return [orbit_camera(centre, offset + 2.0 * np.pi * view / views, distance, resolution, resolution,
                         elevation=float(rng.uniform(-elevation_jitter_rad, elevation_jitter_rad)),
                         vertical_fov=VERTICAL_FOV_RAD)
            for view in range(views)]


def render_subject(renderer: Renderer, subject: Subject, poses: list[PoseSample], views: int,
                   resolution: int, rng: np.random.Generator, channels: tuple[str, ...]
                   ) -> dict[str, np.ndarray]:
    """Pose the subject, place cameras and render.

    Returns (P poses, N views, V merged vertices, H = W = resolution):
        posed_vertices (P, V, 3) float32; smplx_global_orient (P, 3), smplx_body_pose (P, 21, 3),
        smplx_transl (P, 3) float32; camera_intrinsics (P, N, 3, 3), camera_rotation (P, N, 3, 3),
        camera_translation (P, N, 3) float32; and per requested channel: rgb (P, N, H, W, 3)
        uint8, normal (P, N, H, W, 3) float16 (camera frame), depth (P, N, H, W) float32 m,
        labels (P, N, H, W) uint8 + mask (P, N, H, W) bool, visibility (P, N, V) bool.
    """
    poser = AvatarPoser(subject.avatar)
    arrays: dict[str, list] = {key: [] for key in (
        "posed_vertices", "smplx_global_orient", "smplx_body_pose", "smplx_transl",
        "camera_intrinsics", "camera_rotation", "camera_translation", *channels)}
    if "labels" in channels:
        arrays["mask"] = []
    for pose in poses:
        body, garments = poser.pose(pose.params)
        parts = [body] + garments
        posed = np.concatenate(parts).astype(np.float32)
        arrays["posed_vertices"].append(posed)
        arrays["smplx_global_orient"].append(pose.params.global_orient)
        arrays["smplx_body_pose"].append(pose.params.body_pose)
        arrays["smplx_transl"].append(pose.params.transl)
        cameras = orbit_cameras(rng, posed, views, resolution)
        arrays["camera_intrinsics"].append([camera.intrinsics for camera in cameras])
        arrays["camera_rotation"].append([camera.rotation for camera in cameras])
        arrays["camera_translation"].append([camera.translation for camera in cameras])
        scene = subject.scene(parts)
        per_view: dict[str, list] = {key: [] for key in arrays if key in channels or key == "mask"}
        for camera in cameras:
            output = renderer.render(scene, camera, subject.appearance, channels=channels)
            if "rgb" in channels:
                per_view["rgb"].append(output.rgb)
            if "normal" in channels:
                per_view["normal"].append(output.normal.astype(np.float16))
            if "depth" in channels:
                per_view["depth"].append(output.depth)
            if "labels" in channels:
                per_view["labels"].append(output.labels)
                per_view["mask"].append(output.mask)
            if "visibility" in channels:
                per_view["visibility"].append(np.concatenate(output.visibility))
        for key, values in per_view.items():
            arrays[key].append(np.stack(values))
    result = {key: np.asarray(values) for key, values in arrays.items()}
    for key in ("posed_vertices", "smplx_global_orient", "smplx_body_pose", "smplx_transl",
                "camera_intrinsics", "camera_rotation", "camera_translation"):
        result[key] = result[key].astype(np.float32)
    return result
