"""cha_ros.recorder: QoS choice, JPEG camera images, and a recorder killed with SIGKILL leaves a readable bag."""
from __future__ import annotations

import io
import os
import signal
import time
from pathlib import Path

import yaml
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from cha_ros.bag import MCAP_MAGIC, BagReader, BagWriter
from cha_ros.launcher import ProcessGraph, build_specs, graph_environment
from cha_ros.node_tools import LATCHED, RELIABLE_QUEUE, SENSOR_STREAM
from cha_ros.recorder import cli_arguments, recording_qos

REPO = Path(__file__).resolve().parent.parent


def test_recording_qos_matches_every_publisher():
    qos, kind = recording_qos([RELIABLE_QUEUE, LATCHED])
    assert kind == "latched" and qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.depth == 100
    qos, kind = recording_qos([SENSOR_STREAM, RELIABLE_QUEUE])
    assert kind == "default" and qos.reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos.durability == DurabilityPolicy.VOLATILE
    assert recording_qos([QoSProfile(depth=1)])[1] == "default"


def test_cli_arguments_become_parameters():
    assert cli_arguments(["bags/x", "--topics", "/a", "/b", "--max-duration", "3"]) == [
        "bags/x", "--topics", "/a", "/b", "--max-duration", "3",
        "--ros-args", "-p", "output:=bags/x", "-p", "topics:=[/a,/b]", "-p", "max_duration_s:=3.0"]


def _metadata_count(bag: Path) -> int:
    path = bag / "metadata.yaml"
    if not path.exists():
        return 0
    return yaml.safe_load(path.read_text())["rosbag2_bagfile_information"]["message_count"]


def test_sigkilled_recorder_leaves_bag_readable_to_last_chunk(tmp_path, ros_env):
    source = tmp_path / "source"
    with BagWriter(source, {"/echo": ("std_msgs/msg/String", "default")}) as writer:
        for index in range(20):
            writer.write_message("/echo", String(data=f"e{index}"), index * 50_000_000)
    recorded = tmp_path / "recorded"
    graph = yaml.safe_load((REPO / "config" / "graph_test_echo.yaml").read_text())
    graph["nodes"][0]["params"]["wait_for_subscribers"] = ["/echo"]
    # Wall-clock log times: with sim time every loop of the player would restart the clock.
    specs = build_specs(graph, bag=str(source), overrides=[
        "bag_player.loop=true", f"recorder.output={recorded}", "recorder.use_sim_time=false"])
    runner = ProcessGraph(specs, env=graph_environment(ros_env), output=io.StringIO(), colour=False)
    runner.start()
    try:
        deadline = time.monotonic() + 30
        while _metadata_count(recorded) < 25 and time.monotonic() < deadline:
            time.sleep(0.1)
        flushed = _metadata_count(recorded)
        assert flushed >= 25, runner.output.getvalue()[-3000:]
        recorder = runner.processes["recorder"]
        os.killpg(recorder.pid, signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        runner.stop()
    assert recorder.returncode == -signal.SIGKILL
    mcap = recorded / "recorded_0.mcap"
    assert not mcap.read_bytes().endswith(MCAP_MAGIC)  # no footer: the file really is truncated
    reader = BagReader(recorded)
    assert reader.topics()["/echo"] == ("std_msgs/msg/String", "default")
    texts = [BagReader.deserialize(t, raw).data for _, t, _, raw in reader.messages()]
    assert len(texts) >= flushed
    # The looping player repeats e0..e19: every recorded message is the next one of that cycle.
    assert texts == [f"e{index % 20}" for index in range(len(texts))]


def _gradient_image(stamp_ns: int):
    """A smooth 96x128 colour gradient (what JPEG keeps well), stamped."""
    import numpy as np

    from cha_ros.conversions import array_to_image, ns_to_stamp

    rows, cols = np.mgrid[0:96, 0:128]
    pixels = np.stack([rows * 2, cols * 2, np.full_like(rows, 90)], axis=-1).astype(np.uint8)
    return pixels, array_to_image(pixels, ns_to_stamp(stamp_ns))


def _record_images(rclpy_context, executor, output: Path, images: str, count: int = 3) -> None:
    from helpers import spin_until
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from cha_ros.recorder import Recorder

    recorder = Recorder(context=rclpy_context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("images", value=images),
        Parameter("topics", value=["/camera/image_raw"])])
    executor.add_node(recorder)
    probe = Node("probe", context=rclpy_context)
    executor.add_node(probe)
    publisher = probe.create_publisher(Image, "/camera/image_raw", RELIABLE_QUEUE)
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)
    for index in range(count):
        publisher.publish(_gradient_image(1_000_000_000 + index * 100_000_000)[1])
    assert spin_until(executor, lambda: recorder.bag.message_count >= count * (2 if images == "both" else 1))
    executor.remove_node(recorder)
    recorder.destroy_node()


def test_recorder_writes_jpeg_images_that_decode_to_the_image(rclpy_context, executor, tmp_path):
    import numpy as np

    from cha_ros.conversions import stamp_to_ns
    from cha_ros.image_codec import decode_jpeg

    _record_images(rclpy_context, executor, tmp_path / "compressed", "compressed")
    reader = BagReader(tmp_path / "compressed")
    assert reader.topics() == {"/camera/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", "default")}
    messages = [BagReader.deserialize(t, raw) for _, t, _, raw in reader.messages()]
    assert [stamp_to_ns(m.header.stamp) for m in messages] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    pixels = _gradient_image(0)[0]
    for msg in messages:
        decoded = decode_jpeg(msg.data)
        assert decoded.shape == pixels.shape and msg.format.endswith("jpeg compressed bgr8")
        error = np.abs(decoded.astype(int) - pixels)
        assert error.mean() < 1.5 and error.max() <= 12  # JPEG at quality 90 on a smooth image
        assert len(msg.data) < pixels.nbytes / 5


def test_recorder_images_both_keeps_raw_beside_compressed(rclpy_context, executor, tmp_path):
    _record_images(rclpy_context, executor, tmp_path / "both", "both", count=2)
    reader = BagReader(tmp_path / "both")
    assert reader.topics() == {"/camera/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", "default"),
                               "/camera/image_raw": ("sensor_msgs/msg/Image", "default")}
    assert reader.message_counts() == {"/camera/image_raw/compressed": 2, "/camera/image_raw": 2}


def test_images_mode_is_a_cli_option():
    assert cli_arguments(["bags/x", "--images", "raw"])[-2:] == ["-p", "images:=raw"]
