"""body_driver node: in-process with avatar_store, bad input, avatar changes, and a
separate process killed mid-stream and restarted."""
from __future__ import annotations

import array
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from conftest import spin_until
from rclpy.node import Node
from rclpy.parameter import Parameter
from diagnostic_msgs.msg import DiagnosticStatus
from visualization_msgs.msg import Marker

from cha_core.avatar import save_avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_ros.avatar_store import AvatarStore
from cha_ros.body_driver import READY_MESSAGE, BodyDriver
from cha_ros.conversions import avatar_frame_vertices, avatar_to_msg, body_params_to_msg, get_message, ns_to_stamp
from cha_ros.marker import AvatarMarkerBuilder
from cha_ros.node_tools import LATCHED, NEWEST_ONLY
from conftest import PYTHON, REPO
from test_drive import tight_top

AvatarModel = get_message("cha_msgs/AvatarModel")
AvatarFrame = get_message("cha_msgs/AvatarFrame")
BodyParams = get_message("cha_msgs/BodyParams")


@pytest.fixture(scope="module")
def clothed_avatar():
    from cha_core.body.body_avatar import make_body_avatar

    avatar = make_body_avatar(None, "driver-test")
    avatar.garments.append(tight_top(avatar))
    return avatar


@pytest.fixture
def avatar_file(clothed_avatar, tmp_path):
    return save_avatar(clothed_avatar, tmp_path / "driver-test.npz")




class Probe:
    """Test-side publisher of body_params and collector of avatar_frame, avatar_marker and /diagnostics."""

    def __init__(self, context, executor, avatar_topic: bool = False):
        from diagnostic_msgs.msg import DiagnosticArray

        self.node = Node("probe", context=context)
        executor.add_node(self.node)
        self.frames, self.markers, self.diagnostics = [], [], []
        self.params = self.node.create_publisher(BodyParams, "body_params", NEWEST_ONLY)
        self.avatar = self.node.create_publisher(AvatarModel, "avatar", LATCHED) if avatar_topic else None
        self.node.create_subscription(AvatarFrame, "avatar_frame", self.frames.append, NEWEST_ONLY)
        self.node.create_subscription(Marker, "avatar_marker", self.markers.append, NEWEST_ONLY)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda msg: self.diagnostics.extend(
            (s.level, s.message) for s in msg.status if "body_driver" in s.name), 10)

    def send(self, executor, params: SmplxParams, stamp_ns: int, wait: bool = True, mutate=None) -> bool:
        """Publish one frame; with wait, spin until a new avatar_frame arrives."""
        count = len(self.frames)
        msg = body_params_to_msg(params, ns_to_stamp(stamp_ns))
        if mutate is not None:
            mutate(msg)
        self.params.publish(msg)
        return spin_until(executor, lambda: len(self.frames) > count, timeout=5.0) if wait else True


def _walk(index: int) -> SmplxParams:
    params = SmplxParams(transl=np.array([0.0, 0.0, 2.0 + 0.01 * index], np.float32))
    params.body_pose[0] = (0.4 * np.sin(index / 5), 0.0, 0.0)   # left hip
    params.body_pose[17] = (0.0, 0.8, 0.0)                      # left elbow
    return params


