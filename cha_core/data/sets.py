"""Generation of the recon, seg and dynamics sets (the `cha data` command's work).

Layout under the data directory (default data/, git-ignored):

    recon/index.json, recon/subject_00000.npz, ...      one file per subject
    seg/index.json, seg/subject_00000.npz, ...
    dynamics/index.json, dynamics/sequence_00000.npz, dynamics/avatars/sequence_00000.npz

Every item has its own seed, drawn from (config seed, set, item index), so an item does
not depend on how many items come before it, and the same config gives the same files
byte for byte (the avatar files of the dynamics set excepted: save_avatar stamps zip times).

recon item: canonical_vertices (V, 3), faces (F, 3) int32, vertex_labels (V,) uint8,
part_counts (1 + G,) int32 (body, then garments, in the merged order), phenotype (S,),
and render_subject()'s posed vertices, SMPL-X parameters, cameras and all channels.
seg item: vertex_labels, part_counts, SMPL-X parameters, cameras, rgb, labels, mask,
visibility. dynamics item: body_faces, body_vertices (T, N_body, 3) posed by the motion,
garment_rest_vertices, garment_faces, material (5,) = [density kg/m^2, lame_mu Pa,
lame_lambda Pa, bending_stiffness N m, thickness m], smplx_* (T, ...), fps, and
garment_simulated (T, N_g, 3) when a simulator is plugged in (DynamicsConfig.simulator).
"""
from __future__ import annotations

import importlib
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from cha_core.avatar.model import Avatar, save_avatar
from cha_core.body.anny_backend import AnnyBody
from cha_core.motion.library import list_clips, load_clip
from cha_core.body.smplx_layout import SmplxParams
from cha_core.data import storage
from cha_core.data.frames import FRAME_CHANNELS, render_subject, sample_poses
from cha_core.data.subjects import SubjectConfig, make_subject, tpose_joints
from cha_core.drive.poser import AvatarPoser
from cha_core.garments import GARMENT_TYPES, sample_material
from cha_core.render import Renderer

SET_NAMES = ("recon", "seg", "dynamics")
_SET_CODES = {"recon": 1, "seg": 2, "dynamics": 3}


def item_seed(seed: int, set_name: str, index: int) -> int:
    """Seed of one item, from the config seed, the set and the item index."""
    return int(np.random.SeedSequence([seed, _SET_CODES[set_name], index]).generate_state(1)[0])


@dataclass(frozen=True)
class FrameSetConfig:
    """recon / seg set: `subjects` subjects, each in the A-pose and `poses` random clip poses,
    seen by `views` orbit cameras per pose at resolution x resolution pixels."""

    subjects: int = 4
    views: int = 8
    poses: int = 2
    resolution: int = 512
    seed: int = 0
    subject: SubjectConfig = field(default_factory=SubjectConfig)

    def validate(self) -> None:
        if self.subjects < 1 or self.views < 1 or self.poses < 0 or not 16 <= self.resolution <= 2048:
            raise ValueError(f"need subjects >= 1, views >= 1, poses >= 0, resolution in [16, 2048]: {self}")


@dataclass(frozen=True)
class DynamicsConfig:
    """dynamics set: `sequences` (garment type x motion clip x material) of up to `frames` frames.

    clips: clip names to draw from (None: every clip on this machine).
    simulator: "module:function" of a cloth simulator (see Simulator) whose output is stored as
        the physics ground truth; None stores body, garment rest state and motion only.
    """

    sequences: int = 4
    frames: int = 60
    seed: int = 0
    clips: tuple[str, ...] | None = None
    simulator: str | None = None

    def validate(self) -> None:
        if self.sequences < 1 or self.frames < 2:
            raise ValueError(f"need sequences >= 1 and frames >= 2: {self}")


