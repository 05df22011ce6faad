"""`cha bench viewer`: the rerun viewer of a session as a user sees it, and what recording costs.

A session bag (default bags/demo: camera images, camera_info, recorded body parameters and the
ground-truth avatar with its frames; or a `cha demo` session such as out/session) goes through the
rerun bridge's scene (cha_ros.rerun_scene, what the rerun_bridge node logs) into .rrd files, one
per image setting. Prints the .rrd MB per minute of session per setting, and the bag MB per minute
with raw and with JPEG images (the bag rewritten as the recorder's `images` modes record it), and
writes a headless viewer screenshot of the default setting's recording (xvfb-run + rerun with the
Vulkan renderer; skipped with a note where xvfb-run is missing). A live graph at 30 Hz logs
more avatar frames than bags/demo holds (6 per second): the table projects the default setting's
MB per minute at 30 Hz from the logged mesh and image sizes.

    cha bench viewer [--bag out/session] [--video ../shared/data/real_video/female-3-casual.mp4] [--out out/bench]
    -> out/bench/viewer/<setting>.rrd, out/bench/viewer.png
"""
from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import rerun as rr
from rclpy.serialization import serialize_message
from tqdm import tqdm

from cha_bench.common import REPO_ROOT, SHARED_DATA, Column, format_table, missing_data
from cha_bench.real import read_video
from cha_ros.bag import BagReader, BagWriter
from cha_ros.bag_player import decoded_image_topics
from cha_ros.conversions import array_to_image, ns_to_stamp
from cha_ros.image_codec import (COMPRESSED_SUFFIX, COMPRESSED_TYPE, RAW_TYPE, compress_image, decompress_image,
                                 encode_jpeg)
from cha_ros.recorder import JPEG_QUALITY
from cha_ros.rerun_scene import RerunScene, SceneSettings, downscale

SCENE_TOPICS = {
    "/camera/image_raw": "image", "/camera/camera_info": "camera_info",
    "/body_params": "body_params", "/recorded/body_params": "body_params",
    "/avatar": "avatar", "/gt/avatar": "avatar", "/preview_avatar": "preview_avatar",
    "/avatar_frame": "avatar_frame", "/gt/avatar_frame": "avatar_frame",
    "/keyframes": "keyframes", "/labelled_mesh": "labelled_mesh", "/diagnostics": "diagnostics"}
"""Session topic -> RerunScene method (bags/demo names the avatar and its frames /gt/...)."""
WINDOW = "1280x800"
SCREEN = "2560x1600"  # the viewer renders at twice the window size under Xvfb
LIVE_HZ = 30.0
REAL_VIDEO = SHARED_DATA / "real_video" / "female-3-casual.mp4"


SETTINGS = {"default": SceneSettings(), "q90_every_image": SceneSettings(jpeg_quality=90, image_rate_hz=0.0),
            "full_meshes": SceneSettings(mesh_max_vertices=0), "no_images": SceneSettings(log_images=False)}
"""The rerun_bridge's image and mesh settings compared (default: the node's defaults)."""


def describe(settings: SceneSettings) -> str:
    images = (f"JPEG q{settings.jpeg_quality} " + (f"{settings.image_rate_hz:g} Hz" if settings.image_rate_hz
                                                   else "every image")) if settings.log_images else "no images"
    meshes = f"{settings.mesh_max_vertices} vertices" if settings.mesh_max_vertices else "full meshes"
    return f"{images}, {meshes} {settings.mesh_rate_hz:g} Hz" if settings.mesh_rate_hz else f"{images}, {meshes}"


def session_messages(bag: Path):
    """(topic, log time ns, message) of the bag's topics the viewer shows, in log-time order;
    compressed camera images come decoded, under the raw topic."""
    reader = BagReader(bag)
    decoded = decoded_image_topics(reader.topics())
    wanted = [topic for topic in reader.topics() if topic in SCENE_TOPICS or topic in decoded]
    for topic, type_name, log_time_ns, raw in reader.messages(wanted):
        msg = BagReader.deserialize(type_name, raw)
        if topic in decoded:
            topic, msg = decoded[topic], decompress_image(msg)
        yield topic, log_time_ns, msg


def session_minutes(bag: Path) -> float:
    times = [log_time_ns for _, _, log_time_ns, _ in BagReader(bag).messages()]
    return (max(times) - min(times)) / 60e9 if times else 0.0


