"""`cha data demo`: regenerate the embedded default, bags/demo (+ bags/demo_avatar.npz).

Topics in the bag (all stamps = capture time of the frame, camera optical frame "camera"):
  /camera/image_raw        sensor_msgs/Image rgb8 rendered frames
  /camera/camera_info      sensor_msgs/CameraInfo of the fixed pinhole camera
  /recorded/body_params    cha_msgs/BodyParams ground truth (SMPL-X layout, camera frame)
  /gt/avatar               cha_msgs/AvatarModel of the rendered subject (latched)
  /gt/avatar_frame         cha_msgs/AvatarFrame ground-truth posed meshes (camera frame),
                           every DemoConfig.ground_truth_every-th frame
The avatar file is the same subject, for the avatar store until the reconstruction
stages build avatars from the images.
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cha_core.data.demo_scene import DemoConfig, build_subject, demo_sequence, scene_meshes, to_camera_frame

START_NS = 1_767_225_600 * 1_000_000_000  # 2026-01-01T00:00:00Z: fixed, so regeneration gives the same messages
DEFAULT_BAG = Path("bags/demo")
DEFAULT_AVATAR = Path("bags/demo_avatar.npz")


def write_demo_bag(bag_path: Path, avatar_path: Path, config: DemoConfig) -> dict:
    """Render the demo and write the bag and avatar file; returns sizes and timings.

    Runs torch on one thread: float32 sums round differently with other thread counts, which
    would move silhouette pixels between regenerations.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _write_demo_bag(bag_path, avatar_path, config)
    finally:
        torch.set_num_threads(threads)


def _write_demo_bag(bag_path: Path, avatar_path: Path, config: DemoConfig) -> dict:
    from cha_core.avatar import save_avatar
    from cha_core.drive.poser import AvatarPoser
    from cha_core.render import AppearanceSampler, Renderer
    from cha_ros import conversions
    from cha_ros.bag import BagWriter
    from cha_msgs.msg import BodyParams

    started = time.perf_counter()
    avatar = build_subject(config)
    sequence = demo_sequence(config, avatar)
    camera = sequence.camera
    appearance = AppearanceSampler(seed=config.seed).sample()
    poser = AvatarPoser(avatar)
    save_avatar(avatar, avatar_path)

    if bag_path.exists():
        shutil.rmtree(bag_path)
    frame_ns = int(round(1e9 / config.fps))
    render_ms = []
    with Renderer() as renderer, BagWriter(bag_path, flush_interval_s=1e9) as bag:
        bag.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        bag.add_topic("/camera/camera_info", "sensor_msgs/msg/CameraInfo")
        bag.add_topic("/recorded/body_params", "cha_msgs/msg/BodyParams")
        bag.add_topic("/gt/avatar", "cha_msgs/msg/AvatarModel", qos="latched")
        bag.add_topic("/gt/avatar_frame", "cha_msgs/msg/AvatarFrame")
        bag.write_message("/gt/avatar", conversions.avatar_to_msg(avatar, conversions.ns_to_stamp(START_NS)),
                          START_NS)
        for index, world_params in enumerate(tqdm(sequence.params, desc="rendering demo", unit="frame")):
            stamp_ns = START_NS + index * frame_ns
            stamp = conversions.ns_to_stamp(stamp_ns)
            body, garments = poser.pose(world_params)
            tic = time.perf_counter()
            rgb = renderer.render(scene_meshes(avatar, body, garments), camera, appearance,
                                  channels=("rgb",)).rgb
            render_ms.append((time.perf_counter() - tic) * 1e3)
            bag.write_message("/camera/image_raw", conversions.array_to_image(rgb, stamp, "camera"), stamp_ns)
            info = conversions.camera_info_to_msg(camera.width, camera.height, camera.intrinsics, stamp)
            bag.write_message("/camera/camera_info", info, stamp_ns)
            params = conversions.body_params_to_msg(
                to_camera_frame(world_params, camera), stamp, "camera",
                camera_model=BodyParams.CAMERA_PINHOLE, intrinsics=camera.intrinsics)
            bag.write_message("/recorded/body_params", params, stamp_ns)
            if index % config.ground_truth_every == 0:
                frame = conversions.avatar_frame_to_msg(
                    avatar, index, camera.to_camera(body).astype(np.float32),
                    [camera.to_camera(g).astype(np.float32) for g in garments],
                    ["ground_truth"], [0.0], stamp, "camera", effects=[sequence.phases[index]])
                bag.write_message("/gt/avatar_frame", frame, stamp_ns)
    sizes = {path.name: path.stat().st_size for path in bag_path.iterdir()}
    return {"frames": len(sequence.params), "seconds": time.perf_counter() - started,
            "render_ms_mean": float(np.mean(render_ms)), "bag_bytes": sum(sizes.values()),
            "avatar_bytes": avatar_path.stat().st_size}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha data demo", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_BAG, help="bag directory to (re)write")
    parser.add_argument("--avatar", type=Path, default=DEFAULT_AVATAR, help="avatar file to (re)write")
    parser.add_argument("--seed", type=int, default=DemoConfig.seed)
    args = parser.parse_args(argv)
    report = write_demo_bag(args.out, args.avatar, DemoConfig(seed=args.seed))
    print(f"{args.out}: {report['frames']} frames, {report['bag_bytes'] / 1e6:.1f} MB; "
          f"{args.avatar}: {report['avatar_bytes'] / 1e6:.1f} MB; render {report['render_ms_mean']:.1f} ms/frame; "
          f"{report['seconds']:.1f} s in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
