"""rerun_bridge node in-process: avatar, frames, camera images and keyframes -> an .rrd file."""
from __future__ import annotations

import socket
import subprocess
import time
from dataclasses import replace

import numpy as np

from helpers import make_arm_avatar, spin_until
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from cha_core.body.smplx_layout import SmplxParams
from cha_ros.conversions import array_to_image, avatar_frame_to_msg, avatar_to_msg, body_params_to_msg, get_message, \
    mesh_to_msg, ns_to_stamp
from cha_ros.node_tools import LATCHED, NEWEST_ONLY
from cha_ros.rerun_bridge import RerunBridge, downscale

AvatarModel = get_message("cha_msgs/AvatarModel")
AvatarFrame = get_message("cha_msgs/AvatarFrame")
KeyframeSet = get_message("cha_msgs/KeyframeSet")
FRAMES = 12
BASE_NS = 1_700_000_000_000_000_000




def _arm_frame(avatar, index: int):
    from cha_core.drive.poser import AvatarSkinner

    rotations = np.tile(np.eye(3), (3, 1, 1))
    angle = 0.1 * index
    rotations[1] = [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]]
    body, garments = AvatarSkinner(avatar).skin(rotations, np.array([0.0, 0.0, 0.01 * index]))
    return avatar_frame_to_msg(avatar, index, body, garments, ["hps", "body_driver"], [20.0 + index, 1.5],
                               ns_to_stamp(BASE_NS + index * 33_333_333))


def _keyframes(count: int = 3):
    msg = KeyframeSet()
    for index in range(count):
        msg.images.append(array_to_image(np.full((48, 64, 3), 40 * index, np.uint8)))
        msg.body_params.append(body_params_to_msg(SmplxParams()))
        msg.yaw.append(-1.0 + index)
        msg.reasons.append(f"covers yaw bin {index}")
        msg.source_indices.append(index * 10)
    return msg


def _read_rrd(path):
    import rerun as rr

    store = rr.chunk.RrdReader(str(path)).store()
    rows: dict[str, int] = {}
    timelines: dict[str, set] = {}
    columns: dict[str, set] = {}
    for chunk in store.stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    return rows, timelines, columns


def test_avatar_stream_is_saved_with_meshes_timings_images_and_keyframes(rclpy_context, executor, tmp_path):
    output = tmp_path / "demo.rrd"
    bridge = RerunBridge(context=rclpy_context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("image_max_side", value=320)])
    executor.add_node(bridge)
    probe = Node("probe", context=rclpy_context)
    executor.add_node(probe)
    avatar_pub = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    frame_pub = probe.create_publisher(AvatarFrame, "avatar_frame", NEWEST_ONLY)
    image_pub = probe.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
    keyframe_pub = probe.create_publisher(KeyframeSet, "keyframes", LATCHED)
    labelled_pub = probe.create_publisher(get_message("cha_msgs/TriangleMesh"), "labelled_mesh", LATCHED)
    assert spin_until(executor, lambda: min(p.get_subscription_count() for p in
                                            (avatar_pub, frame_pub, image_pub, keyframe_pub, labelled_pub)) > 0)
    avatar = make_arm_avatar()
    avatar_pub.publish(avatar_to_msg(avatar))
    assert spin_until(executor, lambda: bridge.topology is not None)
    unlabelled = mesh_to_msg(avatar.body)
    labelled_pub.publish(unlabelled)
    assert spin_until(executor, lambda: bridge.diagnostics.dropped == 1)
    labels = (avatar.body.vertices[:, 0] > 0).astype(np.int32)
    labelled_pub.publish(mesh_to_msg(replace(avatar.body, labels=labels, class_names=["skin", "upper_garment"])))
    keyframe_pub.publish(_keyframes())
    for index in range(FRAMES):
        image_pub.publish(array_to_image(np.full((480, 640, 3), index, np.uint8), ns_to_stamp(BASE_NS + index)))
        frame_pub.publish(_arm_frame(avatar, index))
        assert spin_until(executor, lambda: bridge.logged_frames == index + 1), f"frame {index} not logged"
    bad = _arm_frame(avatar, FRAMES)
    bad.body_vertices = bad.body_vertices[:-3]
    frame_pub.publish(bad)
    assert spin_until(executor, lambda: bridge.diagnostics.dropped == 2)
    executor.remove_node(bridge)
    bridge.destroy_node()

    rows, timelines, columns = _read_rrd(output)
    assert rows["/avatar/body"] == FRAMES and rows["/avatar/garments/sleeve"] == FRAMES
    assert {"frame", "stamp"} <= timelines["/avatar/body"]
    assert {"Mesh3D:vertex_positions", "Mesh3D:vertex_normals", "Mesh3D:triangle_indices",
            "Mesh3D:albedo_factor"} <= columns["/avatar/body"]
    assert rows["/timings/hps"] == FRAMES and rows["/timings/body_driver"] == FRAMES
    assert rows["/camera/image"] >= FRAMES - 2  # newest-only: a frame may replace the one before
    assert all(rows[f"/keyframes/{i}"] >= 1 and rows[f"/keyframes/{i}/yaw"] == 1 for i in range(3))
    assert rows["/canonical/labelled_mesh"] == 1 and "Mesh3D:vertex_colors" in columns["/canonical/labelled_mesh"]


