"""Posed avatar -> visualization_msgs/Marker TRIANGLE_LIST (for RViz / Foxglove).

Building a Marker through rclpy costs ~135 ms for 6,000 triangles (one Python
Point and ColorRGBA object per corner, then their conversion to C). The marker is
therefore written directly as its CDR serialization with numpy (about 1 ms) and
published as bytes (`Publisher.publish` accepts serialized messages). A face
subset fixed per avatar keeps the preview within a triangle budget.
"""
from __future__ import annotations

import struct

import numpy as np
from builtin_interfaces.msg import Time

from cha_core.avatar import Avatar
from cha_core.drive.mesh_ops import face_subset, triangle_soup

TRIANGLE_LIST = 11  # visualization_msgs/Marker.TRIANGLE_LIST
BODY_RGBA = (0.85, 0.72, 0.62, 1.0)
GARMENT_RGBA = ((0.20, 0.45, 0.80, 1.0), (0.80, 0.30, 0.25, 1.0), (0.30, 0.65, 0.35, 1.0),
                (0.75, 0.60, 0.20, 1.0), (0.55, 0.35, 0.70, 1.0))
"""Colour of the i-th garment (cycled)."""


CLASS_RGBA = {"background": (0.5, 0.5, 0.5, 1.0), "skin": BODY_RGBA, "hair": (0.25, 0.18, 0.12, 1.0),
              "upper_garment": GARMENT_RGBA[0], "lower_garment": GARMENT_RGBA[1], "dress": GARMENT_RGBA[4],
              "shoes": (0.15, 0.15, 0.15, 1.0)}
"""Colour of each segmentation class (SEMANTIC_CLASSES names), garments as in mesh_colors."""


def label_colors(labels: np.ndarray, class_names: list[str]) -> np.ndarray:
    """(N, 4) uint8 RGBA per vertex from its label (an index into class_names); unknown names grey."""
    palette = np.array([CLASS_RGBA.get(name, CLASS_RGBA["background"]) for name in class_names] or
                       [CLASS_RGBA["background"]])
    labels = np.asarray(labels, np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= len(palette)):
        raise ValueError(f"labels must index the {len(palette)} class names, got [{labels.min()}, {labels.max()}]")
    return np.round(255 * palette[labels]).astype(np.uint8)


def mesh_colors(garment_count: int) -> list[tuple[float, float, float, float]]:
    """RGBA in [0, 1] of the body, then of each garment."""
    return [BODY_RGBA] + [GARMENT_RGBA[i % len(GARMENT_RGBA)] for i in range(garment_count)]


class _CdrWriter:
    """Little-endian CDR (XCDR1, the ROS 2 default) with alignment relative to the payload."""

    def __init__(self):
        self._parts = [b"\x00\x01\x00\x00"]  # encapsulation header: CDR_LE
        self._offset = 0

    def _align(self, size: int) -> None:
        padding = -self._offset % size
        if padding:
            self._parts.append(b"\x00" * padding)
            self._offset += padding

    def raw(self, data: bytes, alignment: int) -> None:
        self._align(alignment)
        self._parts.append(data)
        self._offset += len(data)

    def pack(self, fmt: str, *values, alignment: int) -> None:
        self.raw(struct.pack("<" + fmt, *values), alignment)

    def string(self, text: str) -> None:
        encoded = text.encode() + b"\x00"
        self.pack("I", len(encoded), alignment=4)
        self.raw(encoded, 1)

    def header(self, stamp: Time, frame_id: str) -> None:
        self.pack("iI", stamp.sec, stamp.nanosec, alignment=4)
        self.string(frame_id)

    def getvalue(self) -> bytes:
        return b"".join(self._parts)


