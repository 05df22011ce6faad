"""Structure-aware hostile messages for every topic the graph's nodes subscribe to
(hypothesis strategies), shared by `cha bench fuzz` and tests/test_fuzz_nodes.py.

Each message starts as a small valid message of its type (an 8x6 image, SMPL-X parameters, a
skinned tetrahedron, a two-bone avatar, ...) and gets 0-3 mutations. A mutation walks the
message's field types (rclpy's get_fields_and_field_types) to one field, nested messages and
sequences of messages included, and replaces it by a hostile value of that type: wrong sizes
and offsets, NaN/inf/extreme floats, huge and empty arrays, unicode and long strings, integer
limits. Named fields get the hostile values that matter for them: image encodings, stale or
invalid stamps, avatar versions that mismatch the current avatar. `/avatar_edit` gets its own
strategy: malformed JSON/YAML, YAML bombs, deep nesting, paths that leave the store directory.

Big arrays come from numpy with a drawn seed (hypothesis only draws the size and the seed).
"""
from __future__ import annotations

import array
import copy
import re

import numpy as np
from hypothesis import strategies as st

from cha_core.avatar import Avatar, GarmentData, MeshData
from cha_core.body.kinematics import Skeleton
from cha_core.body.smplx_layout import SmplxParams
from cha_ros.conversions import (array_to_image, avatar_frame_to_msg, avatar_to_msg, body_params_to_msg,
                                 get_message, mesh_to_msg, ns_to_stamp)

FUZZ_AVATAR_ID = "fuzz"
FRAME_NS = 33_333_333
HUGE_SIZES = (10_000, 100_000, 100_000, 1_000_000)
"""Element counts of 'huge' arrays (1e6 float32 = 4 MB, within the 16 MB shared-memory segment)."""

TYPECODES = {"float": "f", "double": "d", "int8": "b", "uint8": "B", "octet": "B", "int16": "h",
             "uint16": "H", "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q"}
INT_RANGES = {"int8": (-2**7, 2**7 - 1), "uint8": (0, 2**8 - 1), "octet": (0, 2**8 - 1),
              "int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-2**31, 2**31 - 1),
              "uint32": (0, 2**32 - 1), "int64": (-2**63, 2**63 - 1), "uint64": (0, 2**64 - 1)}
TYPECODES_DTYPES = {"int8": np.int8, "uint8": np.uint8, "octet": np.uint8, "int16": np.int16, "uint16": np.uint16,
                    "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64}
EXTREME_FLOATS = (float("nan"), float("inf"), float("-inf"), 0.0, -0.0, -1.0, 1e-45, 3.0e38, -3.0e38)
BAD_ENCODINGS = ("32FC1", "16UC1", "yuv422", "bayer_rggb8", "RGB8", "rgb8 ", "", "rgb8\u200b", "ß", "jpeg")
GOOD_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40)
LONG_TEXT = st.integers(1_000, 100_000).map(lambda n: ("ü€𝄞a" * n)[:n])
FIXED_ARRAY = re.compile(r"^(\w+)\[(\d+)\]$")
SEQUENCE = re.compile(r"^sequence<([\w/]+)(?:, \d+)?>$")


# --- small valid messages ------------------------------------------------------------

def valid_image(stamp_ns: int = FRAME_NS, height: int = 8, width: int = 6):
    return array_to_image(np.full((height, width, 3), 100, np.uint8), ns_to_stamp(stamp_ns))


def valid_camera_info(stamp_ns: int = FRAME_NS, height: int = 8, width: int = 6):
    info = get_message("sensor_msgs/CameraInfo")(width=width, height=height,
                                                  k=[500.0, 0.0, width / 2, 0.0, 500.0, height / 2, 0.0, 0.0, 1.0])
    info.header.stamp = ns_to_stamp(stamp_ns)
    return info


def valid_body_params(stamp_ns: int = FRAME_NS):
    params = SmplxParams(confidence=0.9)
    params.global_orient = np.array([np.pi, 0.0, 0.0], np.float32)
    params.transl = np.array([0.0, 0.0, 2.5], np.float32)
    return body_params_to_msg(params, ns_to_stamp(stamp_ns), frame_id="camera")


def tetrahedron(offset: float = 0.0, labels: bool = False) -> MeshData:
    """A tetrahedron skinned to bone 1 (labels: vertex classes 0/1 named body/tshirt)."""
    vertices = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3]], np.float32) + offset
    return MeshData(vertices=vertices, faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
                    labels=np.array([0, 0, 1, 1], np.int32) if labels else None,
                    class_names=["body", "tshirt"] if labels else [],
                    skin_bones=np.ones((4, 1), np.int64), skin_weights=np.ones((4, 1), np.float32))