def _driver(context, executor, **parameters) -> BodyDriver:
    node = BodyDriver(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
    executor.add_node(node)
    return node


def test_driver_gets_the_latched_avatar_late_and_streams_frames(rclpy_context, executor, avatar_file, clothed_avatar):
    store = AvatarStore(context=rclpy_context, parameter_overrides=[Parameter("load", value=str(avatar_file))])
    executor.add_node(store)
    executor.spin_once(timeout_sec=0.3)
    probe = Probe(rclpy_context, executor)
    driver = _driver(rclpy_context, executor, marker_rate_hz=20.0)
    assert spin_until(executor, lambda: driver.poser is not None), "driver never got the latched avatar"
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    body_count = len(clothed_avatar.body.vertices)
    garment_count = len(clothed_avatar.garments[0].mesh.vertices)
    base_ns = 1_700_000_000_123_000_000
    for index in range(8):
        assert probe.send(executor, _walk(index), base_ns + index * 33_333_333), f"frame {index} not served"
    assert spin_until(executor, lambda: probe.markers)
    frames = probe.frames
    assert [f.frame_index for f in frames] == list(range(8))
    for index, frame in enumerate(frames):
        body, garments = avatar_frame_vertices(frame)
        assert body.shape == (body_count, 3) and [g.shape for g in garments] == [(garment_count, 3)]
        assert np.all(np.isfinite(body)) and np.all(np.isfinite(garments[0]))
        # The pelvis sits at transl: the body's centre moves with it.
        assert abs(body[:, 2].mean() - (2.0 + 0.01 * index)) < 0.1
        assert frame.header.stamp.sec * 10**9 + frame.header.stamp.nanosec == base_ns + index * 33_333_333
        assert (frame.avatar_id, frame.avatar_version) == ("driver-test", 1)
        assert list(frame.stage_names) == ["body_driver"] and 0.0 < frame.stage_ms[0] < 1000.0
    marker = probe.markers[-1]
    assert marker.type == Marker.TRIANGLE_LIST and marker.header.frame_id == "world"
    assert 3 * 5900 <= len(marker.points) <= 3 * 6000 and len(marker.colors) == len(marker.points)
    points = np.array([(p.x, p.y, p.z) for p in marker.points])
    assert np.all(np.isfinite(points)) and abs(points[:, 2].mean() - 2.07) < 0.15
    print(f"\nbody_driver stage: median {np.median([f.stage_ms[0] for f in frames]):.2f} ms per frame")


def test_frames_before_the_avatar_and_bad_input_are_dropped(rclpy_context, executor, clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    driver = _driver(rclpy_context, executor)
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    probe.send(executor, _walk(0), 1, wait=False)
    assert spin_until(executor, lambda: any("no avatar yet" in m for _, m in probe.diagnostics))
    assert probe.diagnostics[0][0] == DiagnosticStatus.WARN
    assert not probe.frames
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: driver.poser is not None)

    def short_pose(msg):
        msg.body_pose = array.array("f", [0.0] * 60)

    probe.send(executor, _walk(1), 2, wait=False, mutate=short_pose)
    assert spin_until(executor, lambda: any(level == DiagnosticStatus.ERROR and "body_pose has 60 values" in m
                                            for level, m in probe.diagnostics))

    def nan_transl(msg):
        msg.transl = array.array("f", [0.0, float("nan"), 0.0])

    probe.send(executor, _walk(2), 3, wait=False, mutate=nan_transl)
    assert spin_until(executor, lambda: any("transl contains NaN" in m for _, m in probe.diagnostics))
    assert driver.diagnostics.dropped == 2 and not probe.frames
    assert probe.send(executor, _walk(3), 4), "the good frame after bad ones was not served"
    assert probe.frames[-1].frame_index == 3  # 0-based count of every received frame, dropped ones too

    broken = avatar_to_msg(clothed_avatar)
    broken.version = 2
    broken.bone_parents = array.array("i", [-1] * 3)
    probe.avatar.publish(broken)
    assert spin_until(executor, lambda: any("bone_parents has 3 values" in m for _, m in probe.diagnostics))
    assert driver.avatar_key == ("driver-test", 1), "a broken avatar must not replace the good one"
    assert probe.send(executor, _walk(4), 5)


def test_a_new_avatar_version_replaces_the_state(rclpy_context, executor, clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    driver = _driver(rclpy_context, executor)
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: driver.poser is not None)
    assert probe.send(executor, _walk(0), 1)
    assert len(avatar_frame_vertices(probe.frames[-1])[1]) == 1
    bare = avatar_to_msg(clothed_avatar)
    bare.version = 2
    bare.garments = []
    probe.avatar.publish(bare)
    assert spin_until(executor, lambda: driver.avatar_key == ("driver-test", 2))
    assert probe.send(executor, _walk(1), 2)
    frame = probe.frames[-1]
    assert frame.avatar_version == 2 and avatar_frame_vertices(frame)[1] == []


def test_marker_bytes_are_a_valid_marker(clothed_avatar):
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message

    from cha_core.drive.poser import AvatarPoser

    body, garments = AvatarPoser(clothed_avatar).pose(_walk(3))
    builder = AvatarMarkerBuilder(clothed_avatar, max_triangles=6000)
    data = builder.build(body, garments, Time(sec=3, nanosec=4), "map")
    marker = deserialize_message(data, Marker)
    assert marker.header.frame_id == "map" and marker.header.stamp.nanosec == 4
    assert marker.type == Marker.TRIANGLE_LIST and marker.pose.orientation.w == 1.0 and marker.scale.x == 1.0
    assert len(marker.points) == 3 * builder.triangle_count <= 18000
    points = np.array([(p.x, p.y, p.z) for p in marker.points])
    # Every corner is a posed vertex of the body or the garment.
    from scipy.spatial import cKDTree

    distance = cKDTree(np.vstack([body, *garments])).query(points)[0]
    assert distance.max() < 1e-6
    colors = np.array([(c.r, c.g, c.b, c.a) for c in marker.colors])
    assert len(np.unique(colors, axis=0)) == 2  # body and one garment

    from geometry_msgs.msg import Point
    from rclpy.serialization import serialize_message
    from std_msgs.msg import ColorRGBA

    # The same points and colours built through rclpy objects serialise to the same size.
    reference = deserialize_message(data, Marker)
    reference.points = [Point(x=x, y=y, z=z) for x, y, z in points.tolist()]
    reference.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in colors.tolist()]
    assert len(serialize_message(reference)) == len(data)


