"""rerun_bridge node in-process: preview and real avatar, frames, camera images, keyframes and
diagnostics -> an .rrd file with its layout."""
from __future__ import annotations

import socket
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest

from helpers import ARM_FRAME_BASE_NS as BASE_NS, arm_frame, make_arm_avatar, rrd_rows, spin_until
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from cha_core.body.smplx_layout import SmplxParams
from cha_ros.conversions import array_to_image, avatar_to_msg, body_params_to_msg, get_message, \
    mesh_to_msg, ns_to_stamp
from cha_ros.node_tools import LATCHED, NEWEST_ONLY
from cha_ros.rerun_bridge import RerunBridge
from cha_ros.rerun_scene import downscale

AvatarModel = get_message("cha_msgs/AvatarModel")
AvatarFrame = get_message("cha_msgs/AvatarFrame")
KeyframeSet = get_message("cha_msgs/KeyframeSet")
FRAMES = 8
PREVIEW_FRAMES = 3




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


def _view_names(path) -> list[str]:
    """Display names of the views of the blueprints sent, in log order (each send names all its views)."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(path))
    names = []
    for store in reader.blueprints():
        for chunk in reader.store(store=store).stream().to_chunks():
            batch = chunk.to_record_batch()
            if "ViewBlueprint:display_name" in batch.schema.names:
                names += zip(batch.column("log_time").cast("int64").to_pylist(),
                             batch.column("ViewBlueprint:display_name").to_pylist())
    return [name[0] for _, name in sorted(names)]


def _camera_info(width: int, height: int, focal: float):
    from sensor_msgs.msg import CameraInfo

    info = CameraInfo(width=width, height=height)
    info.k = [focal, 0.0, width / 2, 0.0, focal, height / 2, 0.0, 0.0, 1.0]
    return info


def _progress(stage: str, progress: str):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    return DiagnosticArray(status=[DiagnosticStatus(name=f"/{stage}", message="working", values=[
        KeyValue(key="stage", value=stage), KeyValue(key="progress", value=progress)])])


def test_session_is_saved_with_layout_compressed_images_and_topology_once(rclpy_context, executor, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CameraInfo

    from cha_ros.image_codec import decode_jpeg

    output = tmp_path / "demo.rrd"
    bridge = RerunBridge(context=rclpy_context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("image_max_side", value=320),
        Parameter("image_rate_hz", value=0.0), Parameter("mesh_rate_hz", value=0.0)])
    executor.add_node(bridge)
    probe = Node("probe", context=rclpy_context)
    executor.add_node(probe)
    avatar_pub = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    preview_pub = probe.create_publisher(AvatarModel, "preview_avatar", LATCHED)
    frame_pub = probe.create_publisher(AvatarFrame, "avatar_frame", NEWEST_ONLY)
    image_pub = probe.create_publisher(Image, "camera/image_raw", NEWEST_ONLY)
    info_pub = probe.create_publisher(CameraInfo, "camera/camera_info", NEWEST_ONLY)
    keyframe_pub = probe.create_publisher(KeyframeSet, "keyframes", LATCHED)
    labelled_pub = probe.create_publisher(get_message("cha_msgs/TriangleMesh"), "labelled_mesh", LATCHED)
    diagnostics_pub = probe.create_publisher(DiagnosticArray, "/diagnostics", 10)
    publishers = (avatar_pub, preview_pub, frame_pub, image_pub, info_pub, keyframe_pub, labelled_pub)
    assert spin_until(executor, lambda: min(p.get_subscription_count() for p in publishers) > 0)
    avatar = make_arm_avatar()
    preview = replace(avatar, avatar_id="preview-arm", garments=[])
    info_pub.publish(_camera_info(640, 480, 500.0))
    preview_pub.publish(avatar_to_msg(preview))
    assert spin_until(executor, lambda: ("preview-arm", 1) in bridge.scene.models)
    diagnostics_pub.publish(_progress("recon", "40"))
    assert spin_until(executor, lambda: bridge.scene.status_text == "building avatar: recon 40 %")
    frame_index = 0
    for _ in range(PREVIEW_FRAMES):
        image_pub.publish(array_to_image(np.full((480, 640, 3), 100, np.uint8), ns_to_stamp(BASE_NS + frame_index)))
        frame_pub.publish(arm_frame(preview, frame_index))
        frame_index += 1
        assert spin_until(executor, lambda: bridge.logged_frames == frame_index), f"preview frame {frame_index}"
    avatar_pub.publish(avatar_to_msg(avatar))
    assert spin_until(executor, lambda: bridge.scene.real_avatar == ("arm", 1))
    assert ("preview-arm", 1) not in bridge.scene.models
    labels = (avatar.body.vertices[:, 0] > 0).astype(np.int32)
    labelled_pub.publish(mesh_to_msg(replace(avatar.body, labels=labels, class_names=["skin", "upper_garment"])))
    keyframe_pub.publish(_keyframes())
    assert spin_until(executor, lambda: bridge.scene.has_keyframes and bridge.scene.has_canonical)
    for _ in range(FRAMES):
        image_pub.publish(array_to_image(np.full((480, 640, 3), 100, np.uint8), ns_to_stamp(BASE_NS + frame_index)))
        frame_pub.publish(arm_frame(avatar, frame_index))
        frame_index += 1
        assert spin_until(executor, lambda: bridge.logged_frames == frame_index), f"frame {frame_index} not logged"
    frame_pub.publish(arm_frame(preview, frame_index))  # the preview is gone once the avatar is there
    assert spin_until(executor, lambda: bridge.diagnostics.dropped == 1)
    rate = bridge.recording_rate()
    assert rate is not None and rate[0] > 0 and rate[2] == pytest.approx(60.0 * rate[0] / 1e6 / rate[1])
    executor.remove_node(bridge)
    bridge.destroy_node()

    rows, _, columns = _read_rrd(output)
    total = PREVIEW_FRAMES + FRAMES
    # Topology once per avatar (the preview's, then the avatar's), positions and normals every frame.
    assert len(rrd_rows(output, "/world/avatar/body", "Mesh3D:triangle_indices")) == 2
    assert len(rrd_rows(output, "/world/avatar/body", "Mesh3D:vertex_positions")) == total
    assert len(rrd_rows(output, "/world/avatar/body", "Mesh3D:vertex_normals")) == total
    assert len(rrd_rows(output, "/world/avatar/garments/sleeve", "Mesh3D:triangle_indices")) == 1
    assert len(rrd_rows(output, "/world/avatar/garments/sleeve", "Mesh3D:vertex_positions")) == FRAMES
    assert "Clear:is_recursive" in columns["/world/avatar"]  # the preview is cleared for the avatar
    # JPEG images at the downscaled size; the pinhole's K scaled to it.
    blobs = rrd_rows(output, "/world/camera/image", "EncodedImage:blob")
    assert len(blobs) >= total - 2  # newest-only: an image may replace the one before
    assert rrd_rows(output, "/world/camera/image", "EncodedImage:media_type")[0] == "image/jpeg"
    decoded = decode_jpeg(bytes(np.asarray(blobs[0], np.uint8)))
    assert decoded.shape == (240, 320, 3) and np.abs(decoded.astype(int) - 100).max() <= 2
    image_from_camera = np.asarray(rrd_rows(output, "/world/camera", "Pinhole:image_from_camera")[-1])
    np.testing.assert_allclose(image_from_camera.reshape(3, 3).T,  # column-major
                               [[250, 0, 160], [0, 250, 120], [0, 0, 1]])
    # One timing plot: a named series per stage, a value per frame.
    assert rrd_rows(output, "/timings/hps", "SeriesLines:names") == ["hps"]
    assert rows["/timings/hps"] == total + 1 and rows["/timings/body_driver"] == total + 1
    statuses = [text for text in rrd_rows(output, "/status", "TextDocument:text")]
    assert statuses[0] == "waiting for the avatar" and "building avatar: recon 40 %" in statuses
    assert statuses[-1].startswith("avatar arm v1: body and 1 garments (sleeve)")
    log = rrd_rows(output, "/diagnostics", "TextLog:text")
    assert any(line.startswith("viewer: preview body preview-arm") for line in log)
    assert any(line.startswith("viewer: 3 keyframes") for line in log)
    assert "/recon: working" in log
    assert len(rrd_rows(output, "/keyframes/images", "EncodedImage:blob")) == 1
    assert rows["/canonical/labelled_mesh"] == 1 and "Mesh3D:vertex_colors" in columns["/canonical/labelled_mesh"]
    # The layout: no keyframe or canonical panels until they exist, then one of each (a send each).
    views = _view_names(output)
    main_views = {"camera + avatar", "stage timings (ms)", "avatar 3D", "status", "diagnostics"}
    assert set(views[:5]) == main_views and views.count("camera + avatar") == 3
    assert views[-7:].count("keyframes") == 1 and views[-7:].count("canonical mesh") == 1


def test_frame_numbers_and_stamps_are_the_time_axes(rclpy_context, executor, tmp_path):
    import rerun as rr

    output = tmp_path / "frames.rrd"
    bridge = RerunBridge(context=rclpy_context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("log_images", value=False),
        Parameter("mesh_rate_hz", value=0.0)])
    executor.add_node(bridge)
    probe = Node("probe", context=rclpy_context)
    executor.add_node(probe)
    avatar_pub = probe.create_publisher(AvatarModel, "avatar", LATCHED)
    frame_pub = probe.create_publisher(AvatarFrame, "avatar_frame", NEWEST_ONLY)
    assert spin_until(executor, lambda: frame_pub.get_subscription_count() > 0)
    avatar = make_arm_avatar()
    avatar_pub.publish(avatar_to_msg(avatar))
    assert spin_until(executor, lambda: bridge.scene.real_avatar is not None)
    for index in (0, 1, 2, 5):
        frame_pub.publish(arm_frame(avatar, index))
        assert spin_until(executor, lambda: bridge.scene.frame_index == index and bridge.logged_frames > 0)
    executor.remove_node(bridge)
    bridge.destroy_node()
    store = rr.chunk.RrdReader(str(output)).store()
    frames, stamps, positions = [], [], []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == "/world/avatar/body":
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