def valid_avatar(version: int = 1) -> Avatar:
    skeleton = Skeleton(["root", "spine"], np.array([-1, 0], np.int32), np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)))
    return Avatar(avatar_id=FUZZ_AVATAR_ID, skeleton=skeleton, body=tetrahedron(),
                  garments=[GarmentData(name="tshirt", garment_type="tshirt", mesh=tetrahedron(0.01))],
                  version=version)


def valid_keyframes(count: int = 2):
    keyframes = get_message("cha_msgs/KeyframeSet")()
    keyframes.header.stamp = ns_to_stamp(FRAME_NS)
    for index in range(count):
        stamp = (index + 1) * FRAME_NS
        keyframes.images.append(valid_image(stamp))
        keyframes.camera_infos.append(valid_camera_info(stamp))
        keyframes.body_params.append(valid_body_params(stamp))
        keyframes.source_stamps.append(ns_to_stamp(stamp))
    keyframes.source_indices = array.array("I", range(count))
    keyframes.yaw = array.array("f", np.linspace(0.0, 3.0, count, dtype=np.float32).tobytes())
    keyframes.reasons = [f"frame {index}" for index in range(count)]
    keyframes.max_gap = 3.0
    return keyframes


def valid_avatar_frame():
    avatar = valid_avatar()
    return avatar_frame_to_msg(avatar, 1, avatar.body.vertices, [avatar.garments[0].mesh.vertices],
                               ["skinning"], [1.0], ns_to_stamp(FRAME_NS))


VALID_MESSAGES = {
    "sensor_msgs/Image": valid_image,
    "sensor_msgs/CameraInfo": valid_camera_info,
    "cha_msgs/BodyParams": valid_body_params,
    "cha_msgs/TriangleMesh": lambda: mesh_to_msg(tetrahedron(labels=True)),
    "cha_msgs/AvatarModel": lambda: avatar_to_msg(valid_avatar(), ns_to_stamp(FRAME_NS)),
    "cha_msgs/KeyframeSet": valid_keyframes,
    "cha_msgs/AvatarFrame": valid_avatar_frame,
}
"""A builder of one small valid message per fuzzed type."""


# --- hostile values by field type ------------------------------------------------------

