"""dynamics node: in-process with avatar_store (network garments from a checkpoint), bad input,
avatar changes, falling behind, a missing checkpoint, and a separate process killed mid-stream
and restarted."""
from __future__ import annotations

import array
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from helpers import PYTHON, REPO, spin_until, tight_top
from rclpy.node import Node
from rclpy.parameter import Parameter
from diagnostic_msgs.msg import DiagnosticStatus
from visualization_msgs.msg import Marker

from cha_core.avatar import load_avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_ros.avatar_store import AvatarStore
from cha_ros.conversions import avatar_frame_vertices, avatar_to_msg, body_params_to_msg, get_message, ns_to_stamp
from cha_ros.dynamics_node import READY_MESSAGE, DynamicsNode
from cha_ros.marker import AvatarMarkerBuilder
from cha_ros.node_tools import LATCHED, NEWEST_ONLY

AvatarModel = get_message("cha_msgs/AvatarModel")
AvatarFrame = get_message("cha_msgs/AvatarFrame")
BodyParams = get_message("cha_msgs/BodyParams")
DEMO_AVATAR = REPO / "bags" / "demo_avatar.npz"
FRAME_NS = 33_333_333


@pytest.fixture(scope="module")
def clothed_avatar():
    from cha_core.avatar.body_avatar import make_body_avatar

    avatar = make_body_avatar(None, "driver-test")
    avatar.garments.append(tight_top(avatar))
    return avatar


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, one_torch_thread_for_the_module):
    """A checkpoint of a small network trained for two steps on a falling grid (cha train dynamics' format)."""

    from cha_core.dynamics import LevelConfig, ModelConfig
    from cha_core.dynamics.sequences import TrainingSequence
    from cha_core.dynamics.train import TrainConfig, Trainer
    from cha_core.physics import ClothTopology
    from cha_core.physics.scenes import grid_cloth, sphere_body

    vertices, faces = grid_cloth(6, 0.3, 0.5)
    sphere, sphere_faces = sphere_body(0.15, subdivisions=1)
    body = np.stack([sphere + [0.0, 0.002 * frame, 0.0] for frame in range(4)])
    sequence = TrainingSequence("falling-grid", vertices, faces, vertices.copy(), body, sphere_faces, 1.0 / 30.0,
                                ClothTopology.from_mesh(vertices, faces))
    trainer = Trainer([sequence], ModelConfig(LevelConfig(16, 1), LevelConfig(8, 1)),
                      train_config=TrainConfig(steps=2, coarse_fraction=0.5, rollout_frames=2))
    trainer.run(steps=2, progress=False)
    return trainer.save(tmp_path_factory.mktemp("checkpoint") / "dynamics.pt")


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
            (s.level, s.message) for s in msg.status if s.name.endswith("/dynamics")), 10)

    def send(self, executor, params: SmplxParams, stamp_ns: int, wait: bool = True, mutate=None,
             timeout: float = 30.0) -> bool:
        """Publish one frame; with wait, spin until a new avatar_frame arrives."""
        count = len(self.frames)
        msg = body_params_to_msg(params, ns_to_stamp(stamp_ns))
        if mutate is not None:
            mutate(msg)
        self.params.publish(msg)
        return spin_until(executor, lambda: len(self.frames) > count, timeout=timeout) if wait else True


def _walk(index: int) -> SmplxParams:
    params = SmplxParams(transl=np.array([0.0, 0.0, 2.0 + 0.01 * index], np.float32))
    params.body_pose[0] = (0.4 * np.sin(index / 5), 0.0, 0.0)   # left hip
    params.body_pose[17] = (0.0, 0.8, 0.0)                      # left elbow
    return params


def _node(context, executor, **parameters) -> DynamicsNode:
    parameters.setdefault("up", [0.0, 1.0, 0.0])  # the test bodies stand y up
    parameters.setdefault("preview_body_avatar", "none")
    node = DynamicsNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
    executor.add_node(node)
    return node


