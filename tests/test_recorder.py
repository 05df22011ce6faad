"""cha_ros.recorder: QoS choice, and a recorder killed with SIGKILL leaves a readable bag."""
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
