"""`cha bench viewer`: the rerun viewer of a session as a user sees it, and what recording costs.

A session bag (default bags/demo: camera images, camera_info, recorded body parameters and the
ground-truth avatar with its frames; or a `cha demo` session such as out/session) goes through the
rerun bridge's scene (cha_ros.rerun_scene, what the rerun_bridge node logs) into .rrd files, one
per image setting. Prints the .rrd MB per minute of session per setting, and the bag MB per minute
with raw and with JPEG images (the bag rewritten as the recorder's `images` modes record it), and
writes a headless viewer screenshot of the default setting's recording (xvfb-run + rerun with the
Vulkan renderer; skipped with a note where xvfb-run is missing):

    cha bench viewer [--bag out/session] [--out out/bench]
    -> out/bench/viewer/<setting>.rrd, out/bench/viewer.png
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from cha_bench.common import REPO_ROOT, Column, format_table

SCENE_TOPICS = {
    "/camera/image_raw": "image", "/camera/camera_info": "camera_info",
    "/body_params": "body_params", "/recorded/body_params": "body_params",
    "/avatar": "avatar", "/gt/avatar": "avatar", "/preview_avatar": "preview_avatar",
    "/avatar_frame": "avatar_frame", "/gt/avatar_frame": "avatar_frame",
    "/keyframes": "keyframes", "/labelled_mesh": "labelled_mesh", "/diagnostics": "diagnostics"}
"""Session topic -> RerunScene method (bags/demo names the avatar and its frames /gt/...)."""
SCREEN = "1280x800"


@dataclass(frozen=True)
class Setting:
    name: str
    jpeg_quality: int
    image_rate_hz: float
    log_images: bool = True


SETTINGS = (Setting("default", 75, 10.0), Setting("q90_every_image", 90, 0.0), Setting("no_images", 75, 10.0, False))


def session_messages(bag: Path):
    """(topic, log time ns, message) of the bag's topics the viewer shows, in log-time order;
    compressed camera images come decoded, under the raw topic."""
    from cha_ros.bag import BagReader
    from cha_ros.bag_player import decoded_image_topics
    from cha_ros.image_codec import decompress_image

    reader = BagReader(bag)
    decoded = decoded_image_topics(reader.topics())
    wanted = [topic for topic in reader.topics() if topic in SCENE_TOPICS or topic in decoded]
    for topic, type_name, log_time_ns, raw in reader.messages(wanted):
        msg = BagReader.deserialize(type_name, raw)
        if topic in decoded:
            topic, msg = decoded[topic], decompress_image(msg)
        yield topic, log_time_ns, msg


def session_minutes(bag: Path) -> float:
    from cha_ros.bag import BagReader

    times = [log_time_ns for _, _, log_time_ns, _ in BagReader(bag).messages()]
    return (max(times) - min(times)) / 60e9 if times else 0.0


def write_rrd(bag: Path, setting: Setting, output: Path) -> tuple[int, int, int]:
    """The bag through RerunScene into output; (bytes, avatar frames, images) logged."""
    import rerun as rr

    from cha_ros.rerun_scene import RerunScene, SceneSettings

    recording = rr.RecordingStream("cha_bench_viewer")
    output.parent.mkdir(parents=True, exist_ok=True)
    recording.save(str(output))
    scene = RerunScene(recording, SceneSettings(log_images=setting.log_images, jpeg_quality=setting.jpeg_quality,
                                                image_rate_hz=setting.image_rate_hz))
    for topic, _, msg in tqdm(list(session_messages(bag)), desc=f"rrd {setting.name}", leave=False):
        getattr(scene, SCENE_TOPICS[topic])(msg)
    recording.flush()
    recording.disconnect()
    return output.stat().st_size, scene.logged_frames, scene.logged_images


def rewrite_bag(bag: Path, output: Path, images: str, jpeg_quality: int = 90) -> int:
    """The bag rewritten with its camera images as the recorder's `images` mode records them; bytes."""
    from rclpy.serialization import serialize_message

    from cha_ros.bag import BagReader, BagWriter
    from cha_ros.image_codec import COMPRESSED_SUFFIX, COMPRESSED_TYPE, RAW_TYPE, compress_image, decompress_image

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
        else:
            topics[topic] = (type_name, qos)
    with BagWriter(output, topics) as writer:
        for topic, type_name, log_time_ns, raw in tqdm(reader.messages(), desc=f"bag {images}", leave=False):
            if type_name not in (RAW_TYPE, COMPRESSED_TYPE):
                writer.write(topic, raw, log_time_ns)
                continue
            msg = BagReader.deserialize(type_name, raw)
            image = decompress_image(msg) if type_name == COMPRESSED_TYPE else msg
            base = topic[:-len(COMPRESSED_SUFFIX)] if type_name == COMPRESSED_TYPE else topic
            if images != "raw":
                writer.write(base + COMPRESSED_SUFFIX, serialize_message(compress_image(image, jpeg_quality)),
                             log_time_ns)
            if images != "compressed":
                writer.write(base, serialize_message(image), log_time_ns)
    return sum(path.stat().st_size for path in output.iterdir())


