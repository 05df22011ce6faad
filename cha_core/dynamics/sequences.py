"""Training motion for the dynamics network, built on the fly from the data engine.

A data recipe is a list of SequenceRecipe (subject seed, garment type, motion clip, first frame,
frame count): make_subject builds the body and the garment (canonical rest mesh, skin weights),
load_clip retargets the clip to that body and AvatarPoser skins body and garment per frame. The
garment starts at its skinned first-frame shape, projected out of the body to `START_CLEARANCE_M`
where skinning left it inside or within the collision margin, moving with the skinned garment's
velocity (a body walking at 1 m/s moves 3 cm a frame: a garment started at rest would end up
inside it); afterwards only the network moves it.

Held out from the default recipe, for evaluation: the clips HELD_OUT_CLIPS (the CMU walk of the
demo bag among them) and the subject seeds from HELD_OUT_SEED_START on. Materials are not part of a sequence: the trainer draws a new HOOD-range material
each time a rollout of a sequence (re)starts.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from cha_core.garments import GARMENT_TYPES
from cha_core.physics import BodyContact, ClothTopology, body_contacts

DEFAULT_GARMENTS = ("tshirt", "pants", "dress", "tanktop", "skirt", "shorts", "longsleeve")
DEFAULT_CLIPS = ("deepmimic_walk", "deepmimic_run", "deepmimic_dance_a", "deepmimic_kick", "deepmimic_jump",
                 "deepmimic_punch", "deepmimic_spinkick", "cmu_131_02")
HELD_OUT_CLIPS = ("cmu_131_01", "deepmimic_dance_b", "deepmimic_spin")
HELD_OUT_SEED_START = 1000
START_CLEARANCE_M = 4e-3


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
    garment_start (V, 3) (skinned first frame), body_vertices (T, N, 3), body_faces (M, 3), dt s;
    garment_previous (V, 3): the garment one frame before the start, which sets the initial
    velocity (None: at rest); garment_skinned (T, V, 3): the skinned garment of every frame (the
    skinning baseline of evaluation; None when not kept)."""

    name: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    garment_start: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    dt: float
    topology: ClothTopology
    garment_previous: np.ndarray | None = None
    garment_skinned: np.ndarray | None = None


def default_recipe(sequences: int, frames: int, seed: int, garments: tuple[str, ...] = DEFAULT_GARMENTS,
                   clips: tuple[str, ...] = DEFAULT_CLIPS) -> list[SequenceRecipe]:
    """`sequences` recipes cycling through garments and clips, subject seeds seed, seed + 1, ..."""
    for garment in garments:
        if garment not in GARMENT_TYPES:
            raise ValueError(f"unknown garment type {garment!r}; types are {GARMENT_TYPES}")
    return [SequenceRecipe(seed + index, garments[index % len(garments)], clips[index % len(clips)], 0, frames)
            for index in range(sequences)]


def clear_of_body(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                  clearance: float = START_CLEARANCE_M, contact: BodyContact | None = None) -> np.ndarray:
    """points (P, 3) with every one closer to the body surface than `clearance` (or inside it)
    moved to its closest body point plus clearance along the body normal; (P, 3) float64.
    contact: the points' body contacts, where already found."""
    contact = body_contacts(points, body_vertices, body_faces) if contact is None else contact
    cleared = np.array(points, np.float64)
    close = contact.signed_distance < clearance
    cleared[close] = contact.point[close] + clearance * contact.normal[close]
    return cleared


def held_out_recipe(frames: int, garments: tuple[str, ...] = ("tshirt", "pants", "dress", "tanktop"),
                    clips: tuple[str, ...] = HELD_OUT_CLIPS) -> list[SequenceRecipe]:
    """Evaluation recipes: every garment on every held-out clip, unseen subjects (HELD_OUT_SEED_START + i)."""
    return [SequenceRecipe(HELD_OUT_SEED_START + index, garment, clip, 0, frames)
            for index, (clip, garment) in enumerate((clip, garment) for clip in clips for garment in garments)]


def check_not_held_out(recipe: list[SequenceRecipe]) -> None:
    """Raise ValueError if a training recipe uses a held-out clip or subject seed."""
    for item in recipe:
        if item.clip in HELD_OUT_CLIPS or item.seed >= HELD_OUT_SEED_START:
            raise ValueError(f"{item} uses a held-out clip ({HELD_OUT_CLIPS}) or seed (>= {HELD_OUT_SEED_START})")


def build_sequences(recipe: list[SequenceRecipe], progress: bool = True, keep_skinned: bool = False
                    ) -> list[TrainingSequence]:
    """Build each recipe's body and garment motion (a few seconds per sequence); keep_skinned
    stores the skinned garment of every frame (evaluation)."""
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.motion.library import load_clip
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
        body_faces = subject.avatar.body.faces.astype(np.int64)
        start = clear_of_body(posed[0][1][0], posed[0][0], body_faces)
        built.append(TrainingSequence(
            name=f"{item.garment_type}-{item.seed}-{item.clip}",
            rest_vertices=garment.vertices.astype(np.float64), faces=garment.faces.astype(np.int64),
            garment_start=start, garment_previous=start - (posed[1][1][0] - posed[0][1][0]),
            body_vertices=np.stack([body for body, _ in posed]).astype(np.float64),
            body_faces=body_faces, dt=1.0 / float(clip.fps),
            topology=ClothTopology.from_mesh(garment.vertices, garment.faces),
            garment_skinned=np.stack([garments[0] for _, garments in posed]).astype(np.float64)
            if keep_skinned else None))
    return built


def recipe_to_dicts(recipe: list[SequenceRecipe]) -> list[dict]:
    return [asdict(item) for item in recipe]


def recipe_from_dicts(items: list[dict]) -> list[SequenceRecipe]:
    return [SequenceRecipe(**item) for item in items]
