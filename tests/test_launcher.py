"""cha_ros.launcher: graph files to command lines, and process supervision."""
from __future__ import annotations

import io
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cha_ros.bag import BagReader, BagWriter
from cha_ros.launcher import ProcessGraph, ProcessSpec, build_specs

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable

GRAPH = {
    "camera_topic": "/camera/image",
    "nodes": [
        {"name": "player", "module": "cha_ros.bag_player", "when": "bag", "exit_ends_graph": True,
         "params": {"bag": "${bag}", "topics": ["/camera/image"]}},
        {"name": "estimator", "module": "cha_ros.some_node", "params": {"rate": 30.0, "flag": True},
         "params_files": ["graph_test_echo.yaml"], "remaps": {"in": "${camera_topic}"}, "namespace": "body"},
        {"name": "driver", "module": "cha_ros.camera", "when": "camera", "required": False},
    ],
}


def test_bag_mode_selects_nodes_sets_sim_time_and_substitutes():
    specs = build_specs(GRAPH, bag="bags/run1", namespace="/cha", overrides=["estimator.rate=10.0"])
    assert [s.name for s in specs] == ["player", "estimator"]
    player, estimator = specs
    assert player.exit_ends_graph and player.argv[:4] == [sys.executable, "-m", "cha_ros.bag_player", "--ros-args"]
    assert "bag:=bags/run1" in player.argv and "topics:=[/camera/image]" in player.argv
    assert "use_sim_time:=true" in estimator.argv and "__ns:=/cha/body" in estimator.argv
    assert "__node:=estimator" in estimator.argv and "flag:=true" in estimator.argv
    assert estimator.argv.index("rate:=30.0") < estimator.argv.index("rate:=10.0")  # --set wins
    assert "in:=/camera/image" in estimator.argv
    assert estimator.argv[estimator.argv.index("--params-file") + 1] == str(REPO / "config" / "graph_test_echo.yaml")


def test_camera_mode_remaps_camera_topic_and_skips_bag_nodes():
    specs = build_specs(GRAPH, camera_topic="/usb_cam/image_raw")
    assert [s.name for s in specs] == ["estimator", "driver"]
    assert all("use_sim_time:=true" not in s.argv for s in specs)
    assert "/camera/image:=/usb_cam/image_raw" in specs[0].argv and "in:=/usb_cam/image_raw" in specs[0].argv
    assert specs[1].required is False


def test_bag_player_is_added_when_graph_has_none():
    graph = {"nodes": [GRAPH["nodes"][1]]}
    specs = build_specs(graph, bag="b")
    assert [s.name for s in specs] == ["estimator", "bag_player"] and specs[1].exit_ends_graph


def test_invalid_graphs_are_rejected():
    with pytest.raises(ValueError, match="node.param=value"):
        build_specs(GRAPH, overrides=["rate=3"])
    with pytest.raises(ValueError, match="not in the graph"):
        build_specs(GRAPH, overrides=["nobody.rate=3"])
    with pytest.raises(ValueError, match="when must be"):
        build_specs({"nodes": [{"name": "a", "module": "m", "when": "sometimes"}]})
    with pytest.raises(FileNotFoundError):
        build_specs({"nodes": [{"name": "a", "module": "m", "params_files": ["missing.yaml"]}]})


def python_process(name: str, code: str, **options) -> ProcessSpec:
    return ProcessSpec(name, [PY, "-u", "-c", code], **options)


SLEEPER = "import time; print('up', flush=True); time.sleep(60)"


def test_required_failure_stops_the_graph_with_prefixed_logs():
    output = io.StringIO()
    graph = ProcessGraph([python_process("sleeper", SLEEPER),
                          python_process("crasher", "import time, sys; time.sleep(0.5); print('bye'); sys.exit(3)")],
                         output=output, colour=False)
    start = time.monotonic()
    result = graph.run(timeout_s=30)
    assert result.exit_code == 1 and "crasher" in result.reason
    assert result.returncodes["crasher"] == 3 and result.returncodes["sleeper"] != 0 and not result.killed
    assert time.monotonic() - start < 10
    lines = output.getvalue().splitlines()
    assert "[sleeper] up" in lines and "[crasher] bye" in lines


