"""cha_ros.bag: rosbag2 MCAP directories written and read without rosbag2."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cha_core.avatar import MeshData
from cha_ros.bag import BagReader, BagWriter
from cha_ros.bag_player import PlaybackSchedule, cli_arguments
from cha_ros.conversions import array_to_image, image_to_array, mesh_from_msg, mesh_to_msg, ns_to_stamp

SHARE = Path(sys.prefix) / "share"
FRAME_NS = 33_333_333


def make_mesh(vertex_count: int, seed: int) -> MeshData:
    rng = np.random.default_rng(seed)
    vertices = rng.normal(size=(vertex_count, 3)).astype(np.float32)
    faces = rng.integers(0, vertex_count, size=(2 * vertex_count, 3)).astype(np.uint32)
    return MeshData(vertices=vertices, faces=faces)


def frame_image(index: int, size: int = 64) -> np.ndarray:
    ramp = np.add.outer(np.arange(size), np.arange(size)).astype(np.uint16)
    return np.stack([(ramp + index) % 256, ramp % 256, np.full_like(ramp, index % 256)], -1).astype(np.uint8)


def write_sample_bag(path: Path, frames: int = 10, **writer_options) -> BagWriter:
    writer = BagWriter(path, {"/camera/image": ("sensor_msgs/Image", "default")}, **writer_options)
    writer.add_topic("/avatar/mesh", "cha_msgs/msg/TriangleMesh", "latched")
    writer.write_message("/avatar/mesh", mesh_to_msg(make_mesh(50, 0)), 5)
    for index in range(frames):
        stamp = ns_to_stamp(index * FRAME_NS)
        writer.write_message("/camera/image", array_to_image(frame_image(index), stamp=stamp), 10 + index * FRAME_NS)
    writer.close()
    return writer


def test_roundtrip_custom_and_standard_types(tmp_path):
    bag = tmp_path / "run"
    write_sample_bag(bag)
    assert (bag / "metadata.yaml").exists() and (bag / "run_0.mcap").exists()
    reader = BagReader(bag)
    assert reader.topics() == {"/camera/image": ("sensor_msgs/msg/Image", "default"),
                               "/avatar/mesh": ("cha_msgs/msg/TriangleMesh", "latched")}
    messages = list(reader.messages())
    assert [m[2] for m in messages] == [5] + [10 + i * FRAME_NS for i in range(10)]
    mesh = mesh_from_msg(BagReader.deserialize(messages[0][1], messages[0][3]))
    np.testing.assert_array_equal(mesh.vertices, make_mesh(50, 0).vertices)
    np.testing.assert_array_equal(mesh.faces, make_mesh(50, 0).faces)
    for index, (topic, type_name, _, raw) in enumerate(messages[1:]):
        assert topic == "/camera/image"
        np.testing.assert_array_equal(image_to_array(BagReader.deserialize(type_name, raw)), frame_image(index))
    only_images = list(reader.messages(["/camera/image"]))
    assert len(only_images) == 10


def test_metadata_has_type_hashes_qos_and_counts(tmp_path):
    write_sample_bag(tmp_path / "run")
    info = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["run_0.mcap"] and info["message_count"] == 11
    topics = {entry["topic_metadata"]["name"]: entry for entry in info["topics_with_message_count"]}
    for name, type_name, count, durability in (("/camera/image", "sensor_msgs/msg/Image", 10, "volatile"),
                                                ("/avatar/mesh", "cha_msgs/msg/TriangleMesh", 1, "transient_local")):
        meta = topics[name]["topic_metadata"]
        assert meta["type"] == type_name and topics[name]["message_count"] == count
        assert meta["offered_qos_profiles"][0]["durability"] == durability
        package, _, message = type_name.split("/")
        description = json.loads((SHARE / package / "msg" / f"{message}.json").read_text())
        assert meta["type_description_hash"] == description["type_hashes"][0]["hash_string"]
    assert info["duration"]["nanoseconds"] == 10 + 9 * FRAME_NS - 5


def test_schema_is_msg_text_with_dependencies(tmp_path):
    from mcap.reader import make_reader
    write_sample_bag(tmp_path / "run", frames=1)
    with open(tmp_path / "run" / "run_0.mcap", "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        schemas = {schema.name: schema for schema in reader.get_summary().schemas.values()}
        assert all(channel.message_encoding == "cdr" for channel in reader.get_summary().channels.values())
        assert {chunk.compression for chunk in reader.get_summary().chunk_indexes} == {"zstd"}
    mesh_schema = schemas["cha_msgs/msg/TriangleMesh"]
    assert mesh_schema.encoding == "ros2msg"
    text = mesh_schema.data.decode()
    assert text.startswith("std_msgs/Header header\nfloat32[] vertices")
    assert "=" * 80 + "\nMSG: std_msgs/Header\n" in text
    assert "MSG: builtin_interfaces/Time" in text


def test_truncated_file_reads_up_to_last_complete_chunk(tmp_path):
    bag = tmp_path / "run"
    write_sample_bag(bag, frames=10, chunk_bytes=1)  # one chunk per message
    mcap = bag / "run_0.mcap"
    data = mcap.read_bytes()
    full = [m[2] for m in BagReader(bag).messages()]
    assert len(full) == 11
    from mcap.reader import make_reader
    with open(mcap, "rb") as stream:
        chunks = sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) == 11
    # Inside chunk 3, inside the last chunk, just after the last chunk (no summary, no footer).
    cuts = {chunks[3].chunk_start_offset + 20: 3, chunks[10].chunk_start_offset + 20: 10,
            chunks[10].chunk_start_offset + chunks[10].chunk_length: 11}
    for cut, expected in cuts.items():
        broken = tmp_path / f"cut{cut}"
        broken.mkdir()
        (broken / "cut_0.mcap").write_bytes(data[:cut])
        reader = BagReader(broken)  # no metadata.yaml either
        assert reader.topics()["/avatar/mesh"] == ("cha_msgs/msg/TriangleMesh", "latched")
        assert [m[2] for m in reader.messages()] == full[:expected]


def test_crash_leaves_metadata_of_flushed_messages(tmp_path):
    bag = tmp_path / "run"
    writer = BagWriter(bag, {"/echo": ("std_msgs/msg/String", "default")}, flush_interval_s=0.0)
    from std_msgs.msg import String
    for index in range(5):
        writer.write_message("/echo", String(data=f"m{index}"), index)
    # The writer is never closed, as after SIGKILL: the file has no summary.
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 5
    raws = [BagReader.deserialize(t, raw).data for _, t, _, raw in BagReader(bag).messages()]
    assert raws == [f"m{index}" for index in range(5)]


def test_rosbags_anyreader_reads_the_bag(tmp_path):
    from rosbags.highlevel import AnyReader
    write_sample_bag(tmp_path / "run")
    with AnyReader([tmp_path / "run"]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            "/camera/image": "sensor_msgs/msg/Image", "/avatar/mesh": "cha_msgs/msg/TriangleMesh"}
        decoded = [(connection.topic, timestamp, reader.deserialize(raw, connection.msgtype))
                   for connection, timestamp, raw in reader.messages()]
    assert [d[1] for d in decoded] == [5] + [10 + i * FRAME_NS for i in range(10)]
    np.testing.assert_array_equal(decoded[0][2].vertices, make_mesh(50, 0).vertices.ravel())
    image = decoded[3][2]
    assert (image.height, image.width, image.encoding) == (64, 64, "rgb8")
    np.testing.assert_array_equal(image.data.reshape(64, 64, 3), frame_image(2))


def test_reads_600_image_and_mesh_messages(tmp_path):
    from rclpy.serialization import serialize_message
    bag = tmp_path / "big"
    writer = BagWriter(bag, {"/camera/image": ("sensor_msgs/msg/Image", "default"),
                             "/avatar/mesh": ("cha_msgs/msg/TriangleMesh", "default")})
    mesh_raw = serialize_message(mesh_to_msg(make_mesh(10_000, 1)))
    for index in range(300):
        writer.write("/camera/image", serialize_message(array_to_image(frame_image(index, 512))), index * FRAME_NS)
        writer.write("/avatar/mesh", mesh_raw, index * FRAME_NS + 1)
    writer.close()
    total_bytes = sum(len(raw) for _, _, _, raw in BagReader(bag).messages())
    assert total_bytes == 300 * (len(mesh_raw) + len(serialize_message(array_to_image(frame_image(0, 512)))))


@pytest.mark.skipif(shutil.which("rerun", path=str(Path(sys.prefix) / "bin")) is None,
                    reason="rerun CLI not installed in the venv")
def test_rerun_mcap_check_accepts_the_file(tmp_path):
    write_sample_bag(tmp_path / "run")
    rerun = shutil.which("rerun", path=str(Path(sys.prefix) / "bin"))
    result = subprocess.run([rerun, "mcap", "check", str(tmp_path / "run" / "run_0.mcap")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "/camera/image" in result.stdout and "/avatar/mesh" in result.stdout


def test_playback_schedule_follows_rate():
    schedule = PlaybackSchedule(rate=2.0, first_log_time_ns=1_000_000_000, wall_start_s=100.0)
    assert schedule.due_s(1_000_000_000) == 100.0
    assert schedule.due_s(3_000_000_000) == pytest.approx(101.0)
    assert schedule.bag_time_ns(101.5) == 4_000_000_000
    with pytest.raises(ValueError):
        PlaybackSchedule(rate=0.0, first_log_time_ns=0, wall_start_s=0.0)


def test_play_cli_arguments_become_parameters():
    assert cli_arguments(["bags/x", "--rate", "2", "--loop", "--no-clock"])[-8:] == [
        "-p", "bag:=bags/x", "-p", "rate:=2.0", "-p", "loop:=true", "-p", "publish_clock:=false"]
    assert cli_arguments(["--ros-args", "-p", "bag:=b"]) == ["--ros-args", "-p", "bag:=b"]


def test_raw_bytes_publish_and_raw_subscription_roundtrip(rclpy_context):
    """The player publishes bag bytes and the recorder takes bytes: nothing is deserialized."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from cha_ros.node_tools import RELIABLE_QUEUE
    node = Node("raw_roundtrip", context=rclpy_context)
    received = []
    node.create_subscription(String, "/raw_check", received.append, RELIABLE_QUEUE, raw=True)
    publisher = node.create_publisher(String, "/raw_check", RELIABLE_QUEUE)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    raw = serialize_message(String(data="bag bytes"))
    deadline = time.monotonic() + 10
    while not received and time.monotonic() < deadline:
        if publisher.get_subscription_count() > 0:
            publisher.publish(raw)
        executor.spin_once(timeout_sec=0.1)
    executor.shutdown()
    node.destroy_node()
    assert received and bytes(received[0]) == raw
