"""Message <-> array conversions: round trips and rejection of malformed messages."""
import array

import numpy as np
import pytest

from cha_core.avatar import Avatar, GarmentData, MeshData
from cha_core.body.kinematics import Skeleton
from cha_core.body.smplx_layout import SmplxParams

conversions = pytest.importorskip("cha_ros.conversions")


def small_avatar() -> Avatar:
    rest = np.tile(np.eye(4), (2, 1, 1))
    rest[1, :3, 3] = [0.0, 0.5, 0.0]
    skeleton = Skeleton(["root", "arm"], [-1, 0], rest)
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    bones = np.array([[0, 1], [0, 1], [1, 0], [1, 0]])
    weights = np.array([[1, 0], [0.5, 0.5], [1, 0], [1, 0]], np.float32)
    body = MeshData(vertices, faces, skin_bones=bones, skin_weights=weights,
                    labels=np.array([0, 1, 1, 0], np.int32), class_names=["skin", "hair"])
    garment = GarmentData("tshirt", "tshirt", MeshData(vertices + 0.01, faces, skin_bones=bones,
                                                       skin_weights=weights), layer=1)
    return Avatar("test", skeleton, body, [garment], shape_names=["height"],
                  shape_values=np.array([0.5], np.float32))


def test_image_round_trip_and_bgr():
    pixels = np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    msg = conversions.array_to_image(pixels)
    np.testing.assert_array_equal(conversions.image_to_array(msg), pixels)
    msg.encoding = "bgr8"
    np.testing.assert_array_equal(conversions.image_to_array(msg), pixels[..., ::-1])


@pytest.mark.parametrize("change, reason", [
    (dict(encoding="32FC1"), "unsupported image encoding"),
    (dict(step=5), "step"),
    (dict(height=0), "zero size"),
    (dict(height=20000, width=20000, step=60000), "exceeds"),
    (dict(data=b"\0" * 10), "bytes"),
])
def test_malformed_images_are_rejected(change, reason):
    msg = conversions.array_to_image(np.zeros((4, 6, 3), np.uint8))
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(ValueError, match=reason):
        conversions.image_to_array(msg)


def test_body_params_round_trip():
    rng = np.random.default_rng(1)
    params = SmplxParams(betas=rng.normal(size=10).astype(np.float32),
                         body_pose=rng.normal(size=(21, 3)).astype(np.float32),
                         transl=np.array([0.1, 0.2, 3.0], np.float32))
    msg = conversions.body_params_to_msg(params, weak_perspective=[1.0, 0.0, 0.1])
    back = conversions.body_params_from_msg(msg)
    np.testing.assert_allclose(back.body_pose, params.body_pose)
    np.testing.assert_allclose(back.transl, params.transl)


@pytest.mark.parametrize("field, values, reason", [
    ("body_pose", np.zeros(60), "body_pose has 60 values"),
    ("global_orient", [0.0, np.nan, 0.0], "NaN or inf"),
    ("transl", [0.0, np.inf, 0.0], "NaN or inf"),
    ("joint_confidence", np.ones(5), "joint_confidence has 5"),
])
def test_malformed_body_params_are_rejected(field, values, reason):
    msg = conversions.body_params_to_msg(SmplxParams())
    setattr(msg, field, array.array("f", np.asarray(values, np.float32).tobytes()))
    with pytest.raises(ValueError, match=reason):
        conversions.body_params_from_msg(msg)


def test_avatar_round_trip_through_message():
    avatar = small_avatar()
    back = conversions.avatar_from_msg(conversions.avatar_to_msg(avatar))
    np.testing.assert_allclose(back.body.vertices, avatar.body.vertices)
    np.testing.assert_array_equal(back.body.skin_bones, avatar.body.skin_bones)
    np.testing.assert_allclose(back.skeleton.rest_transforms, avatar.skeleton.rest_transforms)
    assert back.garments[0].name == "tshirt" and back.garments[0].layer == 1
    assert back.body.class_names == ["skin", "hair"]


def test_mesh_with_out_of_range_face_is_rejected():
    msg = conversions.mesh_to_msg(small_avatar().body)
    msg.faces = array.array("I", [0, 1, 9])
    with pytest.raises(ValueError, match="face indices"):
        conversions.mesh_from_msg(msg)


def test_avatar_frame_round_trip():
    avatar = small_avatar()
    body = np.ones((4, 3), np.float32)
    garments = [np.zeros((4, 3), np.float32), np.full((2, 3), 2.0, np.float32)]
    msg = conversions.avatar_frame_to_msg(avatar, 7, body, garments, ["body_driver"], [1.5],
                                          conversions.ns_to_stamp(1_500_000_000))
    body_back, garments_back = conversions.avatar_frame_vertices(msg)
    np.testing.assert_array_equal(body_back, body)
    assert [g.shape for g in garments_back] == [(4, 3), (2, 3)]
    assert conversions.stamp_to_ns(msg.header.stamp) == 1_500_000_000


def test_avatar_file_round_trip(tmp_path):
    from cha_core.avatar import load_avatar, save_avatar

    avatar = small_avatar()
    back = load_avatar(save_avatar(avatar, tmp_path / "a.npz"))
    np.testing.assert_allclose(back.garments[0].mesh.vertices, avatar.garments[0].mesh.vertices)
    assert back.shape_names == ["height"] and back.skeleton.names == ["root", "arm"]


def test_viewer_camera_of_pinhole_body_params_sized_by_the_camera_info():
    from cha_msgs.msg import BodyParams
    from sensor_msgs.msg import CameraInfo


    intrinsics = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    pinhole = conversions.body_params_to_msg(SmplxParams(), camera_model=BodyParams.CAMERA_PINHOLE, intrinsics=intrinsics)
    info = CameraInfo(width=640, height=480)
    camera = conversions.viewer_camera(pinhole, info)
    assert (camera.width, camera.height) == (640, 480) and np.allclose(camera.intrinsics, intrinsics)
    pixels, depth = camera.project(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]]))  # optical frame: identity pose
    assert np.allclose(pixels, [[320.0, 240.0], [570.0, 115.0]]) and np.allclose(depth, 2.0)
    assert conversions.viewer_camera(pinhole, None) is None and conversions.viewer_camera(pinhole, CameraInfo()) is None
    assert conversions.viewer_camera(conversions.body_params_to_msg(SmplxParams()), info) is None  # no camera model: a world frame
    pinhole.intrinsics = array.array("d", [500.0, 0.0, 320.0])
    with pytest.raises(ValueError, match="9 finite intrinsics"):
        conversions.viewer_camera(pinhole, info)