def test_optional_failure_is_tolerated_and_exit_ends_graph():
    output = io.StringIO()
    graph = ProcessGraph([python_process("sleeper", SLEEPER),
                          python_process("optional", "import sys; sys.exit(5)", required=False),
                          python_process("player", "import time; time.sleep(0.5)", exit_ends_graph=True)],
                         output=output, colour=False, grace_s=0.2)
    result = graph.run(timeout_s=30)
    assert result.exit_code == 0 and result.reason == "graph ended"
    assert result.returncodes["optional"] == 5 and result.returncodes["player"] == 0


def test_respawn_restarts_a_killed_node_after_its_delay_and_never_fails_the_graph(tmp_path):
    import threading

    pids = tmp_path / "pids"
    code = f"import os, time; open({str(pids)!r}, 'a').write(f'{{os.getpid()}}\\n'); time.sleep(60)"
    output = io.StringIO()
    graph = ProcessGraph([python_process("worker", code, respawn=True, respawn_delay_s=0.5),
                          python_process("crasher", "import sys; sys.exit(3)", respawn=True)],
                         output=output, colour=False)
    runner = threading.Thread(target=lambda: setattr(graph, "result", graph.run(timeout_s=60)))
    runner.start()
    try:
        deadline = time.monotonic() + 20
        while not (pids.exists() and pids.read_text().count("\n") == 1) and time.monotonic() < deadline:
            time.sleep(0.05)
        first_pid = int(pids.read_text())
        os.killpg(first_pid, signal.SIGKILL)
        killed_at = time.monotonic()
        while pids.read_text().count("\n") < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        starts = graph.start_times["worker"]
        assert len(starts) == 2 and starts[1] - killed_at >= 0.5 - 0.06
        assert int(pids.read_text().split()[1]) == graph.processes["worker"].pid != first_pid
        assert len(graph.start_times["crasher"]) >= 2  # a crash loop restarts too, and fails nothing
    finally:
        graph.request_stop()
        runner.join(timeout=30)
    assert graph.result.exit_code == 0 and graph.result.reason == "stopped by signal"
    assert "worker exited with code -9: respawn in 0.5 s" in output.getvalue()
    assert "respawned worker" in output.getvalue()


def test_a_respawning_node_that_ends_the_graph_still_ends_it():
    graph = ProcessGraph([python_process("sleeper", SLEEPER),
                          python_process("player", "import time; time.sleep(0.3)", exit_ends_graph=True,
                                         respawn=True)], output=io.StringIO(), colour=False, grace_s=0.1)
    result = graph.run(timeout_s=30)
    assert result.exit_code == 0 and result.reason == "graph ended" and len(graph.start_times["player"]) == 1


def test_respawn_is_read_from_the_graph_file():
    graph = {"nodes": [{"name": "a", "module": "m", "respawn": True, "respawn_delay_s": 1.5}, {"name": "b", "module": "m"}]}
    first, second = build_specs(graph)
    assert (first.respawn, first.respawn_delay_s) == (True, 1.5) and (second.respawn, second.respawn_delay_s) == (False, 0)
    with pytest.raises(ValueError, match="respawn_delay_s must be >= 0"):
        build_specs({"nodes": [{"name": "a", "module": "m", "respawn": True, "respawn_delay_s": -1}]})


