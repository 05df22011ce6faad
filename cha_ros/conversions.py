"""Message <-> array conversions (the only place that knows both sides).

Array fields are filled through array.array (≈100x faster than assigning numpy
arrays to rclpy sequence fields) and read back with np.frombuffer. Every `*_from_msg`
validates its input and raises ValueError with the reason.
"""
from __future__ import annotations

import array
import importlib
import struct
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image

from cha_core.avatar import Avatar, GarmentData, MeshData
from cha_core.body.kinematics import Skeleton
from cha_core.body.smplx_layout import NUM_BODY_JOINTS, NUM_HAND_JOINTS, SMPLX_BODY_JOINTS, SmplxParams
from cha_core.render.camera import Camera

MAX_IMAGE_PIXELS = 4096 * 4096
IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


def get_message(type_name: str):
    """Message class from 'pkg/msg/Type' or 'pkg/Type'."""
    parts = type_name.split("/")
    package, name = parts[0], parts[-1]
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _floats(values: np.ndarray) -> array.array:
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def _array(field, dtype) -> np.ndarray:
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=dtype).copy() if field.typecode else np.zeros(0, dtype)
    return np.asarray(field, dtype=dtype)


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_stamp_ns(data: bytes) -> int:
    """header.stamp (ns) of a serialized (CDR) message whose first field is a std_msgs/Header, read
    without deserializing it."""
    seconds, nanoseconds = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return seconds * 1_000_000_000 + nanoseconds


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


# --- images -----------------------------------------------------------------------