def write_rrd(bag: Path, settings: SceneSettings, output: Path) -> tuple[int, int, int]:
    """The bag through RerunScene into output; (bytes, meshes, images) logged."""
    recording = rr.RecordingStream("cha_bench_viewer")
    output.parent.mkdir(parents=True, exist_ok=True)
    recording.save(str(output))
    scene = RerunScene(recording, settings)
    for topic, _, msg in tqdm(list(session_messages(bag)), desc=f"rrd {output.stem}", leave=False):
        getattr(scene, SCENE_TOPICS[topic])(msg)
    recording.flush()
    recording.disconnect()
    return output.stat().st_size, scene.logged_meshes, scene.logged_images


def rewrite_bag(bag: Path, output: Path, images: str, only_images: bool = False) -> int:
    """The bag rewritten with its camera images as the recorder's `images` mode records them (only_images:
    nothing else); bytes."""
    reader = BagReader(bag)
    shutil.rmtree(output, ignore_errors=True)
    topics = {}
    for topic, (type_name, qos) in reader.topics().items():
        base = topic[:-len(COMPRESSED_SUFFIX)] if type_name == COMPRESSED_TYPE else topic
        if type_name in (RAW_TYPE, COMPRESSED_TYPE):
            if images != "raw":
                topics[base + COMPRESSED_SUFFIX] = (COMPRESSED_TYPE, qos)
            if images != "compressed":
                topics[base] = (RAW_TYPE, qos)
        elif not only_images:
            topics[topic] = (type_name, qos)
    with BagWriter(output, topics) as writer:
        for topic, type_name, log_time_ns, raw in tqdm(reader.messages(), desc=f"bag {images}", leave=False):
            if type_name not in (RAW_TYPE, COMPRESSED_TYPE):
                if not only_images:
                    writer.write(topic, raw, log_time_ns)
                continue
            msg = BagReader.deserialize(type_name, raw)
            image = decompress_image(msg) if type_name == COMPRESSED_TYPE else msg
            base = topic[:-len(COMPRESSED_SUFFIX)] if type_name == COMPRESSED_TYPE else topic
            if images != "raw":
                writer.write(base + COMPRESSED_SUFFIX, serialize_message(compress_image(image, JPEG_QUALITY)),
                             log_time_ns)
            if images != "compressed":
                writer.write(base, serialize_message(image), log_time_ns)
    return sum(path.stat().st_size for path in output.iterdir())



def write_camera_bag(frames: list, output: Path) -> Path:
    """A camera-only bag of frames at LIVE_HZ (raw sensor_msgs/Image)."""
    shutil.rmtree(output, ignore_errors=True)
    with BagWriter(output, {"/camera/image_raw": (RAW_TYPE, "default")}) as writer:
        for index, pixels in enumerate(frames):
            stamp_ns = int(1e9 + index * 1e9 / LIVE_HZ)
            writer.write_message("/camera/image_raw", array_to_image(pixels, ns_to_stamp(stamp_ns)), stamp_ns)
    return output


def screenshot(rrd: Path, png: Path) -> str:
    """Headless screenshot of the viewer opened on rrd; a note of what happened."""
    xvfb = shutil.which("xvfb-run")
    rerun = Path(sys.executable).with_name("rerun")
    if xvfb is None:
        return "screenshot skipped: xvfb-run not found (apt-get install xvfb xauth mesa-vulkan-drivers)"
    png.unlink(missing_ok=True)
    viewer = shlex.join([str(rerun), str(rrd), "--screenshot-to", str(png), "--window-size", WINDOW,
                         "--renderer", "vulkan"])
    # Xvfb starts the pointer mid-screen, over the camera view, where it hovers a tooltip into the
    # picture: xdotool (where installed) parks it in a corner first.
    park = "xdotool mousemove 2550 1590; " if shutil.which("xdotool") else ""
    command = [xvfb, "-a", "-s", f"-screen 0 {SCREEN}x24", "sh", "-c", park + viewer]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=180, start_new_session=True)
    except subprocess.TimeoutExpired:
        return "screenshot failed: the viewer did not finish within 180 s"
    if not png.is_file():
        return f"screenshot failed (exit {result.returncode}): {result.stderr[-500:]}"
    return f"screenshot: {png}"