def test_nice_lowers_the_priority_of_the_node_and_its_threads_and_bad_values_name_the_node():
    graph = {"nodes": [{"name": "builder", "module": "m", "nice": 10}, {"name": "stream", "module": "m"}]}
    builder, stream = build_specs(graph)
    assert (builder.nice, stream.nice) == (10, 0)
    for bad in (-1, 20, 2.5, "10", True):
        with pytest.raises(ValueError, match=r"node builder: nice must be an integer in 0\.\.19"):
            build_specs({"nodes": [{"name": "builder", "module": "m", "nice": bad}]})
    report = ("import os, threading; thread = threading.Thread(target=lambda: print('thread', "
              "os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), flush=True)); thread.start(); "
              "thread.join(); print('main', os.nice(0), 'pid', os.getpid(), flush=True)")
    output = io.StringIO()
    graph = ProcessGraph([python_process("niced", report, nice=10, exit_ends_graph=True),
                          python_process("plain", report, required=False)], output=output, colour=False, grace_s=0.5)
    result = graph.run(timeout_s=30)
    assert result.exit_code == 0
    expected = min(os.nice(0) + 10, 19)   # added to the launcher's own niceness (tests may run niced)
    lines = output.getvalue().splitlines()
    assert f"[niced] thread {expected}" in lines and f"[plain] thread {os.nice(0)}" in lines
    main_line = next(line for line in lines if line.startswith("[niced] main"))
    assert main_line.split()[2] == str(expected)
    assert main_line.split()[4] == str(graph.processes["niced"].pid)   # nice(1) execs: the same process


def test_a_process_ignoring_sigint_is_stopped_by_sigterm():
    deaf = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "print('ignoring', flush=True); time.sleep(60)")
    output = io.StringIO()
    graph = ProcessGraph([python_process("deaf", deaf)], output=output, colour=False, stop_grace_s=0.5)
    result = graph.run(timeout_s=1.0)
    assert result.exit_code == 124 and result.killed == []
    assert result.returncodes["deaf"] == -signal.SIGTERM
    assert "deaf did not stop within 0 s of SIGINT: SIGTERM" in output.getvalue()


def test_timeout_and_sigkill_of_a_process_ignoring_sigint_and_sigterm(tmp_path):
    stubborn = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ignoring', flush=True); time.sleep(60)")
    graph = ProcessGraph([python_process("stubborn", stubborn)], output=io.StringIO(), colour=False,
                         stop_grace_s=0.5, log_dir=tmp_path / "logs")
    result = graph.run(timeout_s=1.0)
    assert result.exit_code == 124 and result.killed == ["stubborn"]
    assert result.returncodes["stubborn"] == -signal.SIGKILL
    assert (tmp_path / "logs" / "stubborn.log").read_text() == "ignoring\n"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_ctrl_c_stops_every_process_group(tmp_path, ros_env):
    graph = {"nodes": [{"name": f"demo{i}", "module": "demo_node"} for i in range(2)]}
    module_dir = tmp_path / "mods"
    module_dir.mkdir()
    (module_dir / "demo_node.py").write_text(
        "import os, time\ntry:\n    print('pid', os.getpid(), flush=True)\n    time.sleep(60)\n"
        "except KeyboardInterrupt:\n    print('interrupted', flush=True)\n")
    graph_file = tmp_path / "graph.yaml"
    graph_file.write_text(yaml.safe_dump(graph))
    env = dict(ros_env, PYTHONPATH=str(module_dir))
    launcher = subprocess.Popen([PY, "-m", "cha_ros.launcher", str(graph_file)], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, text=True, start_new_session=True)
    pids, lines = [], []
    deadline = time.monotonic() + 20
    while len(pids) < 2 and time.monotonic() < deadline:
        line = launcher.stdout.readline()
        lines.append(line)
        match = re.match(r"\[(demo\d)\]\s+pid (\d+)", line)
        if match:
            pids.append(int(match.group(2)))
    assert len(pids) == 2, lines
    os.kill(launcher.pid, signal.SIGINT)
    rest, _ = launcher.communicate(timeout=15)
    assert launcher.returncode == 0
    assert rest.count("interrupted") == 2 and "stopped by signal" in rest
    assert not any(_alive(pid) for pid in pids)


