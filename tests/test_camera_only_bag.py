"""Bags as users have them: camera topics only (MediaPipe estimates the body), no CameraInfo."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from cha_ros.bag import BagReader, BagWriter
from cha_ros.launcher import build_specs, recorded_body_topics

REPO = Path(__file__).resolve().parent.parent


def rendered_person_frames(count: int) -> list[np.ndarray]:
    """The default anny body in an A-pose, turning, rendered at 256x256 (a person MediaPipe finds)."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.data.subjects import a_pose_params
    from cha_core.drive.poser import AvatarPoser
    from cha_core.render import AppearanceSampler, Mesh, Renderer, orbit_camera

    avatar = make_body_avatar(None, "camera-only")
    body, _ = AvatarPoser(avatar).pose(a_pose_params())
    appearance = AppearanceSampler(3).sample()
    with Renderer() as renderer:
        return [renderer.render([Mesh(body, avatar.body.faces)], orbit_camera(np.array([0.0, -0.1, 0.0]), yaw, 2.6,
                                                                             256, 256), appearance,
                                channels=("rgb",)).rgb for yaw in np.linspace(-0.4, 0.4, count)]


def write_camera_bag(path: Path, frames: list[np.ndarray], body_params: bool = False) -> None:
    from cha_core.body.smplx_layout import SmplxParams
    from cha_ros.conversions import array_to_image, body_params_to_msg

    topics = {"/camera/image_raw": ("sensor_msgs/msg/Image", "default")}
    if body_params:
        topics["/recorded/body_params"] = ("cha_msgs/msg/BodyParams", "default")
    writer = BagWriter(path, topics)
    for index, frame in enumerate(frames):
        stamp_ns = 1_000_000_000 + index * 200_000_000
        image = array_to_image(frame)
        image.header.stamp.sec, image.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        image.header.frame_id = "camera"
        writer.write_message("/camera/image_raw", image, stamp_ns)
        if body_params:
            writer.write_message("/recorded/body_params", body_params_to_msg(SmplxParams(), image.header.stamp),
                                 stamp_ns)
    writer.close()


def hps_backend(specs) -> str:
    hps = [spec for spec in specs if spec.name == "hps"]
    assert len(hps) == 1
    return next(arg.split(":=")[1] for arg in hps[0].argv if arg.startswith("backend:="))


def test_the_bag_decides_between_replay_and_mediapipe(tmp_path):
    frames = [np.full((32, 32, 3), value, np.uint8) for value in (10, 20)]
    write_camera_bag(tmp_path / "camera_only", frames)
    write_camera_bag(tmp_path / "with_params", frames, body_params=True)
    assert recorded_body_topics(str(tmp_path / "camera_only")) == []
    assert recorded_body_topics(str(tmp_path / "with_params")) == ["/recorded/body_params"]
    graph = yaml.safe_load((REPO / "config" / "graph_demo.yaml").read_text())
    assert hps_backend(build_specs(graph, bag="b", recorded_body=False)) == "mediapipe"
    assert hps_backend(build_specs(graph, bag="b", recorded_body=True)) == "replay"
    assert hps_backend(build_specs(graph, camera_topic="/cam")) == "mediapipe"


def test_keyframes_without_camera_info_use_the_assumed_field_of_view():
    from cha_msgs.msg import BodyParams, KeyframeSet
    from sensor_msgs.msg import CameraInfo

    from cha_core.body.smplx_layout import SmplxParams
    from cha_core.hps.mediapipe_backend import assumed_intrinsics
    from cha_ros.conversions import array_to_image, body_params_to_msg, keyframe_inputs_from_msg

    msg = KeyframeSet()
    params = SmplxParams()
    params.transl[:] = (0.0, 0.0, 3.0)
    for _ in range(2):
        msg.images.append(array_to_image(np.full((64, 64, 3), 90, np.uint8)))
        msg.camera_infos.append(CameraInfo())
        msg.body_params.append(body_params_to_msg(params, camera_model=BodyParams.CAMERA_WEAK_PERSPECTIVE,
                                                  weak_perspective=[1.0, 0.0, 0.0]))
        msg.source_indices.append(0)
        msg.yaw.append(0.0)
        msg.reasons.append("test")
    with pytest.raises(ValueError, match="neither a camera info K nor pinhole"):
        keyframe_inputs_from_msg(msg)
    inputs = keyframe_inputs_from_msg(msg, assumed_vertical_fov_deg=50.0)
    np.testing.assert_allclose(inputs.cameras[0].intrinsics, assumed_intrinsics(64, 64, 50.0))


@pytest.mark.ros
def test_camera_only_bag_gets_body_parameters_from_mediapipe(tmp_path, ros_env):
    bag = tmp_path / "camera_only"
    write_camera_bag(bag, rendered_person_frames(4))
    recorded = tmp_path / "recorded"
    graph = {"grace_s": 2.0, "nodes": [
        {"name": "bag_player", "module": "cha_ros.bag_player", "when": "bag", "exit_ends_graph": True,
         "params": {"bag": "${bag}", "start_delay_s": 0.5, "rate": 0.5,
                    "wait_for_subscribers": ["/camera/image_raw", "/body_params"], "wait_timeout_s": 60.0}},
        {"name": "hps", "module": "cha_ros.hps_node", "when": "recorded_body",
         "params": {"backend": "replay"}},
        {"name": "hps", "module": "cha_ros.hps_node", "when": "estimated_body",
         "params": {"backend": "mediapipe"}},
        {"name": "recorder", "module": "cha_ros.recorder",
         "params": {"output": str(recorded), "topics": ["/body_params"]}}]}
    graph_path = tmp_path / "graph.yaml"
    graph_path.write_text(yaml.safe_dump(graph))
    result = subprocess.run([sys.executable, "-m", "cha_ros.cli", "launch", str(graph_path), "--bag", str(bag),
                             "--timeout", "150"], cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=200)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "has no recorded body parameters (camera topics only)" in result.stdout
    messages = [BagReader.deserialize(type_name, raw) for _, type_name, _, raw in BagReader(recorded).messages()]
    assert messages, result.stdout[-3000:]
    for msg in messages:
        # Square images without CameraInfo: weak perspective, the body in front of the camera.
        assert msg.camera_model == msg.CAMERA_WEAK_PERSPECTIVE and msg.weak_perspective[0] > 0
        assert 1.0 < msg.transl[2] < 6.0