def serialize_triangle_marker(corners: np.ndarray, corner_rgba: np.ndarray, stamp: Time, frame_id: str,
                              namespace: str = "avatar", marker_id: int = 0) -> bytes:
    """CDR bytes of a visualization_msgs/Marker TRIANGLE_LIST (identity pose, unit scale).

    Args:
        corners: (3T, 3) triangle corner positions, metres.
        corner_rgba: (3T, 4) colour per corner in [0, 1].
    """
    if corners.ndim != 2 or corners.shape[1] != 3 or len(corners) % 3:
        raise ValueError(f"corners must be (3T, 3), got {corners.shape}")
    if corner_rgba.shape != (len(corners), 4):
        raise ValueError(f"corner_rgba must be ({len(corners)}, 4), got {corner_rgba.shape}")
    writer = _CdrWriter()
    writer.header(stamp, frame_id)
    writer.string(namespace)
    writer.pack("iii", marker_id, TRIANGLE_LIST, 0, alignment=4)   # id, type, action ADD
    writer.pack("7d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, alignment=8)  # pose: origin, identity
    writer.pack("3d", 1.0, 1.0, 1.0, alignment=8)                  # scale
    writer.pack("4f", 1.0, 1.0, 1.0, 1.0, alignment=4)             # color (per-corner colours win)
    writer.pack("iI", 0, 0, alignment=4)                           # lifetime 0 = forever
    writer.pack("?", False, alignment=1)                           # frame_locked
    writer.pack("I", len(corners), alignment=4)
    writer.raw(np.ascontiguousarray(corners, dtype="<f8").tobytes(), 8)
    writer.pack("I", len(corner_rgba), alignment=4)
    writer.raw(np.ascontiguousarray(corner_rgba, dtype="<f4").tobytes(), 4)
    writer.string("")                                              # texture_resource
    writer.header(Time(), "")                                      # texture (CompressedImage)
    writer.string("")
    writer.pack("I", 0, alignment=4)
    writer.pack("I", 0, alignment=4)                               # uv_coordinates
    writer.string("")                                              # text
    writer.string("")                                              # mesh_resource
    writer.string("")                                              # mesh_file.filename
    writer.pack("I", 0, alignment=4)                               # mesh_file.data
    writer.pack("?", False, alignment=1)                           # mesh_use_embedded_materials
    return writer.getvalue()


class AvatarMarkerBuilder:
    """Serialized TRIANGLE_LIST markers of one avatar's posed frames.

    The face subset (at most max_triangles over body and garments) and the corner
    colours are fixed at construction; build() only gathers corner positions.
    """

    def __init__(self, avatar: Avatar, max_triangles: int = 6000):
        meshes = [avatar.body] + [garment.mesh for garment in avatar.garments]
        subsets = face_subset([len(mesh.faces) for mesh in meshes], max_triangles)
        self._faces = [mesh.faces[subset] for mesh, subset in zip(meshes, subsets)]
        colors = mesh_colors(len(avatar.garments))
        self._corner_rgba = np.concatenate(
            [np.tile(np.asarray(rgba, np.float32), (3 * len(faces), 1))
             for rgba, faces in zip(colors, self._faces)])
        self._vertex_counts = [len(mesh.vertices) for mesh in meshes]

    @property
    def triangle_count(self) -> int:
        return sum(len(faces) for faces in self._faces)

    def build(self, body: np.ndarray, garments: list[np.ndarray], stamp: Time, frame_id: str = "world") -> bytes:
        """CDR bytes of the marker for a posed body (N, 3) and garments [(N_g, 3), ...]."""
        vertices = [body, *garments]
        if [len(v) for v in vertices] != self._vertex_counts:
            raise ValueError(f"posed vertex counts {[len(v) for v in vertices]} do not match the "
                             f"avatar's {self._vertex_counts}")
        corners = triangle_soup(list(zip(vertices, self._faces)))
        return serialize_triangle_marker(corners, self._corner_rgba, stamp, frame_id)


class MarkerMirror:
    """A node's `avatar_marker` preview: the newest posed frame, decimated to a triangle budget and
    published at `marker_rate_hz` (both declared here as parameters), not once per frame."""

    def __init__(self, node):
        from visualization_msgs.msg import Marker

        from cha_ros.node_tools import NEWEST_ONLY, declare

        self.rate_hz = declare(node, "marker_rate_hz", 5.0, "rate of the avatar_marker preview, Hz (0 = no marker)")
        self.max_triangles = declare(node, "marker_max_triangles", 6000,
                                     "triangle budget of the marker preview (body + garments)")
        self.builder: AvatarMarkerBuilder | None = None
        self._pending = None
        if self.rate_hz > 0:
            self._publisher = node.create_publisher(Marker, "avatar_marker", NEWEST_ONLY)
            node.create_timer(1.0 / self.rate_hz, self.publish)

    def set_avatar(self, avatar: Avatar) -> int:
        """Start previewing a new avatar; returns the marker's triangle count."""
        self.builder = AvatarMarkerBuilder(avatar, self.max_triangles)
        self._pending = None
        return self.builder.triangle_count

    def offer(self, body: np.ndarray, garments: list[np.ndarray], stamp: Time, frame_id: str) -> None:
        """The newest posed frame (replaces one not yet published)."""
        self._pending = (body, garments, stamp, frame_id)

    def publish(self) -> None:
        if self._pending is None or self.builder is None:
            return
        body, garments, stamp, frame_id = self._pending
        self._pending = None
        self._publisher.publish(self.builder.build(body, garments, stamp, frame_id))
