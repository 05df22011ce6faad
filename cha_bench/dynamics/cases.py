"""The held-out sequences of `cha bench dynamics`: which clips and subject seeds a checkpoint
did not train on (held_out_split), and each sequence's garments resampled, skinned through the
clip and started clear of the body (outfit_case)."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cha_bench.dynamics.baselines import SkinnedMotion, skinned_motion
from cha_bench.physics.sweep import ClothScene, resampled_garment
from cha_core.dynamics.sequences import HELD_OUT_SEED_START
from cha_core.garments import GarmentSize

PREFERRED_CLIPS = ("deepmimic_dance_b", "cmu_131_01", "deepmimic_spin", "deepmimic_punch", "deepmimic_spinkick",
                   "deepmimic_walk")
"""Held-out clips are taken in this order first (moderate motion), then any other held-out clip."""


@dataclass(frozen=True)
class HeldOut:
    """Clips and subject seeds unseen in training, and the training clips (for the SNUG-like fit)."""

    clips: tuple[str, ...]
    seeds: tuple[int, ...]
    training_clips: tuple[str, ...]
    source: str


def held_out_split(checkpoint: dict, available: list[str], count: int = 16) -> HeldOut:
    """The held-out clips and `count` subject seeds of a checkpoint (see the module docstring)."""
    recipe = checkpoint.get("recipe") or []
    training_clips = tuple(dict.fromkeys(item["clip"] for item in recipe))
    training_seeds = {int(item["seed"]) for item in recipe}
    stored = checkpoint.get("held_out")
    if stored:
        clips = [clip for clip in stored.get("clips", []) if clip in available]
        first = int(stored.get("subject_seeds_from", HELD_OUT_SEED_START))
        source = "checkpoint held_out"
    else:
        clips = [clip for clip in available if clip not in training_clips]
        first = max([HELD_OUT_SEED_START - 1, *training_seeds]) + 1
        source = "complement of the checkpoint recipe"
    clips = sorted(clips, key=lambda clip: (PREFERRED_CLIPS.index(clip) if clip in PREFERRED_CLIPS
                                            else len(PREFERRED_CLIPS), clip))
    if not clips:
        raise ValueError("the checkpoint leaves no motion clip held out")
    seeds = tuple(seed for seed in range(first, first + count + len(training_seeds)) if seed not in training_seeds
                  )[:count]
    usable_training = tuple(clip for clip in training_clips if clip in available and clip not in clips)
    return HeldOut(tuple(clips), seeds, usable_training or tuple(c for c in available if c not in clips)[:2], source)


@dataclass
class GarmentCase:
    """One garment of a held-out sequence: its ClothScene (start = skinned frame 0 pushed clear of
    the body), skinned positions (T, V, 3), the SkinnedMotion (SNUG-like input), the garment's
    index in the outfit's avatar and `previous` (V, 3): the start minus the skinned motion of the
    first frame, which gives every method the body's initial velocity."""

    garment_type: str
    scene: ClothScene
    skinned: np.ndarray
    motion: SkinnedMotion
    index: int
    previous: np.ndarray


@dataclass
class OutfitCase:
    """A held-out sequence: a subject wearing one or more garments, body (T, N, 3) per frame;
    avatar: with the resampled garments; source: the avatar as given (full-resolution garments)."""

    label: str
    clip: str
    avatar: object
    garments: list[GarmentCase]
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float
    skin_ms: float
    layers: list[tuple[str, str]]
    source: object

    def garment(self, garment_type: str) -> GarmentCase:
        return next(case for case in self.garments if case.garment_type == garment_type)


def outfit_case(label: str, avatar, clip_name: str, frames: int, vertex_budget: int) -> OutfitCase:
    """Resample the avatar's garments, retarget the clip and skin everything through `frames` + 1 frames."""
    from copy import copy

    from cha_core.motion.library import load_clip
    from cha_core.data.subjects import tpose_joints
    from cha_core.drive.poser import AvatarPoser
    from cha_core.dynamics.sequences import clear_of_body
    from cha_core.garments import GarmentBody

    body = GarmentBody.from_avatar(avatar)
    resampled = copy(avatar)
    resampled.garments = [resampled_garment(garment, body, vertex_budget) for garment in avatar.garments]
    clip = load_clip(clip_name, target_rest_joints=tpose_joints(resampled))
    count = min(frames + 1, clip.frame_count)
    params = [clip.params(frame) for frame in range(count)]
    poser = AvatarPoser(resampled)
    started = time.perf_counter()
    posed = [poser.pose(frame_params) for frame_params in params]
    skin_ms = 1e3 * (time.perf_counter() - started) / count
    bodies = np.stack([body_vertices for body_vertices, _ in posed]).astype(np.float64)
    faces = np.asarray(resampled.body.faces, np.int64)
    dt = 1.0 / float(clip.fps)
    cases = []
    for index, garment in enumerate(resampled.garments):
        skinned = np.stack([parts[index] for _, parts in posed]).astype(np.float64)
        start = clear_of_body(skinned[0], bodies[0], faces)
        scene = ClothScene(f"{label}/{garment.garment_type}", garment.mesh.vertices.astype(np.float64),
                           np.asarray(garment.mesh.faces, np.int64), start, garment.material(), bodies, faces, dt)
        cases.append(GarmentCase(garment.garment_type, scene, skinned, skinned_motion(resampled, index, params, dt),
                                 index, start - (skinned[1] - skinned[0])))
    types = [garment.garment_type for garment in resampled.garments]
    layers = [(types[outer], types[inner]) for outer in range(len(types)) for inner in range(outer)
              if resampled.garments[outer].layer > resampled.garments[inner].layer]
    return OutfitCase(label, clip_name, resampled, cases, bodies, faces, dt, skin_ms, layers, avatar)


def custom_avatar(anny, label: str, garment_type: str, phenotype: dict | None = None,
                  size: GarmentSize | None = None, material=None):
    """A body (phenotype, default mean) wearing one garment of the given size and material."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.garments import GarmentBody, make_garment

    avatar = make_body_avatar(phenotype, label, anny)
    avatar.garments = [make_garment(garment_type, GarmentBody.from_avatar(avatar), size or GarmentSize(),
                                    material=material or "cotton")]
    return avatar