def test_bag_replayed_through_graph_is_recorded(tmp_path, ros_env):
    from std_msgs.msg import String

    from cha_ros.conversions import array_to_image
    source = tmp_path / "source"
    writer = BagWriter(source, {"/camera/image": ("sensor_msgs/msg/Image", "default"),
                                "/echo": ("std_msgs/msg/String", "default"),
                                "/avatar": ("std_msgs/msg/String", "latched")})
    writer.write_message("/avatar", String(data="model v1"), 0)
    for index in range(15):
        writer.write_message("/camera/image", array_to_image(np.full((32, 32, 3), index, np.uint8)), index * 40_000_000)
        writer.write_message("/echo", String(data=f"e{index}"), index * 40_000_000 + 1)
    writer.close()
    recorded = tmp_path / "recorded"
    # from another directory: the graph is found in config/, the --bag path is the caller's
    result = subprocess.run([PY, "-m", "cha_ros.cli", "launch", "graph_test_echo.yaml", "--bag", "source",
                             "--set", f"recorder.output={recorded}", "--timeout", "60"],
                            cwd=tmp_path, env=dict(ros_env, PYTHONPATH=str(REPO)), capture_output=True, text=True,
                            timeout=90)
    assert result.returncode == 0, result.stdout[-3000:]
    assert "[bag_player]" in result.stdout and "[recorder]" in result.stdout
    reader = BagReader(recorded)
    assert reader.topics()["/avatar"] == ("std_msgs/msg/String", "latched")
    messages = list(reader.messages())
    assert [BagReader.deserialize(t, raw).data for topic, t, _, raw in messages if topic == "/avatar"] == ["model v1"]
    assert [BagReader.deserialize(t, raw).data for topic, t, _, raw in messages if topic == "/echo"] == \
        [f"e{index}" for index in range(15)]
    images = [BagReader.deserialize(t, raw) for topic, t, _, raw in messages if topic == "/camera/image"]
    assert [image.data[0] for image in images] == list(range(15))
    # With --bag the recorder runs on the player's /clock: log times are bag times.
    echo_times = [log_time for topic, _, log_time, _ in messages if topic == "/echo"]
    assert abs(echo_times[-1] - echo_times[0] - 14 * 40_000_000) < 20_000_000