def image_to_array(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB array from an rgb8/bgr8/rgba8/bgra8/mono8 Image."""
    if msg.encoding not in IMAGE_CHANNELS:
        raise ValueError(f"unsupported image encoding {msg.encoding!r} (supported: "
                         f"{', '.join(IMAGE_CHANNELS)})")
    if msg.height == 0 or msg.width == 0:
        raise ValueError(f"image has zero size {msg.width}x{msg.height}")
    if msg.height * msg.width > MAX_IMAGE_PIXELS:
        raise ValueError(f"image of {msg.width}x{msg.height} exceeds the {MAX_IMAGE_PIXELS}-pixel limit")
    channels = IMAGE_CHANNELS[msg.encoding]
    if msg.step < msg.width * channels:
        raise ValueError(f"step {msg.step} is smaller than width*channels = {msg.width * channels}")
    if len(msg.data) != msg.step * msg.height:
        raise ValueError(f"data has {len(msg.data)} bytes, step*height = {msg.step * msg.height}")
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    pixels = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)
    if msg.encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    if msg.encoding.startswith("bgr"):
        pixels = pixels[..., 2::-1]
    return np.ascontiguousarray(pixels[..., :3])


def array_to_image(pixels: np.ndarray, stamp: Time | None = None, frame_id: str = "camera") -> Image:
    """rgb8 Image from an (H, W, 3) uint8 array."""
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 array, got {pixels.shape} {pixels.dtype}")
    msg = Image(height=pixels.shape[0], width=pixels.shape[1], encoding="rgb8", is_bigendian=0,
                step=pixels.shape[1] * 3)
    msg.data = np.ascontiguousarray(pixels).tobytes()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    return msg



def camera_info_to_msg(width: int, height: int, intrinsics: np.ndarray, stamp: Time | None = None,
                       frame_id: str = "camera"):
    """sensor_msgs/CameraInfo of an undistorted pinhole camera: K = intrinsics (3, 3), R = I, P = [K | 0]."""
    from sensor_msgs.msg import CameraInfo

    intrinsics = np.asarray(intrinsics, np.float64)
    if intrinsics.shape != (3, 3) or not np.all(np.isfinite(intrinsics)):
        raise ValueError(f"intrinsics must be a finite (3, 3) matrix, got {intrinsics.shape}")
    info = CameraInfo(height=int(height), width=int(width), distortion_model="plumb_bob")
    info.header.frame_id = frame_id
    if stamp is not None:
        info.header.stamp = stamp
    info.d = [0.0] * 5
    info.k = intrinsics.reshape(-1).tolist()
    info.r = np.eye(3).reshape(-1).tolist()
    info.p = np.hstack([intrinsics, np.zeros((3, 1))]).reshape(-1).tolist()
    return info

# --- body parameters --------------------------------------------------------------

def body_params_from_msg(msg) -> SmplxParams:
    """SmplxParams from cha_msgs/BodyParams; raises ValueError on wrong lengths or NaN/inf."""
    if msg.model not in ("smplx", ""):
        raise ValueError(f"BodyParams model {msg.model!r} is not 'smplx'")

    def field(name: str, length: int | None, shape=None, allow_empty=False):
        values = _array(getattr(msg, name), np.float32)
        if allow_empty and values.size == 0:
            return None
        if length is not None and values.size != length:
            raise ValueError(f"{name} has {values.size} values, expected {length}")
        return values.reshape(shape) if shape else values

    params = SmplxParams(
        betas=field("betas", None),
        global_orient=field("global_orient", 3),
        body_pose=field("body_pose", 3 * NUM_BODY_JOINTS, (NUM_BODY_JOINTS, 3)),
        transl=field("transl", 3),
        expression=field("expression", None),
        confidence=float(msg.confidence),
        gender=msg.gender or "neutral",
    )
    for name in ("jaw_pose", "leye_pose", "reye_pose"):
        value = field(name, 3, allow_empty=True)
        if value is not None:
            setattr(params, name, value)
    for name in ("left_hand_pose", "right_hand_pose"):
        value = field(name, 3 * NUM_HAND_JOINTS, (NUM_HAND_JOINTS, 3), allow_empty=True)
        if value is not None:
            setattr(params, name, value)
    confidence = field("joint_confidence", len(SMPLX_BODY_JOINTS), allow_empty=True)
    if confidence is not None:
        params.joint_confidence = confidence
    params.validate()
    return params


def body_params_to_msg(params: SmplxParams, stamp: Time | None = None, frame_id: str = "world",
                       camera_model: int = 0, weak_perspective=None, intrinsics=None):
    from cha_msgs.msg import BodyParams

    msg = BodyParams(model="smplx", gender=params.gender, camera_model=camera_model,
                     confidence=float(params.confidence))
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    for name in ("betas", "global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose",
                 "left_hand_pose", "right_hand_pose", "expression", "transl", "joint_confidence"):
        setattr(msg, name, _floats(getattr(params, name).reshape(-1)))
    if weak_perspective is not None:
        msg.weak_perspective = _floats(np.asarray(weak_perspective).reshape(3))
    if intrinsics is not None:
        msg.intrinsics = array.array("d", np.asarray(intrinsics, np.float64).reshape(9).tobytes())
    return msg


def viewer_camera(params_msg, camera_info) -> Camera | None:
    """The camera a pinhole cha_msgs/BodyParams was estimated in (its body is in that camera's
    optical frame: identity pose, its intrinsics), sized by a sensor_msgs/CameraInfo; None for
    other camera models or without a camera info of non-zero size."""
    if params_msg.camera_model != params_msg.CAMERA_PINHOLE or camera_info is None:
        return None
    if camera_info.width == 0 or camera_info.height == 0:
        return None
    intrinsics = _array(params_msg.intrinsics, np.float64)
    if intrinsics.size != 9 or not np.all(np.isfinite(intrinsics)):
        raise ValueError(f"pinhole body params need 9 finite intrinsics, got {intrinsics.size} values")
    return Camera(int(camera_info.width), int(camera_info.height), np.eye(3), np.zeros(3),
                  intrinsics=intrinsics.reshape(3, 3))


# --- meshes and avatars ------------------------------------------------------------

def mesh_to_msg(mesh: MeshData, frame_id: str = "canonical", stamp: Time | None = None):
    from cha_msgs.msg import TriangleMesh

    msg = TriangleMesh()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.vertices = _floats(mesh.vertices.reshape(-1))
    msg.faces = array.array("I", np.ascontiguousarray(mesh.faces, np.uint32).tobytes())
    if mesh.normals is not None:
        msg.normals = _floats(mesh.normals.reshape(-1))
    if mesh.labels is not None:
        msg.labels = array.array("i", np.ascontiguousarray(mesh.labels, np.int32).tobytes())
        msg.class_names = list(mesh.class_names)
    if mesh.skin_bones is not None:
        msg.skin_influences = mesh.skin_bones.shape[1]
        msg.skin_bones = array.array("H", np.ascontiguousarray(mesh.skin_bones, np.uint16).tobytes())
        msg.skin_weights = _floats(mesh.skin_weights.reshape(-1))
    return msg


def mesh_from_msg(msg, bone_count: int | None = None) -> MeshData:
    """MeshData from cha_msgs/TriangleMesh; raises ValueError if malformed."""
    vertices = _array(msg.vertices, np.float32)
    faces = _array(msg.faces, np.uint32)
    if vertices.size % 3 or faces.size % 3:
        raise ValueError(f"vertices ({vertices.size}) and faces ({faces.size}) must be multiples of 3")
    count = vertices.size // 3

    def optional(values, dtype, width):
        values = _array(values, dtype)
        if values.size == 0:
            return None
        if values.size != count * width:
            raise ValueError(f"per-vertex field has {values.size} values, expected {count * width}")
        return values.reshape(count, width) if width > 1 else values

    influences = int(msg.skin_influences)
    mesh = MeshData(vertices=vertices.reshape(count, 3), faces=faces.astype(np.int64).reshape(-1, 3),
                    normals=optional(msg.normals, np.float32, 3),
                    labels=optional(msg.labels, np.int32, 1), class_names=list(msg.class_names))
    if influences:
        bones = optional(msg.skin_bones, np.uint16, influences)
        weights = optional(msg.skin_weights, np.float32, influences)
        if bones is None or weights is None:
            raise ValueError(f"skin_influences is {influences} but skin arrays are empty")
        mesh.skin_bones = bones.astype(np.int64).reshape(count, influences)
        mesh.skin_weights = weights.reshape(count, influences)
    mesh.validate(bone_count)
    return mesh


def avatar_to_msg(avatar: Avatar, stamp: Time | None = None, frame_id: str = "canonical"):
    from cha_msgs.msg import AvatarModel, Garment

    msg = AvatarModel(avatar_id=avatar.avatar_id, version=avatar.version, body_model=avatar.body_model,
                      shape_names=list(avatar.shape_names), canonical_pose=avatar.canonical_pose,
                      bone_names=list(avatar.skeleton.names))
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.shape_values = _floats(np.asarray(avatar.shape_values))
    msg.bone_parents = array.array("i", avatar.skeleton.parents.astype(np.int32).tobytes())
    msg.bone_rest_transforms = _floats(avatar.skeleton.rest_transforms.reshape(-1))
    msg.body = mesh_to_msg(avatar.body, frame_id, stamp)
    for garment in avatar.garments:
        msg.garments.append(Garment(
            name=garment.name, garment_type=garment.garment_type, layer=garment.layer,
            mesh=mesh_to_msg(garment.mesh, frame_id, stamp), material_preset=garment.material_preset,
            density=garment.density, lame_mu=garment.lame_mu, lame_lambda=garment.lame_lambda,
            bending_stiffness=garment.bending_stiffness, thickness=garment.thickness))
    return msg


def avatar_from_msg(msg) -> Avatar:
    """Avatar from cha_msgs/AvatarModel; raises ValueError if malformed."""
    bones = len(msg.bone_names)
    if bones == 0:
        raise ValueError("AvatarModel has no skeleton")
    transforms = _array(msg.bone_rest_transforms, np.float32)
    if transforms.size != bones * 16:
        raise ValueError(f"bone_rest_transforms has {transforms.size} values, expected {bones * 16}")
    parents = _array(msg.bone_parents, np.int32)
    if parents.size != bones:
        raise ValueError(f"bone_parents has {parents.size} values, expected {bones}")
    skeleton = Skeleton(list(msg.bone_names), parents, transforms.reshape(bones, 4, 4))
    garments = [GarmentData(name=g.name, garment_type=g.garment_type, layer=g.layer,
                            mesh=mesh_from_msg(g.mesh, bones), material_preset=g.material_preset,
                            density=g.density, lame_mu=g.lame_mu, lame_lambda=g.lame_lambda,
                            bending_stiffness=g.bending_stiffness, thickness=g.thickness)
                for g in msg.garments]
    avatar = Avatar(avatar_id=msg.avatar_id, skeleton=skeleton, body=mesh_from_msg(msg.body, bones),
                    garments=garments, body_model=msg.body_model, shape_names=list(msg.shape_names),
                    shape_values=_array(msg.shape_values, np.float32), canonical_pose=msg.canonical_pose,
                    version=msg.version)
    avatar.validate()
    return avatar


def avatar_frame_to_msg(avatar: Avatar, frame_index: int, body_vertices: np.ndarray,
                        garment_vertices: list[np.ndarray], stage_names: list[str],
                        stage_ms: list[float], stamp: Time, frame_id: str = "world",
                        effects: list[str] | None = None):
    from cha_msgs.msg import AvatarFrame

    msg = AvatarFrame(avatar_id=avatar.avatar_id, avatar_version=avatar.version,
                      frame_index=frame_index, stage_names=list(stage_names),
                      effects=list(effects or []))
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.body_vertices = _floats(body_vertices.reshape(-1))
    offsets = np.cumsum([0] + [len(v) for v in garment_vertices[:-1]]) if garment_vertices else []
    msg.garment_vertex_offsets = array.array("I", np.asarray(offsets, np.uint32).tobytes())
    if garment_vertices:
        msg.garment_vertices = _floats(np.concatenate(garment_vertices).reshape(-1))
    msg.stage_ms = _floats(np.asarray(stage_ms))
    return msg


def avatar_frame_vertices(msg) -> tuple[np.ndarray, list[np.ndarray]]:
    """(body (N, 3), [garment (N_g, 3), ...]) from cha_msgs/AvatarFrame."""
    body = _array(msg.body_vertices, np.float32)
    garments = _array(msg.garment_vertices, np.float32)
    if body.size % 3 or garments.size % 3:
        raise ValueError("vertex arrays must be multiples of 3")
    garments = garments.reshape(-1, 3)
    offsets = list(_array(msg.garment_vertex_offsets, np.uint32)) + [len(garments)]
    return body.reshape(-1, 3), [garments[a:b] for a, b in zip(offsets[:-1], offsets[1:])]


# --- keyframe sets -------------------------------------------------------------------

@dataclass
class KeyframeInputs:
    """The reconstruction inputs of a KeyframeSet (F frames, square crops around the body).

    images (F, S, S, 3) uint8; cameras: F pinhole Cameras of the crops (camera frame = world:
    the body parameters are in the camera's optical frame); global_orient (F, 3), body_pose
    (F, 21, 3) axis-angle rad; transl (F, 3) metres.
    """

    images: np.ndarray
    cameras: list
    global_orient: np.ndarray
    body_pose: np.ndarray
    transl: np.ndarray


def keyframe_inputs_from_msg(msg, assumed_vertical_fov_deg: float | None = None) -> KeyframeInputs:
    """KeyframeInputs from cha_msgs/KeyframeSet; raises ValueError if malformed.

    Each image is cropped to the largest square (side min(W, H)) centred as near as the image
    allows on the projected body root, and its intrinsics shifted by the crop offset. The
    intrinsics come from the camera info (K), else from a pinhole BodyParams, else (a camera
    without CameraInfo whose HPS published weak perspective) the K of assumed_vertical_fov_deg
    that the HPS backend placed the body with; None rejects such a frame.
    """

    count = len(msg.images)
    if count == 0:
        raise ValueError("keyframe set has no images")
    if len(msg.body_params) != count or len(msg.camera_infos) != count:
        raise ValueError(f"keyframe set arrays differ in length: {count} images, {len(msg.body_params)} body "
                         f"params, {len(msg.camera_infos)} camera infos")
    pixels = [image_to_array(image) for image in msg.images]
    if len({image.shape for image in pixels}) != 1:
        raise ValueError(f"keyframe images differ in size: {sorted({image.shape[:2] for image in pixels})}")
    height, width = pixels[0].shape[:2]
    side = min(height, width)
    images, cameras, poses = [], [], []
    for index, (image, info, params_msg) in enumerate(zip(pixels, msg.camera_infos, msg.body_params)):
        params = body_params_from_msg(params_msg)
        intrinsics = _array(info.k, np.float64)
        if not intrinsics.size or not np.any(intrinsics):
            if params_msg.camera_model == params_msg.CAMERA_PINHOLE:
                intrinsics = _array(params_msg.intrinsics, np.float64)
            elif assumed_vertical_fov_deg is not None:
                from cha_core.hps.mediapipe_backend import assumed_intrinsics

                intrinsics = assumed_intrinsics(width, height, assumed_vertical_fov_deg).ravel()
            else:
                raise ValueError(f"frame {index} has neither a camera info K nor pinhole body parameters "
                                 "(and no assumed field of view)")
        if intrinsics.size != 9 or not np.all(np.isfinite(intrinsics)):
            raise ValueError(f"frame {index} intrinsics must be 9 finite values, got {intrinsics.size}")
        if info.width and (info.width, info.height) != (width, height):
            raise ValueError(f"frame {index} camera info is {info.width}x{info.height}, image {width}x{height}")
        intrinsics = intrinsics.reshape(3, 3).copy()
        depth = float(params.transl[2])
        if not depth > 0:
            raise ValueError(f"frame {index} body root is not in front of the camera (z = {depth:.3f} m)")
        centre = intrinsics @ (params.transl.astype(np.float64) / depth)
        left = int(np.clip(round(centre[0] - side / 2), 0, width - side))
        top = int(np.clip(round(centre[1] - side / 2), 0, height - side))
        intrinsics[0, 2] -= left
        intrinsics[1, 2] -= top
        images.append(image[top:top + side, left:left + side])
        cameras.append(Camera(side, side, np.eye(3), np.zeros(3), intrinsics=intrinsics))
        poses.append(params)
    return KeyframeInputs(np.stack(images), cameras, np.stack([p.global_orient for p in poses]),
                          np.stack([p.body_pose for p in poses]), np.stack([p.transl for p in poses]))
