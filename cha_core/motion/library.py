"""The motion library: real clips retargeted to SMPL-X, and the `cha motion` command.

Clips: the CMU BVH files in cha_core/motion/data (gzip-compressed, names cmu_<subject>_<trial>;
source and terms in data/README.md) and the DeepMimic humanoid3d clips in the pybullet wheel (names deepmimic_<motion>).

    cha motion list      duration, frames at 30 fps and peak joint speed of every clip,
                         slowest first
    cha motion errors    retargeting error of every clip on the default anny body: joint
                         positions (mm, after one similarity fit per clip) and bone directions (deg)
"""
from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cha_core.motion.bvh import CMU_JOINT_MAP, load_bvh
from cha_core.motion.deepmimic import DEEPMIMIC_JOINT_MAP, load_deepmimic
from cha_core.motion.retarget import OUTPUT_FPS, JointMap, MotionClip, SourceMotion, retarget

CMU_DIRECTORY = Path(__file__).resolve().parent / "data"


def deepmimic_directory() -> Path:
    """pybullet_data/data/motions (where the humanoid3d_*.txt clips ship)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


@dataclass(frozen=True)
class ClipSource:
    """A clip file and the loader / joint map that read it."""

    name: str
    path: Path
    kind: str

    def load(self) -> tuple[SourceMotion, JointMap]:
        if self.kind == "cmu":
            return load_bvh(self.path, name=self.name), CMU_JOINT_MAP
        return load_deepmimic(self.path, name=self.name), DEEPMIMIC_JOINT_MAP


def clip_sources() -> dict[str, ClipSource]:
    """Every clip by name: the CMU clips shipped in the repo and the DeepMimic clips of the pybullet wheel."""
    sources: dict[str, ClipSource] = {}
    for path in sorted(CMU_DIRECTORY.glob("*.bvh.gz")):
        name = "cmu_" + path.name.removesuffix(".bvh.gz").removeprefix("scaled_")
        sources[name] = ClipSource(name, path, "cmu")
    for path in sorted(deepmimic_directory().glob("humanoid3d_*.txt")):
        name = "deepmimic_" + path.stem.removeprefix("humanoid3d_")
        sources[name] = ClipSource(name, path, "deepmimic")
    return sources


def list_clips() -> list[str]:
    """Names of all clips, sorted."""
    return sorted(clip_sources())


@functools.lru_cache(maxsize=1)
def anny_tpose_joints() -> np.ndarray:
    """(22, 3) SMPL-X joint positions of the default anny body at the zero SMPL-X pose (its T-pose)."""
    import torch

    from cha_core.body.anny_backend import AnnyBody
    from cha_core.body.smplx_adapter import smplx_joint_positions

    skeleton = AnnyBody().skeleton()
    zeros = torch.zeros(1, 22, 3, dtype=torch.float64)
    joints = smplx_joint_positions(skeleton, zeros[:, 0], zeros[:, 1:])
    return joints[0].numpy().copy()


def load_clip(name: str, fps: float = OUTPUT_FPS, target_rest_joints: np.ndarray | None = None) -> MotionClip:
    """Load and retarget one clip.

    Args:
        name: a name from list_clips().
        fps: output rate.
        target_rest_joints: (22, 3) T-pose joints of the body that plays the clip; None
            uses the default anny body's (anny_tpose_joints()).
    """
    sources = clip_sources()
    if name not in sources:
        raise KeyError(f"unknown clip {name!r}; known: {', '.join(sorted(sources))}")
    source, joint_map = sources[name].load()
    rest = anny_tpose_joints() if target_rest_joints is None else target_rest_joints
    return retarget(source, joint_map, fps=fps, target_rest_joints=rest)


@dataclass(frozen=True)
class ClipSummary:
    name: str
    duration_s: float
    frames: int
    peak_speed_m_s: float
    load_ms: float


def summarize_clips(fps: float = OUTPUT_FPS) -> list[ClipSummary]:
    """Summaries of all clips, slowest peak joint speed first (rest joints do not change speeds,
    so the canonical T-pose is used and anny is not loaded)."""
    from tqdm import tqdm

    summaries = []
    for name, clip_source in tqdm(sorted(clip_sources().items()), desc="clips", file=sys.stderr, leave=False):
        start = time.perf_counter()
        clip = retarget(*clip_source.load(), fps=fps)
        elapsed = (time.perf_counter() - start) * 1000.0
        summaries.append(ClipSummary(name, clip.duration, clip.frame_count, clip.peak_joint_speed(), elapsed))
    return sorted(summaries, key=lambda summary: summary.peak_speed_m_s)


def anny_joint_positions(clip: MotionClip) -> np.ndarray:
    """(T, 22, 3) SMPL-X joints of the default anny body playing the clip."""
    import torch

    from cha_core.body.smplx_adapter import smplx_joint_positions

    skeleton = _default_skeleton()
    return smplx_joint_positions(skeleton, torch.as_tensor(clip.global_orient), torch.as_tensor(clip.body_pose),
                                 transl=torch.as_tensor(clip.transl)).numpy()


@functools.lru_cache(maxsize=1)
def _default_skeleton():
    from cha_core.body.anny_backend import AnnyBody

    return AnnyBody().skeleton()