class DriverProcess:
    """body_driver as a child process; records when its node reports ready (after imports)."""

    def __init__(self, env):
        self.ready_at: float | None = None
        self.process = subprocess.Popen(
            [PYTHON, "-m", "cha_ros.body_driver", "--ros-args", "--params-file",
             str(REPO / "config" / "body_driver.yaml")],
            cwd=REPO, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.started_at = time.monotonic()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            if self.ready_at is None and READY_MESSAGE in line:
                self.ready_at = time.monotonic()

    def signal(self, number: int) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, number)
            self.process.wait(timeout=10)


@pytest.mark.timeout(120)
def test_killed_driver_restarts_and_streams_again_from_the_latched_avatar(rclpy_context, executor, ros_env,
                                                                         clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    driver = DriverProcess(ros_env)
    latencies, sent = [], [0]

    def stream_until(condition, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not condition():
            sent[0] += 1
            publish_ns = time.time_ns()
            count = len(probe.frames)
            probe.send(executor, _walk(sent[0]), publish_ns, wait=False)
            if spin_until(executor, lambda: len(probe.frames) > count, timeout=1 / 30):
                latencies.append((time.time_ns() - publish_ns) / 1e6)
        return condition()

    try:
        assert stream_until(lambda: len(probe.frames) >= 30, timeout=30.0), "driver did not stream"
        first_run = len(probe.frames)
        driver.signal(signal.SIGKILL)
        stream_until(lambda: False, timeout=0.5)
        assert len(probe.frames) == first_run, "frames after SIGKILL"
        latencies.clear()
        driver = DriverProcess(ros_env)
        assert stream_until(lambda: len(probe.frames) > first_run, timeout=20.0), "no frames after restart"
        first_frame_at = time.monotonic()
        assert driver.ready_at is not None, "restarted driver never logged ready"
        frame = probe.frames[-1]
        assert frame.avatar_id == "driver-test" and len(frame.body_vertices) == 3 * len(clothed_avatar.body.vertices)
        assert stream_until(lambda: len(probe.frames) > first_run + 30, timeout=20.0)
        since_ready = first_frame_at - driver.ready_at
        print(f"\nrestarted driver: process start -> ready (imports) {driver.ready_at - driver.started_at:.2f} s, "
              f"ready -> first frame {since_ready:.2f} s; publish->receive between processes: median "
              f"{np.median(latencies):.1f} ms over {len(latencies)} frames")
        assert since_ready < 2.0, f"restarted driver took {since_ready:.2f} s from ready to stream again"
    finally:
        driver.signal(signal.SIGTERM)