@pytest.mark.slow
def test_network_garments_from_the_latched_avatar_with_dropped_frames(rclpy_context, executor, checkpoint):
    store = AvatarStore(context=rclpy_context, parameter_overrides=[Parameter("load", value=str(DEMO_AVATAR))])
    executor.add_node(store)
    executor.spin_once(timeout_sec=0.3)
    probe = Probe(rclpy_context, executor)
    node = _node(rclpy_context, executor, solver="network+global", checkpoint=str(checkpoint), marker_rate_hz=20.0,
                 **{"deadline.fixed_tier": "full+global"})
    assert spin_until(executor, lambda: node.avatar_key is not None, timeout=30.0), "no latched avatar"
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    avatar = load_avatar(DEMO_AVATAR)
    base_ns = 1_700_000_000_000_000_000
    sent = [0, 1, 2, 3, 7, 8]  # frames 4-6 never arrive
    for index in sent:
        assert probe.send(executor, _walk(index), base_ns + index * FRAME_NS), f"frame {index} not served"
    assert spin_until(executor, lambda: probe.markers)
    assert [f.frame_index for f in probe.frames] == list(range(len(sent)))
    for frame in probe.frames:
        body, garments = avatar_frame_vertices(frame)
        assert body.shape == avatar.body.vertices.shape
        assert [g.shape for g in garments] == [g.mesh.vertices.shape for g in avatar.garments]
        assert all(np.all(np.isfinite(g)) for g in garments)
        assert list(frame.stage_names)[:2] == ["posing", "dynamics"] and len(frame.stage_ms) == len(frame.stage_names)
        assert frame.effects[0] == "solver: network+global"
    assert all(f.effects[1].startswith("tier: full+global (1 of the vertices simulated") for f in probe.frames[1:])
    later = probe.frames[2]
    assert list(later.stage_names) == ["posing", "dynamics", "network", "global_opt"] and min(later.stage_ms) > 0
    assert any(line.startswith("tshirt: simulate") for line in later.effects)
    assert any(line.startswith("catch-up: 3 frame(s) missing") for line in probe.frames[4].effects)
    assert node.missed_frames == 3 and node.restarts == 1  # the start
    marker = probe.markers[-1]
    assert marker.type == Marker.TRIANGLE_LIST and len(marker.colors) == len(marker.points) > 0
    print("\ndynamics stages (ms): " + ", ".join(
        f"{name} {np.median([f.stage_ms[i] for f in probe.frames[2:]]):.1f}" for i, name in enumerate(later.stage_names)))


def test_frames_before_the_avatar_and_bad_input_are_dropped(rclpy_context, executor, clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    node = _node(rclpy_context, executor, solver="skinning")
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    probe.send(executor, _walk(0), 1, wait=False)
    assert spin_until(executor, lambda: any("no avatar yet" in m for _, m in probe.diagnostics))
    assert probe.diagnostics[0][0] == DiagnosticStatus.WARN
    assert not probe.frames
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: node.avatar_key is not None)

    def short_pose(msg):
        msg.body_pose = array.array("f", [0.0] * 60)

    probe.send(executor, _walk(1), 2, wait=False, mutate=short_pose)
    assert spin_until(executor, lambda: any(level == DiagnosticStatus.ERROR and "body_pose has 60 values" in m
                                            for level, m in probe.diagnostics))

    def nan_transl(msg):
        msg.transl = array.array("f", [0.0, float("nan"), 0.0])

    probe.send(executor, _walk(2), 3, wait=False, mutate=nan_transl)
    assert spin_until(executor, lambda: any("transl contains NaN" in m for _, m in probe.diagnostics))
    assert node.diagnostics.dropped == 2 and not probe.frames
    assert probe.send(executor, _walk(3), 4), "the good frame after bad ones was not served"
    assert probe.frames[-1].frame_index == 3  # 0-based count of every received frame, dropped ones too

    broken = avatar_to_msg(clothed_avatar)
    broken.version = 2
    broken.bone_parents = array.array("i", [-1] * 3)
    probe.avatar.publish(broken)
    assert spin_until(executor, lambda: any("bone_parents has 3 values" in m for _, m in probe.diagnostics))
    assert node.avatar_key == ("driver-test", 1), "a broken avatar must not replace the good one"
    assert probe.send(executor, _walk(4), 5)