def screenshot(rrd: Path, png: Path) -> str:
    """Headless screenshot of the viewer opened on rrd; a note of what happened."""
    xvfb = shutil.which("xvfb-run")
    rerun = Path(sys.executable).with_name("rerun")
    if xvfb is None:
        return "screenshot skipped: xvfb-run not found (apt-get install xvfb xauth mesa-vulkan-drivers)"
    png.unlink(missing_ok=True)
    command = [xvfb, "-a", "-s", f"-screen 0 {SCREEN}x24", str(rerun), str(rrd), "--screenshot-to", str(png),
               "--window-size", SCREEN, "--renderer", "vulkan"]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=180, start_new_session=True)
    except subprocess.TimeoutExpired:
        return "screenshot failed: the viewer did not finish within 180 s"
    if not png.is_file():
        return f"screenshot failed (exit {result.returncode}): {result.stderr[-500:]}"
    return f"screenshot: {png}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench viewer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", type=Path, default=REPO_ROOT / "bags/demo", help="session bag (default bags/demo)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out/bench", help="output folder")
    args = parser.parse_args(argv)
    minutes = session_minutes(args.bag)
    if minutes <= 0:
        print(f"{args.bag}: no messages", file=sys.stderr)
        return 1
    folder = args.out / "viewer"
    rows = []
    for setting in SETTINGS:
        size, frames, images = write_rrd(args.bag, setting, folder / f"{setting.name}.rrd")
        rows.append(dict(what=f"rrd {setting.name}", detail=(
            f"JPEG q{setting.jpeg_quality}, {'every image' if not setting.image_rate_hz else f'{setting.image_rate_hz:g} Hz'}"
            if setting.log_images else "meshes, timings, text only"),
            frames=frames, images=images, mb=size / 1e6, mb_per_min=size / 1e6 / minutes))
    for images in ("raw", "compressed"):
        size = rewrite_bag(args.bag, folder / f"bag_{images}", images)
        rows.append(dict(what=f"bag images={images}", detail="JPEG q90" if images == "compressed" else "sensor_msgs/Image",
                         frames=None, images=None, mb=size / 1e6, mb_per_min=size / 1e6 / minutes))
    print(format_table([Column("recording", "what", align="<"), Column("setting", "detail", align="<"),
                        Column("avatar frames", "frames", "d"), Column("images", "images", "d"),
                        Column("MB", "mb", ".2f"), Column("MB/min", "mb_per_min", ".1f")], rows,
                       title=f"{args.bag}: {minutes * 60:.1f} s of session (MB/min = MB / session minutes)"))
    print(screenshot(folder / f"{SETTINGS[0].name}.rrd", args.out / "viewer.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
