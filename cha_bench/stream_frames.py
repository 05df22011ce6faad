"""The animated demo the stream benchmarks code: bags/demo's motion on bags/demo_avatar.npz through
the dynamics runtime (cached as an .npz under the bench's output folder)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cha_bench.common import REPO_ROOT

FPS = 30.0


@dataclass
class DemoFrames:
    """The animated demo: avatar, SMPL-X params per frame, full-frame body (N, 3) and garments."""

    avatar: object
    params: list
    bodies: list[np.ndarray]
    garments: list[list[np.ndarray]]
    stamps_ns: list[int]


def demo_frames(solver: str = "network+global", bag: Path = REPO_ROOT / "bags/demo",
                avatar_path: Path = REPO_ROOT / "bags/demo_avatar.npz", cache: Path | None = None) -> DemoFrames:
    """The demo avatar animated through the bag's /recorded/body_params (the dynamics node's settings:
    camera frame, y down). With `cache` (an .npz) the frames are read from it when it exists, else
    computed and written to it."""
    from cha_core.avatar import load_avatar
    from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator
    from cha_core.dynamics.tiers import DeadlineConfig
    from cha_core.stream.codec import params_from_pose, pose_vector
    from cha_ros.bag import BagReader
    from cha_ros.conversions import body_params_from_msg, stamp_to_ns

    avatar = load_avatar(avatar_path)
    counts = np.cumsum([len(garment.mesh.vertices) for garment in avatar.garments])[:-1]
    if cache is not None and Path(cache).is_file():
        data = np.load(cache)
        params = [params_from_pose(rotations, transl) for rotations, transl in zip(data["rotations"], data["transl"])]
        return DemoFrames(avatar, params, list(data["bodies"]), [np.split(g, counts) for g in data["garments"]],
                          data["stamps_ns"].tolist())
    animator = GarmentAnimator(AnimatorConfig(solver=solver, up=(0.0, -1.0, 0.0),
                                              deadline=DeadlineConfig(enabled=False)))
    animator.set_avatar(avatar)
    messages = [BagReader.deserialize(type_name, raw)
                for _, type_name, _, raw in BagReader(bag).messages(["/recorded/body_params"])]
    frames = DemoFrames(avatar, [], [], [], [])
    for msg in tqdm(messages, desc=f"animating the demo ({solver})"):
        params = body_params_from_msg(msg)
        stamp = stamp_to_ns(msg.header.stamp)
        frame = animator.animate(params, stamp * 1e-9)
        frames.params.append(params)
        frames.bodies.append(frame.body)
        frames.garments.append(frame.garments)
        frames.stamps_ns.append(stamp)
    if cache is not None:
        poses = [pose_vector(params) for params in frames.params]
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, rotations=np.array([p[0] for p in poses]), transl=np.array([p[1] for p in poses]),
                 bodies=np.array(frames.bodies), garments=np.array([np.concatenate(g) for g in frames.garments]),
                 stamps_ns=np.array(frames.stamps_ns, np.int64))
    return frames


def demo_frames_cached(solver: str, out: Path, recompute: bool = False) -> DemoFrames:
    """demo_frames cached under out/demo_frames_<solver>.npz (animating takes 20 s to minutes)."""
    cache = out / f"demo_frames_{solver.replace('+', '_')}.npz"
    if recompute:
        cache.unlink(missing_ok=True)
    return demo_frames(solver, cache=cache)