class Simulator(Protocol):
    """Cloth simulator plugged into the dynamics set (the reference solver of the physics issue).

    Called with the avatar (body + the one garment, canonical rest state and materials), the
    garment's index in avatar.garments, the per-frame SMPL-X parameters, the posed body
    vertices (T, N_body, 3) float32 and the frame rate; returns the simulated garment
    vertices (T, N_g, 3).
    """

    def __call__(self, avatar: Avatar, garment_index: int, params: list[SmplxParams],
                 body_vertices: np.ndarray, fps: float) -> np.ndarray: ...


def load_simulator(spec: str) -> Simulator:
    """Import a simulator given as "package.module:function"."""
    module_name, _, attribute = spec.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"simulator must be given as 'module:function', got {spec!r}")
    simulator = getattr(importlib.import_module(module_name), attribute)
    if not callable(simulator):
        raise ValueError(f"{spec} is not callable")
    return simulator


@dataclass
class SetReport:
    """What one generation run produced."""

    set_name: str
    directory: Path
    items: int
    bytes: int
    seconds: float

    @property
    def megabytes(self) -> float:
        return self.bytes / 1e6

    @property
    def seconds_per_item(self) -> float:
        return self.seconds / max(self.items, 1)

    def row(self) -> str:
        return (f"{self.set_name:<10} {self.items:>6} {self.megabytes:>10.1f} {self.seconds:>9.1f} "
                f"{self.seconds_per_item:>8.2f}  {self.directory}")


REPORT_HEADER = f"{'set':<10} {'items':>6} {'MB':>10} {'seconds':>9} {'s/item':>8}  directory"


def _fresh_directory(directory: Path) -> Path:
    """Create the set directory and remove the files of an earlier run."""
    directory.mkdir(parents=True, exist_ok=True)
    for path in list(directory.glob("*.npz")) + list(directory.glob("avatars/*.npz")) + \
            list(directory.glob(storage.INDEX_NAME)):
        path.unlink()
    return directory


def generate_frame_set(set_name: str, config: FrameSetConfig, data_dir: str | Path,
                       anny: AnnyBody | None = None, renderer: Renderer | None = None,
                       progress: bool = True) -> SetReport:
    """Generate the recon or seg set under data_dir/set_name (see the module docstring)."""
    if set_name not in FRAME_CHANNELS:
        raise ValueError(f"set must be one of {sorted(FRAME_CHANNELS)}, got {set_name!r}")
    config.validate()
    start = time.perf_counter()
    directory = _fresh_directory(Path(data_dir) / set_name)
    anny = AnnyBody() if anny is None else anny
    own_renderer = renderer is None
    renderer = Renderer() if own_renderer else renderer
    items = []
    try:
        for index in tqdm(range(config.subjects), desc=f"data {set_name}", unit="subject", disable=not progress):
            seed = item_seed(config.seed, set_name, index)
            subject = make_subject(seed, f"{set_name}-{index:05d}", config.subject, anny=anny)
            rng = np.random.default_rng([seed, 1])
            poses = sample_poses(rng, subject, config.poses)
            arrays = render_subject(renderer, subject, poses, config.views, config.resolution, rng,
                                    FRAME_CHANNELS[set_name])
            arrays["vertex_labels"] = subject.vertex_labels()
            arrays["part_counts"] = np.asarray(subject.part_counts, np.int32)
            if set_name == "recon":
                arrays["canonical_vertices"] = subject.canonical_vertices()
                arrays["faces"] = subject.merged_faces()
                arrays["phenotype"] = subject.avatar.shape_values.astype(np.float32)
            else:
                del arrays["posed_vertices"]
            name = f"subject_{index:05d}.npz"
            storage.write_npz(directory / name, arrays)
            items.append({"file": name, **subject.meta,
                          "poses": [{"source": pose.source, "frame": pose.frame} for pose in poses]})
    finally:
        if own_renderer:
            renderer.release()
    storage.write_index(directory, set_name, asdict(config), items)
    return SetReport(set_name, directory, len(items), storage.directory_bytes(directory),
                     time.perf_counter() - start)