def test_graph_paths_resolve_against_the_repo_from_any_directory(tmp_path, ros_env):
    """A graph file next to the caller naming the repo's bags/demo by its relative path, launched
    from outside the repo without ANNY_CACHE_DIR: the nodes find the bag, and anny's cache is the repo's."""
    graph = {"grace_s": 1.0, "nodes": [
        {"name": "bag_player", "module": "cha_ros.bag_player", "exit_ends_graph": True,
         "params": {"bag": "bags/demo", "topics": ["/recorded/body_params"], "duration_s": 1.0,
                    "start_delay_s": 0.5, "wait_for_subscribers": ["/recorded/body_params"]}},
        {"name": "recorder", "module": "cha_ros.recorder",
         "params": {"topics": ["/recorded/body_params"], "output": str(tmp_path / "recorded")}}]}
    (tmp_path / "graph.yaml").write_text(yaml.safe_dump(graph))
    env = {key: value for key, value in ros_env.items() if key != "ANNY_CACHE_DIR"}
    result = subprocess.run([PY, "-m", "cha_ros.cli", "launch", "graph.yaml", "--timeout", "60"], cwd=tmp_path,
                            env=dict(env, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=90)
    assert result.returncode == 0, result.stdout[-3000:]
    recorded = [topic for topic, _, _, _ in BagReader(tmp_path / "recorded").messages()]
    assert recorded and set(recorded) == {"/recorded/body_params"}
    cache = subprocess.run([PY, "-c", "from cha_core.body.anny_backend import anny_cache_dir; anny_cache_dir(); "
                                      "from anny.paths import get_anny_cache_path; print(get_anny_cache_path())"],
                           cwd=tmp_path, env=dict(env, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=60)
    assert cache.returncode == 0, cache.stderr
    assert Path(cache.stdout.strip()).resolve() == (REPO / ".cache" / "anny").resolve()


def test_paced_playback_waits_for_each_output_of_the_graph(tmp_path, ros_env, rclpy_context, executor):
    """A bag of 10 images 10 ms apart, paced on a slow echo (0.3 s per image): each image goes out
    only after the echo of the one before, whatever the bag's timing."""
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from cha_ros.conversions import array_to_image, stamp_to_ns
    from cha_ros.node_tools import RELIABLE_QUEUE

    source = tmp_path / "source"
    writer = BagWriter(source, {"/camera/image": ("sensor_msgs/msg/Image", "default")})
    for index in range(10):
        stamp = 1_000_000_000 + index * 10_000_000
        image = array_to_image(np.full((8, 8, 3), index, np.uint8))
        image.header.stamp.sec, image.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        writer.write_message("/camera/image", image, stamp)
    writer.close()
    node = Node("slow_echo", context=rclpy_context)
    echo = node.create_publisher(Image, "/slow_echo", RELIABLE_QUEUE)
    events, waiting = [], []

    def on_image(msg):
        events.append(("image", stamp_to_ns(msg.header.stamp)))
        waiting.append((time.monotonic() + 0.3, msg))

    def echo_due():
        while waiting and waiting[0][0] <= time.monotonic():
            msg = waiting.pop(0)[1]
            events.append(("echo", stamp_to_ns(msg.header.stamp)))
            echo.publish(msg)

    node.create_subscription(Image, "/camera/image", on_image, RELIABLE_QUEUE)
    node.create_timer(0.02, echo_due)
    executor.add_node(node)
    graph = subprocess.Popen([PY, "-m", "cha_ros.cli", "launch", "graph_test_echo.yaml", "--bag", str(source),
                              "--set", f"recorder.output={tmp_path / 'recorded'}", "--timeout", "60",
                              "--set", "bag_player.pace_after=/camera/image", "--set", "bag_player.pace_topic=/slow_echo",
                              "--set", "bag_player.wait_for_subscribers=['/camera/image:2']"],
                             cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while graph.poll() is None:
            executor.spin_once(timeout_sec=0.02)
    finally:
        output = graph.communicate(timeout=30)[0]
    assert graph.returncode == 0, output[-3000:]
    stamps = [1_000_000_000 + index * 10_000_000 for index in range(10)]
    assert events == [(kind, stamp) for stamp in stamps for kind in ("image", "echo")], output[-3000:]
SOCKETS = """
import json, time, psutil, rclpy
from rclpy.node import Node
from std_msgs.msg import String
rclpy.init()
node = Node("exposure")
node.create_publisher(String, "chatter", 10)
node.create_subscription(String, "chatter", lambda _: None, 10)
end = time.monotonic() + 1.5
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
print(json.dumps([[c.type.name, c.laddr.ip, c.status] for c in psutil.Process().net_connections(kind="inet")]))
"""


def test_graph_nodes_bind_no_socket_beyond_loopback(ros_env):
    import ipaddress
    import json

    from cha_ros.launcher import graph_environment

    base = {k: v for k, v in ros_env.items() if k not in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE")}
    env = graph_environment(base)
    output = subprocess.run([PY, "-c", SOCKETS], env=env, capture_output=True, text=True, timeout=60, check=True)
    sockets = json.loads(output.stdout.strip().splitlines()[-1])
    assert sockets, "the node opened no DDS socket (shared memory only?)"
    exposed = [s for s in sockets if not (ipaddress.ip_address(s[1]).is_loopback or ipaddress.ip_address(s[1]).is_multicast)]
    assert exposed == [], f"sockets beyond 127.0.0.1: {exposed}"

