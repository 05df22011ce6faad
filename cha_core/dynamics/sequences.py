"""Training motion for the dynamics network, built on the fly from the data engine.

A data recipe is a list of SequenceRecipe (subject seed, garment type, motion clip, first frame,
frame count): make_subject builds the body and the garment (canonical rest mesh, skin weights),
load_clip retargets the clip to that body and AvatarPoser skins body and garment per frame. The
garment starts at its skinned first-frame shape with zero velocity; afterwards only the network
moves it. Materials are not part of a sequence: the trainer draws a new HOOD-range material
each time a rollout of a sequence (re)starts.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from cha_core.garments import GARMENT_TYPES
from cha_core.physics import ClothTopology

DEFAULT_GARMENTS = ("tshirt", "pants", "skirt", "tanktop", "shorts", "longsleeve")
DEFAULT_CLIPS = ("deepmimic_walk", "deepmimic_run", "deepmimic_dance_a", "deepmimic_kick", "deepmimic_spin",
                 "deepmimic_jump")


@dataclass(frozen=True)
class SequenceRecipe:
    """One training sequence: subject seed, garment type, clip name, first frame, frame count."""

    seed: int
    garment_type: str
    clip: str
    first_frame: int
    frames: int


@dataclass
class TrainingSequence:
    """Arrays of one sequence (float64 positions, m): garment rest_vertices (V, 3) and faces (F, 3),
    garment_start (V, 3) (skinned first frame), body_vertices (T, N, 3), body_faces (M, 3), dt s."""

    name: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    garment_start: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float
    topology: ClothTopology


def default_recipe(sequences: int, frames: int, seed: int, garments: tuple[str, ...] = DEFAULT_GARMENTS,
                   clips: tuple[str, ...] = DEFAULT_CLIPS) -> list[SequenceRecipe]:
    """`sequences` recipes cycling through garments and clips, subject seeds seed, seed + 1, ..."""
    for garment in garments:
        if garment not in GARMENT_TYPES:
            raise ValueError(f"unknown garment type {garment!r}; types are {GARMENT_TYPES}")
    return [SequenceRecipe(seed + index, garments[index % len(garments)], clips[index % len(clips)], 0, frames)
            for index in range(sequences)]


def build_sequences(recipe: list[SequenceRecipe], progress: bool = True) -> list[TrainingSequence]:
    """Build each recipe's body and garment motion (a few seconds per sequence)."""
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.body.motion.library import load_clip
    from cha_core.data import make_subject
    from cha_core.data.subjects import tpose_joints
    from cha_core.drive.poser import AvatarPoser

    anny = AnnyBody()
    built = []
    for item in tqdm(recipe, desc="dynamics sequences", unit="sequence", disable=not progress):
        subject = make_subject(item.seed, f"dynamics-train-{item.seed}", outfit=(item.garment_type,), anny=anny)
        clip = load_clip(item.clip, target_rest_joints=tpose_joints(subject.avatar))
        last = min(clip.frame_count, item.first_frame + item.frames)
        if last - item.first_frame < 2:
            raise ValueError(f"{item}: clip {item.clip} has only {clip.frame_count} frames")
        poser = AvatarPoser(subject.avatar)
        posed = [poser.pose(clip.params(frame)) for frame in range(item.first_frame, last)]
        garment = subject.avatar.garments[0].mesh
        built.append(TrainingSequence(
            name=f"{item.garment_type}-{item.seed}-{item.clip}",
            rest_vertices=garment.vertices.astype(np.float64), faces=garment.faces.astype(np.int64),
            garment_start=posed[0][1][0].astype(np.float64),
            body_vertices=np.stack([body for body, _ in posed]).astype(np.float64),
            body_faces=subject.avatar.body.faces.astype(np.int64), dt=1.0 / float(clip.fps),
            topology=ClothTopology.from_mesh(garment.vertices, garment.faces)))
    return built


def recipe_to_dicts(recipe: list[SequenceRecipe]) -> list[dict]:
    return [asdict(item) for item in recipe]


def recipe_from_dicts(items: list[dict]) -> list[SequenceRecipe]:
    return [SequenceRecipe(**item) for item in items]