def generate_dynamics(config: DynamicsConfig, data_dir: str | Path, anny: AnnyBody | None = None,
                      progress: bool = True) -> SetReport:
    """Generate the dynamics set under data_dir/dynamics (see the module docstring)."""
    config.validate()
    start = time.perf_counter()
    simulate = load_simulator(config.simulator) if config.simulator else None
    clips = list(config.clips) if config.clips is not None else list_clips()
    if not clips:
        raise ValueError("no motion clips to draw from")
    directory = _fresh_directory(Path(data_dir) / "dynamics")
    anny = AnnyBody() if anny is None else anny
    items = []
    for index in tqdm(range(config.sequences), desc="data dynamics", unit="sequence", disable=not progress):
        seed = item_seed(config.seed, "dynamics", index)
        rng = np.random.default_rng([seed, 1])
        garment_type = str(rng.choice(GARMENT_TYPES))
        subject = make_subject(seed, f"dynamics-{index:05d}", outfit=(garment_type,), anny=anny)
        cloth = sample_material(rng)
        garment = replace(subject.avatar.garments[0], material_preset=cloth.name, density=cloth.density,
                          lame_mu=cloth.lame_mu, lame_lambda=cloth.lame_lambda,
                          bending_stiffness=cloth.bending_stiffness, thickness=cloth.thickness)
        subject.avatar.garments = [garment]
        clip_name = str(rng.choice(clips))
        clip = load_clip(clip_name, target_rest_joints=tpose_joints(subject.avatar))
        count = min(config.frames, clip.frame_count)
        first = int(rng.integers(clip.frame_count - count + 1))
        params = [clip.params(frame) for frame in range(first, first + count)]
        poser = AvatarPoser(subject.avatar)
        body_vertices = np.stack([poser.pose(frame_params)[0] for frame_params in params]).astype(np.float32)
        arrays = {
            "body_faces": subject.avatar.body.faces.astype(np.int32),
            "body_rest_vertices": subject.avatar.body.vertices.astype(np.float32),
            "body_vertices": body_vertices,
            "garment_rest_vertices": garment.mesh.vertices.astype(np.float32),
            "garment_faces": garment.mesh.faces.astype(np.int32),
            "material": np.array([garment.density, garment.lame_mu, garment.lame_lambda,
                                  garment.bending_stiffness, garment.thickness], np.float32),
            "smplx_global_orient": clip.global_orient[first:first + count].astype(np.float32),
            "smplx_body_pose": clip.body_pose[first:first + count].astype(np.float32),
            "smplx_transl": clip.transl[first:first + count].astype(np.float32),
            "fps": np.float32(clip.fps),
        }
        if simulate is not None:
            simulated = np.asarray(simulate(subject.avatar, 0, params, body_vertices, clip.fps), np.float32)
            expected = (count, len(garment.mesh.vertices), 3)
            if simulated.shape != expected or not np.all(np.isfinite(simulated)):
                raise ValueError(f"simulator {config.simulator} returned {simulated.shape} "
                                 f"(finite: {np.all(np.isfinite(simulated))}), expected finite {expected}")
            arrays["garment_simulated"] = simulated
        name = f"sequence_{index:05d}.npz"
        avatar_path = save_avatar(subject.avatar, directory / "avatars" / name)
        storage.write_npz(directory / name, arrays)
        subject_meta = {key: value for key, value in subject.meta.items() if key != "materials"}
        items.append({"file": name, "avatar": str(avatar_path.relative_to(directory)), **subject_meta,
                      "material": {"preset": garment.material_preset, "density": garment.density,
                                   "lame_mu": garment.lame_mu, "lame_lambda": garment.lame_lambda,
                                   "bending_stiffness": garment.bending_stiffness,
                                   "thickness": garment.thickness},
                      "clip": clip_name, "first_frame": first, "frames": count,
                      "simulated": simulate is not None})
    storage.write_index(directory, "dynamics", asdict(config), items)
    return SetReport("dynamics", directory, len(items), storage.directory_bytes(directory),
                     time.perf_counter() - start)