def rrd_rows(bag: Path, folder: Path, minutes: float, real_frames: list) -> list[dict]:
    """Table rows: the .rrd of each setting, and the default's MB per minute projected for a live graph
    at 30 Hz input (meshes and images at its rate limits; image sizes of the bag and of real_frames)."""
    rows, sizes = [], {}
    for name, settings in SETTINGS.items():
        size, meshes, images = write_rrd(bag, settings, folder / f"{name}.rrd")
        sizes[name] = (size, meshes, images)
        rows.append(dict(what=f"rrd {name}", detail=describe(settings), meshes=meshes, images=images, mb=size / 1e6,
                         mb_per_min=size / 1e6 / minutes))
    defaults = SETTINGS["default"]
    (default_size, meshes, images), (mesh_only_size, _, _) = sizes["default"], sizes["no_images"]
    mesh_bytes = mesh_only_size / max(meshes, 1)
    image_sources = [("bag images", (default_size - mesh_only_size) / max(images, 1))]
    if real_frames:
        image_sources.append(("real video", sum(len(encode_jpeg(downscale(pixels, defaults.image_max_side),
                                                                defaults.jpeg_quality))
                                                for pixels in real_frames) / len(real_frames)))
    for source, image_bytes in image_sources:
        rows.append(dict(what=f"rrd default, live 30 Hz, {source}", detail=(
            f"{defaults.mesh_rate_hz:g} meshes/s x {mesh_bytes / 1e3:.0f} kB + {defaults.image_rate_hz:g} images/s x "
            f"{image_bytes / 1e3:.1f} kB"), mb_per_min=60.0 * (min(LIVE_HZ, defaults.mesh_rate_hz) * mesh_bytes +
                                                           min(LIVE_HZ, defaults.image_rate_hz) * image_bytes) / 1e6))
    return rows


def bag_rows(bag: Path, folder: Path, minutes: float, real_frames: list) -> list[dict]:
    """Table rows: the bag recorded with raw or JPEG images (all topics, camera images only), and a
    camera-only bag of real_frames at 30 Hz."""
    rows = []
    for only_images in (False, True):
        for images in ("raw", "compressed"):
            size = rewrite_bag(bag, folder / f"bag_{images}{'_images' if only_images else ''}", images, only_images)
            rows.append(dict(what=f"bag {'camera images only' if only_images else 'all topics'}, images={images}",
                             detail=f"JPEG q{JPEG_QUALITY}" if images == "compressed" else "sensor_msgs/Image (zstd chunks)",
                             mb=size / 1e6, mb_per_min=size / 1e6 / minutes))
    if real_frames:
        raw_bag = write_camera_bag(real_frames, folder / "video_raw")
        video_minutes = len(real_frames) / LIVE_HZ / 60.0
        for images in ("raw", "compressed"):
            size = rewrite_bag(raw_bag, folder / f"video_{images}_rewritten", images)
            rows.append(dict(what=f"bag real video 30 Hz, images={images}", detail=f"{len(real_frames)} frames "
                             f"{real_frames[0].shape[1]}x{real_frames[0].shape[0]}", mb=size / 1e6,
                             mb_per_min=size / 1e6 / video_minutes))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench viewer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", type=Path, default=REPO_ROOT / "bags/demo", help="session bag (default bags/demo)")
    parser.add_argument("--video", type=Path, default=REAL_VIDEO,
                        help="real camera video whose JPEG sizes the live projection uses (optional data)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench", help="output folder")
    args = parser.parse_args(argv)
    minutes = session_minutes(args.bag)
    if minutes <= 0:
        print(f"{args.bag}: no messages", file=sys.stderr)
        return 1
    folder = args.out / "viewer"
    real_frames = read_video(args.video) if args.video.is_file() else []
    rows = rrd_rows(args.bag, folder, minutes, real_frames) + bag_rows(args.bag, folder, minutes, real_frames)
    print(format_table([Column("recording", "what", align="<"), Column("setting", "detail", align="<"),
                        Column("meshes", "meshes", "d"), Column("images", "images", "d"),
                        Column("MB", "mb", ".2f"), Column("MB/min", "mb_per_min", ".1f")], rows,
                       title=f"{args.bag}: {minutes * 60:.1f} s of session (MB/min = MB / session minutes; "
                             f"live 30 Hz: projected from the logged sizes)"))
    if not real_frames:
        print(missing_data(args.video, "live projection and bag size with real camera images"))
    print(screenshot(folder / "default.rrd", args.out / "viewer.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