@st.composite
def hostile_array(draw, element: str, good_size: int) -> np.ndarray:
    """An array of ROS element type `element` ('float', 'uint32', ...): its size or values wrong."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(("good", "empty", "short", "long", "off_by_one", "huge", "special", "limits")))
    size = {"good": good_size, "empty": 0, "short": max(good_size - draw(st.integers(1, 8)), 0),
            "long": good_size + draw(st.integers(1, 64)), "off_by_one": good_size + draw(st.sampled_from((-1, 1))),
            "huge": draw(st.sampled_from(HUGE_SIZES))}.get(kind, max(good_size, 1))
    size = max(size, 0)
    if element in ("float", "double"):
        values = rng.normal(0.0, 1.0, size)
        if kind in ("special", "limits") and size:
            positions = rng.integers(0, size, draw(st.integers(1, 4)))
            values[positions] = draw(st.sampled_from(EXTREME_FLOATS))
        return values.astype(np.float32 if element == "float" else np.float64)
    low, high = INT_RANGES[element]
    if kind == "limits":
        return rng.choice(np.array([low, high, 0, 1, max(low, -1)], dtype=object), size).astype(TYPECODES_DTYPES[element])
    # Small non-negative values index small meshes and skeletons: in range or just past the end.
    values = rng.integers(max(low, 0), min(high, max(good_size, 8)) + 1, size)
    return values.astype(TYPECODES_DTYPES[element])



def hostile_stamp(draw):
    stamp_type = get_message("builtin_interfaces/Time")
    kind = draw(st.sampled_from(("zero", "stale", "future", "negative", "bad_nanosec", "random")))
    sec = {"zero": 0, "stale": draw(st.integers(1, 1000)), "future": 2**31 - 1, "negative": -draw(st.integers(1, 2**31)),
           "bad_nanosec": 1, "random": draw(st.integers(-2**31, 2**31 - 1))}[kind]
    nanosec = draw(st.integers(10**9, 2**32 - 1)) if kind == "bad_nanosec" else draw(st.integers(0, 10**9 - 1))
    return stamp_type(sec=sec, nanosec=nanosec)


def hostile_scalar(draw, type_name: str, field: str):
    if field in ("version", "avatar_version"):
        return draw(st.sampled_from((0, 1, 2, 2**31, 2**32 - 1)))
    if type_name in INT_RANGES:
        low, high = INT_RANGES[type_name]
        return draw(st.one_of(st.sampled_from((low, high, 0, 1, max(low, -1))), st.integers(low, high)))
    if type_name in ("float", "double"):
        return draw(st.one_of(st.sampled_from(EXTREME_FLOATS), st.floats(width=32 if type_name == "float" else 64)))
    if type_name == "boolean":
        return draw(st.booleans())
    if type_name == "string":
        if field == "encoding":
            return draw(st.sampled_from(BAD_ENCODINGS + GOOD_ENCODINGS))
        if field in ("avatar_id",):
            return draw(st.one_of(st.just(FUZZ_AVATAR_ID), TEXT, st.just("../../etc/passwd")))
        return draw(st.one_of(TEXT, LONG_TEXT, st.sampled_from(("", "smplx", "anny", "tshirt", "female"))))
    raise TypeError(f"no hostile values for {type_name}")


def _set_array(msg, field: str, element: str, values: np.ndarray) -> None:
    if element in ("uint8", "octet") and isinstance(getattr(msg, field), (bytes, list)):
        setattr(msg, field, values.astype(np.uint8).tobytes())
    else:
        setattr(msg, field, array.array(TYPECODES[element], values.tobytes()))


def mutate(draw, msg) -> str:
    """Replace one field of msg (at any depth) by a hostile value; returns the field's path."""
    fields = msg.get_fields_and_field_types()
    field = draw(st.sampled_from(sorted(fields)))
    type_name = fields[field]
    value = getattr(msg, field)
    if type_name == "builtin_interfaces/Time":
        setattr(msg, field, hostile_stamp(draw))
        return field
    if "/" in type_name and not SEQUENCE.match(type_name):
        return f"{field}.{mutate(draw, value)}"
    fixed = FIXED_ARRAY.match(type_name)
    if fixed:
        element, size = fixed.group(1), int(fixed.group(2))
        values = draw(hostile_array(element, size))
        values = np.resize(values, size) if values.size else np.zeros(size, values.dtype)
        setattr(msg, field, values.astype(TYPECODES_DTYPES.get(element, np.float64)).tolist())
        return field
    sequence = SEQUENCE.match(type_name)
    if sequence:
        element = sequence.group(1)
        if "/" in element:
            items = list(value)
            action = draw(st.sampled_from(("empty", "drop", "repeat", "inner", "inner")))
            if action == "empty" or not items:
                setattr(msg, field, [])
            elif action == "drop":
                del items[draw(st.integers(0, len(items) - 1))]
                setattr(msg, field, items)
            elif action == "repeat":
                setattr(msg, field, items + [copy.deepcopy(items[-1]) for _ in range(draw(st.integers(1, 40)))])
            else:
                index = draw(st.integers(0, len(items) - 1))
                return f"{field}[{index}].{mutate(draw, items[index])}"
            return field
        if element == "string":
            size = draw(st.sampled_from((0, max(len(value) - 1, 0), len(value) + 1, 1000)))
            setattr(msg, field, draw(st.lists(TEXT, min_size=min(size, 50), max_size=min(size, 50))) * max(size // 50, 1))
            return field
        if element == "builtin_interfaces/Time":
            return field
        _set_array(msg, field, element, draw(hostile_array(element, len(value))))
        return field
    setattr(msg, field, hostile_scalar(draw, type_name, field))
    return field


@st.composite
def hostile_message(draw, type_name: str):
    """A valid message of type_name with 0-3 hostile fields (0: about one message in twelve)."""
    msg = VALID_MESSAGES[type_name]()
    for _ in range(draw(st.sampled_from((0, 1, 1, 1, 1, 1, 2, 2, 2, 3, 3, 3)))):
        mutate(draw, msg)
    return msg


# --- /avatar_edit commands -------------------------------------------------------------

def billion_laughs(levels: int = 9, width: int = 9) -> str:
    lines = ['a: &a ["lol"]']
    for level in range(1, levels):
        lines.append(f"{chr(97 + level)}: &{chr(97 + level)} [{', '.join(['*' + chr(96 + level)] * width)}]")
    return "\n".join(lines) + f"\nop: *{chr(96 + levels)}\n"


ESCAPING_PATHS = ("../../etc/passwd", "/etc/passwd", "/tmp/other_avatar.npz", "../outside.npz",
                  "sub/../../escape.npz", "~/.ssh/id_rsa", "\u202e../x.npz", "/proc/self/mem", "/dev/zero")


@st.composite
def hostile_edit_text(draw) -> str:
    """The data of a std_msgs/String edit command."""
    kind = draw(st.sampled_from(("valid", "wrong_value", "swap_path", "malformed", "bomb", "deep", "unicode",
                                 "long", "not_mapping", "yaml_tags")))
    garment = draw(st.sampled_from(("tshirt", "pants", "", "ü")))
    if kind == "valid":
        return draw(st.sampled_from((
            f'{{"op": "material", "garment": "{garment}", "preset": "denim"}}',
            f'{{"op": "resize", "garment": "{garment}", "looser_m": 0.01, "longer_m": 0.02}}',
            f"op: material\ngarment: {garment or 'x'}\npreset: silk\n")))
    if kind == "wrong_value":
        value = draw(st.sampled_from(("NaN", "Infinity", "-1e308", "1e309", '"0.01"', "[1, 2]", "{}", "null", "true")))
        return f'{{"op": "resize", "garment": "{garment}", "looser_m": {value}}}'
    if kind == "swap_path":
        path = draw(st.sampled_from(ESCAPING_PATHS))
        return f'{{"op": "swap", "garment": "tshirt", "from": {path!r}}}'.replace("'", '"')
    if kind == "malformed":
        return draw(st.sampled_from(('{"op": "material", "garment": ', "{{{{", '{"op": material"}', "op: [unclosed",
                                     "\t- -\n :", '{"op": "material", "garment": "tshirt",}', "---\n...\n---", "%YAML 9.9",
                                     '"\\ud800"', "a: b: c", "? |\n  x\n: y")))
    if kind == "bomb":
        return billion_laughs(draw(st.integers(3, 10)), draw(st.integers(3, 10)))
    if kind == "deep":
        depth = draw(st.sampled_from((100, 1000, 10_000, 100_000)))
        return draw(st.sampled_from(("[" * depth + "]" * depth, '{"op": ' + "[" * depth + "]" * depth + "}",
                                     "{a: " * depth + "1" + "}" * depth)))
    if kind == "unicode":
        return f'{{"op": {draw(TEXT)!r}, "garment": {draw(TEXT)!r}}}'
    if kind == "long":
        return draw(LONG_TEXT)
    if kind == "yaml_tags":
        return draw(st.sampled_from(("!!python/object/apply:os.system ['true']", "op: !!binary aGVsbG8=",
                                     "op: !!set {a, b}", "op: 2001-12-14", "!!timestamp 2001-12-14",
                                     "op: &x [*x]")))
    return draw(st.sampled_from(("[]", "42", '"material"', "null", "", " ", "- op: material")))


# --- nodes and their topics ---------------------------------------------------------------

TOPIC_TYPES = {
    "camera/image_raw": "sensor_msgs/Image",
    "camera/camera_info": "sensor_msgs/CameraInfo",
    "recorded/body_params": "cha_msgs/BodyParams",
    "body_params": "cha_msgs/BodyParams",
    "keyframes": "cha_msgs/KeyframeSet",
    "canonical_mesh": "cha_msgs/TriangleMesh",
    "labelled_mesh": "cha_msgs/TriangleMesh",
    "segmented_avatar": "cha_msgs/AvatarModel",
    "avatar": "cha_msgs/AvatarModel",
    "preview_avatar": "cha_msgs/AvatarModel",
    "avatar_frame": "cha_msgs/AvatarFrame",
    "avatar_edit": "std_msgs/String",
}

NODE_TOPICS = {
    "hps (replay)": ["camera/image_raw", "recorded/body_params"],
    "hps (mediapipe)": ["camera/image_raw", "camera/camera_info"],
    "frame_selector": ["camera/image_raw", "camera/camera_info", "body_params"],
    "reconstructor": ["keyframes"],
    "segmenter": ["keyframes", "canonical_mesh"],
    "recovery": ["segmented_avatar"],
    "avatar_store": ["avatar", "avatar_edit"],
    "dynamics": ["avatar", "body_params"],
    "rerun_bridge": ["camera/image_raw", "camera/camera_info", "body_params", "keyframes", "labelled_mesh", "avatar",
                     "preview_avatar", "avatar_frame"],
}
"""The topics each node of config/graph_demo.yaml and graph_saved_avatar.yaml deserializes
(hps once per backend)."""


def topic_message(topic: str) -> st.SearchStrategy:
    """A hostile message for one topic."""
    if TOPIC_TYPES[topic] == "std_msgs/String":
        return hostile_edit_text().map(lambda text: get_message("std_msgs/String")(data=text))
    return hostile_message(TOPIC_TYPES[topic])


def node_messages(node: str) -> st.SearchStrategy:
    """(topic, message) pairs for every topic the node (a NODE_TOPICS label) subscribes to."""
    return st.one_of(*(topic_message(topic).map(lambda msg, topic=topic: (topic, msg)) for topic in NODE_TOPICS[node]))