def test_frame_numbers_and_stamps_are_the_time_axes(rclpy_context, executor, tmp_path):
    import rerun as rr

    output = tmp_path / "frames.rrd"
    bridge = RerunBridge(context=rclpy_context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("log_images", value=False)])
    executor.add_node(bridge)
    probe = Node("probe", context=rclpy_context)
    executor.add_node(probe)
    avatar_pub = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    frame_pub = probe.create_publisher(AvatarFrame, "avatar_frame", NEWEST_ONLY)
    assert spin_until(executor, lambda: frame_pub.get_subscription_count() > 0)
    avatar = make_arm_avatar()
    avatar_pub.publish(avatar_to_msg(avatar))
    assert spin_until(executor, lambda: bridge.topology is not None)
    for index in (0, 1, 2, 5):
        frame_pub.publish(_arm_frame(avatar, index))
        assert spin_until(executor, lambda: bridge.frame_index == index and bridge.logged_frames > 0)
    executor.remove_node(bridge)
    bridge.destroy_node()
    store = rr.chunk.RrdReader(str(output)).store()
    frames, stamps, positions = [], [], []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == "/avatar/body":
            batch = chunk.to_record_batch()
            frames += batch.column("frame").to_pylist()
            stamps += [t.value for t in batch.column("stamp")]
            positions += [np.asarray(p) for p in batch.column("Mesh3D:vertex_positions").to_pylist()]
    assert sorted(frames) == [0, 1, 2, 5]
    assert sorted(stamps) == [BASE_NS + i * 33_333_333 for i in (0, 1, 2, 5)]
    first = positions[int(np.argmin(frames))]
    np.testing.assert_allclose(np.asarray(first.tolist()), avatar.body.vertices, atol=1e-6)


def test_downscale_keeps_the_aspect_ratio():
    image = np.zeros((1080, 1920, 3), np.uint8)
    assert downscale(image, 640).shape == (360, 640, 3)
    assert downscale(image, 0) is image and downscale(image, 4000) is image


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_serve_mode_binds_only_localhost(rclpy_context, tmp_path):
    grpc_port, web_port = _free_port(), _free_port()
    bridge = RerunBridge(context=rclpy_context, parameter_overrides=[
        Parameter("mode", value="serve"), Parameter("grpc_port", value=grpc_port),
        Parameter("web_port", value=web_port)])
    try:
        deadline = time.monotonic() + 15.0
        listening = []
        while time.monotonic() < deadline:
            sockets = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True).stdout.split("\n")
            listening = [line.split()[3] for line in sockets if line.strip()]
            if {f"127.0.0.1:{grpc_port}", f"127.0.0.1:{web_port}"} <= set(listening):
                break
            time.sleep(0.2)
        assert f"127.0.0.1:{grpc_port}" in listening and f"127.0.0.1:{web_port}" in listening
        for port in (grpc_port, web_port):
            assert not any(address.endswith(f":{port}") and not address.startswith("127.0.0.1")
                           for address in listening), f"port {port} bound beyond localhost: {listening}"
    finally:
        process = bridge.viewer_process
        bridge.destroy_node()
    assert process.poll() is not None, "the served viewer outlived the node"