def test_the_body_streams_before_the_avatar_exists_then_the_avatar_takes_over(rclpy_context, executor,
                                                                              clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    previews = []
    probe.node.create_subscription(AvatarModel, "preview_avatar", previews.append, LATCHED)
    node = _node(rclpy_context, executor, solver="skinning", preview_body_avatar=str(DEMO_AVATAR))
    assert spin_until(executor, lambda: previews and node.preview is not None), "no preview model latched"
    preview = previews[-1]
    assert preview.avatar_id == "preview:demo_subject" and not preview.garments
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    assert probe.send(executor, _walk(0), 1), "no preview frame before the avatar"
    first = probe.frames[-1]
    body, garments = avatar_frame_vertices(first)
    assert first.avatar_id == preview.avatar_id and garments == []
    assert body.shape == (len(preview.body.vertices) // 3, 3) and np.all(np.isfinite(body))
    assert abs(float(body[:, 2].mean()) - 2.0) < 0.3  # posed at the frame's translation (z = 2 m)
    assert node.published_frames == 0 and node.preview_frames == 1
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: node.avatar_key is not None)
    assert probe.send(executor, _walk(1), 2)
    frame = probe.frames[-1]
    assert frame.avatar_id == "driver-test" and len(avatar_frame_vertices(frame)[1]) == 1
    assert node.published_frames == 1 and node.preview_frames == 1


def test_a_new_avatar_version_replaces_the_state(rclpy_context, executor, clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    node = _node(rclpy_context, executor, solver="skinning")
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: node.avatar_key is not None)
    assert probe.send(executor, _walk(0), 1)
    assert len(avatar_frame_vertices(probe.frames[-1])[1]) == 1
    bare = avatar_to_msg(clothed_avatar)
    bare.version = 2
    bare.garments = []
    probe.avatar.publish(bare)
    assert spin_until(executor, lambda: node.avatar_key == ("driver-test", 2))
    assert probe.send(executor, _walk(1), 2)
    frame = probe.frames[-1]
    assert frame.avatar_version == 2 and avatar_frame_vertices(frame)[1] == []
    assert list(frame.effects) == ["solver: skinning", "no garments"]


def test_a_slow_frame_reports_falling_behind(rclpy_context, executor, clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    # A 0.1 ms frame time: any real frame is late, as a full-resolution network is on a slow machine.
    node = _node(rclpy_context, executor, solver="skinning", frame_time_s=1e-4)
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    assert spin_until(executor, lambda: node.avatar_key is not None)
    assert spin_until(executor, lambda: probe.params.get_subscription_count() > 0)
    assert probe.send(executor, _walk(0), 10**9)
    assert spin_until(executor, lambda: any(level == DiagnosticStatus.WARN and "falling behind" in m
                                            and "newest-only input drops frames" in m for level, m in probe.diagnostics))


def test_a_missing_checkpoint_stops_the_node_with_a_clear_error(ros_env, tmp_path):
    missing = tmp_path / "nothing.pt"
    result = subprocess.run([PYTHON, "-m", "cha_ros.dynamics_node", "--ros-args", "-p", f"checkpoint:={missing}"],
                            cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    output = result.stdout + result.stderr
    assert f"dynamics checkpoint {missing} not found" in output and "cha train dynamics" in output
    assert "Traceback" not in output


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


class NodeProcess:
    """The dynamics node as a child process; records when it reports ready (after imports)."""

    def __init__(self, env, *parameters: str):
        self.ready_at: float | None = None
        self.process = subprocess.Popen(
            [PYTHON, "-m", "cha_ros.dynamics_node", "--ros-args", *[item for p in parameters for item in ("-p", p)]],
            cwd=REPO, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            if self.ready_at is None and READY_MESSAGE in line:
                self.ready_at = time.monotonic()

    def signal(self, number: int) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, number)
            self.process.wait(timeout=10)


@pytest.mark.timeout(600)
@pytest.mark.slow
def test_killed_node_restarts_and_streams_again_from_the_latched_avatar(rclpy_context, executor, ros_env,
                                                                        clothed_avatar):
    probe = Probe(rclpy_context, executor, avatar_topic=True)
    probe.avatar.publish(avatar_to_msg(clothed_avatar))
    parameters = ("solver:=skinning", "up:=[0.0,1.0,0.0]", "preview_body_avatar:=none")
    node = NodeProcess(ros_env, *parameters)
    sent = [0]

    def stream_until(condition, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not condition():
            sent[0] += 1
            count = len(probe.frames)
            probe.send(executor, _walk(sent[0]), time.time_ns(), wait=False)
            spin_until(executor, lambda: len(probe.frames) > count, timeout=1 / 30)
        return condition()

    try:
        # generous bounds: a node process starts in seconds on a quiet machine, far slower on a loaded one
        assert stream_until(lambda: len(probe.frames) >= 30, timeout=150.0), "node did not stream"
        first_run = len(probe.frames)
        node.signal(signal.SIGKILL)
        stream_until(lambda: False, timeout=0.5)
        assert len(probe.frames) == first_run, "frames after SIGKILL"
        node = NodeProcess(ros_env, *parameters)
        assert stream_until(lambda: len(probe.frames) > first_run, timeout=150.0), "no frames after restart"
        assert node.ready_at is not None, "restarted node never logged ready"
        frame = probe.frames[-1]
        assert frame.avatar_id == "driver-test" and len(frame.body_vertices) == 3 * len(clothed_avatar.body.vertices)
        # it keeps streaming (how fast it came back is the fault benchmark's output, not a test)
        assert stream_until(lambda: len(probe.frames) > first_run + 30, timeout=150.0)
    finally:
        node.signal(signal.SIGTERM)
