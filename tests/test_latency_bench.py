"""`cha bench latency`'s live graphs and its CPU-per-image accounting (no graph is run)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cha_bench.latency import CpuSample, cpu_per_frame
from cha_bench.live_graphs import live_graph
from cha_ros import launcher
from cha_ros.latency import LatencyReport


def _nodes(graph: dict) -> dict[str, dict]:
    return {node["name"]: node for node in graph["nodes"]}


def test_demo_input_replays_the_bag_as_a_live_camera(tmp_path):
    nodes = _nodes(live_graph(15.0, tmp_path, "build"))
    player = nodes["bag_player"]["params"]
    assert player["loop"] and player["restamp"] and not player["publish_clock"] and player["duration_s"] == 15.0
    assert "replay_after_topic" not in player, "a live source does not wait for the avatar"
    assert nodes["hps"]["params"]["backend"] == "replay" and "camera" not in nodes
    assert {"reconstructor", "segmenter", "recovery"} <= set(nodes)
    assert nodes["recorder"]["params"]["output"] == str(tmp_path / "latency_session")
    assert nodes["avatar_store"]["params"]["save_dir"] == str(tmp_path / "latency_avatars")


def test_video_input_plays_the_camera_node_into_mediapipe(tmp_path):
    graph = live_graph(20.0, tmp_path, "saved", video=Path("/videos/clip.mp4"), rate_hz=25.0, max_size=256)
    nodes = _nodes(graph)
    assert "bag_player" not in nodes and nodes["hps"]["params"]["backend"] == "mediapipe"
    camera = nodes["camera"]
    assert camera["module"] == "cha_ros.video_source" and camera["exit_ends_graph"]
    assert camera["params"]["video"] == "/videos/clip.mp4" and camera["params"]["rate_hz"] == 25.0
    assert camera["params"]["max_size"] == 256 and camera["params"]["duration_s"] == 20.0
    # the player's list less the recorded parameters a camera does not publish
    assert camera["params"]["wait_for_subscribers"] == ["/camera/image_raw:3", "/body_params:3", "/avatar_frame:2"]
    assert nodes["avatar_store"]["params"]["load"] == "bags/demo_avatar.npz"
    # every node runs in a graph launched without a bag (no `when` left to select on)
    assert [spec.name for spec in launcher.build_specs(graph)] == [node["name"] for node in graph["nodes"]]


def test_cpu_per_image_is_measured_between_the_first_and_last_image():
    """Images every 100 ms from t = 1 s to 3 s; samples at 0.5 s (outside), 1.2 s, 2.2 s and 3.5 s
    (outside). Between 1.2 s and 2.2 s: 11 images (1.2 s ... 2.2 s), hps used 0.55 s of CPU,
    dynamics was restarted (another pid) and gets no row."""
    seconds = 1_000_000_000
    report = LatencyReport(images=21, image_arrivals_ns=np.arange(10, 31) * seconds // 10)
    samples = [CpuSample(5 * seconds // 10, {"hps": (11, 0.1), "dynamics": (12, 0.1)}, 1.0),
               CpuSample(12 * seconds // 10, {"hps": (11, 1.0), "dynamics": (12, 2.0)}, 2.0),
               CpuSample(22 * seconds // 10, {"hps": (11, 1.55), "dynamics": (13, 0.2)}, 3.0),
               CpuSample(35 * seconds // 10, {"hps": (11, 9.0), "dynamics": (13, 9.0)}, 4.0)]
    rows, window = cpu_per_frame(samples, report)
    assert [sample.load_1min for sample in window] == [2.0, 3.0]
    assert len(rows) == 1
    name, pid, ms_per_image, core_percent = rows[0]
    assert (name, pid) == ("hps", 11)
    assert ms_per_image == pytest.approx(550.0 / 11)
    assert core_percent == pytest.approx(55.0)
