"""What the rerun viewer shows of a session, as a layout (blueprint) and entities; no rclpy.

The rerun_bridge node feeds it the messages it receives; `cha bench viewer` feeds it the messages
of a recorded session bag. Entities:

    world                      view coordinates RDF: the camera optical frame (x right, y down,
                               z forward) in which the body parameters, hence the avatar frames, are
    world/camera               Pinhole (K of camera_info, else of pinhole body params, scaled to
                               the logged image), the camera at the origin
    world/camera/image         JPEG (EncodedImage), at most `image_rate_hz`
    world/avatar/body          Mesh3D: topology (faces, colour) once per avatar, positions and
    world/avatar/garments/<g>  normals per frame (partial updates) of a vertex-clustering level of
                               detail (`mesh_max_vertices`), at most `mesh_rate_hz`
    status                     TextDocument: avatar build progress, then which avatar is shown
    diagnostics                TextLog: every /diagnostics status whose level or message changed
    timings/<stage>            Scalars (ms), one named series per stage, one plot
    keyframes/images           the keyframes side by side (JPEG; their yaws and reasons in diagnostics)
    canonical/labelled_mesh    the segmented reconstruction (canonical frame, y up)

Timelines: `frame` (frame_index of the latest avatar frame) and `stamp` (message stamp).
A body-only preview avatar (avatar_id starting with "preview") is drawn until the real avatar
arrives; then the preview's entities are cleared.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cha_core.config import setting
from cha_core.drive.mesh_lod import MeshLod, cluster_lod
from cha_core.drive.mesh_ops import VertexNormals
from cha_ros.conversions import (avatar_frame_vertices, avatar_from_msg, image_to_array, mesh_from_msg,
                                 stamp_to_ns)
from cha_ros.image_codec import encode_jpeg
from cha_ros.marker import label_colors, mesh_colors

WORLD = "world"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
AVATAR = "world/avatar"
STATUS = "status"
DIAGNOSTICS = "diagnostics"
TIMINGS = "timings"
KEYFRAMES = "keyframes"
CANONICAL = "canonical"
PREVIEW_PREFIX = "preview"
PREVIEW_RGBA = (0.62, 0.66, 0.72, 1.0)
KNOWN_MODELS = 4
RATE_TOLERANCE = 0.9
KEYFRAME_THUMB_SIDE = 160
DIAGNOSTIC_LEVELS = {0: "INFO", 1: "WARN", 2: "ERROR", 3: "DEBUG"}  # OK, WARN, ERROR, STALE


@dataclass(frozen=True)
class SceneSettings:
    """How the viewer's images are logged."""

    log_images: bool = setting(True, "log camera and keyframe images")
    image_max_side: int = setting(640, "images are downscaled to this longer side, px (0 = full size)")
    jpeg_quality: int = setting(75, "JPEG quality of logged images, 1..100")
    image_rate_hz: float = setting(10.0, "camera images logged per second of stamp time, at most (0 = every image)")
    mesh_max_vertices: int = setting(2500, "vertex budget of the shown avatar, body + garments (a vertex-clustering "
                                           "level of detail; 0 = full meshes)")
    mesh_rate_hz: float = setting(10.0, "avatar meshes logged per second of stamp time, at most (0 = every frame; "
                                        "timings go every frame)")

    def __post_init__(self):
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if min(self.image_rate_hz, self.image_max_side, self.mesh_rate_hz) < 0:
            raise ValueError(f"image_rate_hz, image_max_side and mesh_rate_hz must be >= 0, got {self.image_rate_hz}, "
                             f"{self.image_max_side}, {self.mesh_rate_hz}")
        if 0 < self.mesh_max_vertices < 100:
            raise ValueError(f"mesh_max_vertices must be 0 (full meshes) or >= 100, got {self.mesh_max_vertices}")


def downscale(pixels: np.ndarray, max_side: int) -> np.ndarray:
    """(H, W, 3) image shrunk (area filter) so that its longer side is at most max_side."""
    longest = max(pixels.shape[:2])
    if max_side <= 0 or longest <= max_side:
        return pixels
    scale = max_side / longest
    size = (max(1, round(pixels.shape[1] * scale)), max(1, round(pixels.shape[0] * scale)))
    return cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)


def jpeg_image(pixels: np.ndarray, quality: int) -> rr.EncodedImage:
    return rr.EncodedImage(contents=encode_jpeg(pixels, quality), media_type="image/jpeg")


def scaled_intrinsics(intrinsics: np.ndarray, source_size: tuple[int, int], shown_size: tuple[int, int]) -> np.ndarray:
    """3x3 K of a (width, height) image for the same image resized to shown_size."""
    if min(source_size) <= 0:
        raise ValueError(f"camera image size must be positive, got {source_size}")
    scale = np.diag([shown_size[0] / source_size[0], shown_size[1] / source_size[1], 1.0])
    return scale @ np.asarray(intrinsics, np.float64).reshape(3, 3)


def build_progress(values: dict[str, str]) -> str | None:
    """'recon 40 %' from a diagnostic status's `stage` and `progress` values (progress in percent, 0-100,
    as cha_ros.node_tools.BuildProgress reports it); None when either key is missing or unreadable."""
    stage, progress = values.get("stage"), values.get("progress")
    if not stage or progress is None:
        return None
    try:
        percent = float(progress.strip().removesuffix("%"))
    except ValueError:
        return None
    return f"{stage} {percent:.0f} %" if math.isfinite(percent) and 0.0 <= percent <= 100.0 else None


def due(stamp_ns: int, last_ns: int | None, rate_hz: float) -> bool:
    """Whether a message stamped stamp_ns is logged at rate_hz (0: always) after one at last_ns.
    10 % of the period is stamp jitter (30 Hz stamps at 10 Hz: every third); a stamp going back
    (a replayed bag's next pass) starts over."""
    return rate_hz <= 0 or last_ns is None or not 0 <= stamp_ns - last_ns < RATE_TOLERANCE * 1e9 / rate_hz


class ModelTopology:
    """Entity paths, shown level of detail (vertex subsets and their faces), colours and normal
    estimators of one avatar's meshes (body, then garments)."""

    def __init__(self, msg, max_vertices: int):
        avatar = avatar_from_msg(msg)
        self.key = (avatar.avatar_id, avatar.version)
        self.preview = avatar.avatar_id.startswith(PREVIEW_PREFIX)
        meshes = [avatar.body] + [garment.mesh for garment in avatar.garments]
        self.paths = [f"{AVATAR}/body"] + [f"{AVATAR}/garments/{garment.name}" for garment in avatar.garments]
        self.vertex_counts = [len(mesh.vertices) for mesh in meshes]
        total = sum(self.vertex_counts)
        self.lods = [cluster_lod(mesh.vertices, mesh.faces, max(3, max_vertices * len(mesh.vertices) // total))
                     if max_vertices else MeshLod(np.arange(len(mesh.vertices)), mesh.faces) for mesh in meshes]
        self.faces = [lod.faces.astype(np.uint32) for lod in self.lods]
        self.normals = [VertexNormals(lod.faces, len(lod.vertex_indices)) for lod in self.lods]
        rgba = [PREVIEW_RGBA] if self.preview else mesh_colors(len(avatar.garments))
        self.colors = [tuple(int(round(255 * c)) for c in color) for color in rgba]


def blueprint(keyframes: bool, canonical: bool) -> rrb.Blueprint:
    """The session layout: camera image with the avatar projected over it and the stage timings on
    the left; the upright 3D avatar, build status and diagnostics (plus keyframes and the canonical
    mesh once they exist) on the right."""
    extra_tabs = []
    if keyframes:
        extra_tabs.append(rrb.Spatial2DView(origin=KEYFRAMES, name="keyframes"))
    if canonical:
        extra_tabs.append(rrb.Spatial3DView(origin=CANONICAL, name="canonical mesh"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAMERA, contents=["$origin/**", f"/{AVATAR}/**"], name="camera + avatar"),
                rrb.TimeSeriesView(origin=TIMINGS, name="stage timings (ms)", plot_legend=rrb.Corner2D.LeftTop),
                row_shares=[3, 2]),
            rrb.Vertical(
                rrb.Spatial3DView(origin=WORLD, contents=["$origin/**", f"- /{IMAGE}"], name="avatar 3D",
                                  eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital,
                                                                 tracking_entity=f"/{AVATAR}/body")),
                rrb.TextDocumentView(origin=STATUS, name="status"),
                rrb.Tabs(rrb.TextLogView(origin=DIAGNOSTICS, name="diagnostics"), *extra_tabs),
                row_shares=[6, 1, 3]),
            column_shares=[1, 1]),
        # Capture stamps line the image up with the avatar frame of the same image (`frame` counts
        # avatar frames only: images between two frames share the earlier one's number).
        rrb.TimePanel(timeline="stamp", state="collapsed", play_state="following"),
        collapse_panels=True)


class RerunScene:
    """Logs a session's messages to a rerun RecordingStream (see the module docstring).

    Each method takes one deserialized message and raises ValueError for a malformed one."""

    def __init__(self, recording: rr.RecordingStream, settings: SceneSettings = SceneSettings()):
        self.recording = recording
        self.settings = settings
        self.models: OrderedDict[tuple[str, int], ModelTopology] = OrderedDict()
        self.shown_model: tuple[str, int] | None = None
        self.real_avatar: tuple[str, int] | None = None
        self.frame_index = 0
        self.logged_frames = 0
        self.logged_meshes = 0
        self.logged_images = 0
        self.last_image_ns: int | None = None
        self.last_mesh_ns: int | None = None
        self.stamp_ns: int | None = None  # the session's latest message stamp
        self.status_text: str | None = None
        self.camera_intrinsics: tuple[np.ndarray, tuple[int, int]] | None = None  # K, (width, height)
        self.params_intrinsics: np.ndarray | None = None
        self.image_size: tuple[int, int] | None = None  # (width, height) as received
        self.shown_image_size: tuple[int, int] | None = None
        self.logged_pinhole: tuple | None = None
        self.stages: set[str] = set()
        self.diagnostic_states: dict[str, tuple[int, str]] = {}
        self.build_stages: dict[str, str] = {}
        self.has_keyframes = False
        self.has_canonical = False
        recording.log(WORLD, rr.ViewCoordinates.RDF, static=True)
        recording.log(CANONICAL, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        self.waiting_text: list[tuple[str, rr.TextDocument | rr.TextLog]] = []
        self._send_blueprint()
        self._status("waiting for the avatar")

    def _send_blueprint(self) -> None:
        self.recording.send_blueprint(blueprint(self.has_keyframes, self.has_canonical))

    def _set_time(self, stamp=None) -> None:
        """Time of what is logged next: the latest frame index, and stamp (a zero or missing stamp,
        e.g. of a model, keeps the session's latest stamp). Text logged before the session's first
        stamp waits for it (it would be missing from the `stamp` timeline)."""
        stamp_ns = 0 if stamp is None else stamp_to_ns(stamp)
        first = stamp_ns and self.stamp_ns is None
        if stamp_ns:
            self.stamp_ns = stamp_ns
        self.recording.set_time("frame", sequence=self.frame_index)
        if self.stamp_ns is not None:
            self.recording.set_time("stamp", timestamp=np.datetime64(self.stamp_ns, "ns"))
        if first:
            for path, text in self.waiting_text:
                self.recording.log(path, text)
            self.waiting_text.clear()

    def _log_text(self, path: str, text: rr.TextDocument | rr.TextLog) -> None:
        if self.stamp_ns is None:
            self.waiting_text.append((path, text))
        else:
            self.recording.log(path, text)

    def _status(self, text: str, event: bool = False) -> None:
        """The status panel's text; event: also a line in the diagnostics log."""
        self.status_text = text
        self._log_text(STATUS, rr.TextDocument(text))
        if event:
            self._log_text(DIAGNOSTICS, rr.TextLog(f"viewer: {text}", level="INFO"))

    # --- camera ---------------------------------------------------------------------

    def camera_info(self, msg) -> None:
        intrinsics = np.asarray(msg.k, np.float64)
        if msg.width == 0 or msg.height == 0 or intrinsics.size != 9 or not intrinsics[0] > 0 or not intrinsics[4] > 0:
            raise ValueError(f"camera_info needs a size and positive focal lengths, got {msg.width}x{msg.height}, "
                             f"K {intrinsics.tolist()}")
        self.camera_intrinsics = intrinsics.reshape(3, 3), (int(msg.width), int(msg.height))
        self._log_pinhole(msg.header.stamp)

    def body_params(self, msg) -> None:
        """Pinhole body parameters give K where no camera_info is published (camera-only bags)."""
        if msg.camera_model != msg.CAMERA_PINHOLE:
            return
        intrinsics = np.asarray(msg.intrinsics, np.float64)
        if intrinsics.size != 9 or not np.all(np.isfinite(intrinsics)):
            raise ValueError(f"pinhole body params need 9 finite intrinsics, got {intrinsics.size}")
        self.params_intrinsics = intrinsics.reshape(3, 3)
        self._log_pinhole(msg.header.stamp)

    def _log_pinhole(self, stamp) -> None:
        if self.shown_image_size is None:
            return
        if self.camera_intrinsics is not None:
            intrinsics, source_size = self.camera_intrinsics
        elif self.params_intrinsics is not None:
            intrinsics, source_size = self.params_intrinsics, self.image_size
        else:
            return
        shown = scaled_intrinsics(intrinsics, source_size, self.shown_image_size)
        key = (tuple(np.round(shown, 6).ravel()), self.shown_image_size)
        if key == self.logged_pinhole:
            return
        self.logged_pinhole = key
        self._set_time(stamp)
        self.recording.log(CAMERA, rr.Pinhole(image_from_camera=shown, resolution=self.shown_image_size,
                                              camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5))

    def image_due(self, stamp_ns: int) -> bool:
        """Whether a camera image stamped stamp_ns would be logged (images on, the image rate)."""
        return self.settings.log_images and due(stamp_ns, self.last_image_ns, self.settings.image_rate_hz)

    def image(self, msg) -> bool:
        """Logs the camera image (JPEG) unless the image rate says skip; True if logged."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if not self.image_due(stamp_ns):
            return False
        pixels = image_to_array(msg)
        shown = downscale(pixels, self.settings.image_max_side)
        self.last_image_ns = stamp_ns
        self.image_size = (pixels.shape[1], pixels.shape[0])
        self.shown_image_size = (shown.shape[1], shown.shape[0])
        self._log_pinhole(msg.header.stamp)
        self._set_time(msg.header.stamp)
        self.recording.log(IMAGE, jpeg_image(shown, self.settings.jpeg_quality))
        self.logged_images += 1
        return True

    # --- avatar -------------------------------------------------------------------------

    def avatar(self, msg) -> None:
        """The real avatar (topic `avatar`): its frames replace the preview's."""
        key = (msg.avatar_id, int(msg.version))
        if key in self.models and key == self.real_avatar:
            return
        self._add_model(msg)
        self.real_avatar = key
        for stale in [k for k, model in self.models.items() if model.preview]:
            del self.models[stale]
        self._set_time()
        if self.shown_model is not None and self.shown_model != key:
            self.recording.log(AVATAR, rr.Clear(recursive=True))
            self.shown_model = None
        self._status(f"avatar {msg.avatar_id} v{msg.version}: body and {len(msg.garments)} garments "
                     f"({', '.join(garment.name for garment in msg.garments) or 'none'})", event=True)

    def preview_avatar(self, msg) -> None:
        """A body-only preview (topic `preview_avatar`), drawn until the real avatar arrives."""
        if not msg.avatar_id.startswith(PREVIEW_PREFIX):
            raise ValueError(f"preview avatar_id must start with {PREVIEW_PREFIX!r}, got {msg.avatar_id!r}")
        if len(msg.garments):
            raise ValueError(f"a preview avatar is body-only, got {len(msg.garments)} garments")
        if self.real_avatar is None and (msg.avatar_id, int(msg.version)) not in self.models:
            self._add_model(msg)
            self._set_time()
            self._status(f"preview body {msg.avatar_id} v{msg.version}: the clothed avatar is being built",
                         event=True)

    def _add_model(self, msg) -> None:
        model = ModelTopology(msg, self.settings.mesh_max_vertices)
        self.models[model.key] = model
        self.models.move_to_end(model.key)
        while len(self.models) > KNOWN_MODELS:
            self.models.popitem(last=False)

    def avatar_frame(self, msg) -> None:
        key = (msg.avatar_id, int(msg.avatar_version))
        model = self.models.get(key)
        if model is None:
            raise ValueError(f"frame of avatar {msg.avatar_id!r} v{msg.avatar_version}, which is not known "
                             f"(known: {list(self.models)})")
        body, garments = avatar_frame_vertices(msg)
        vertices = [body, *garments]
        if [len(v) for v in vertices] != model.vertex_counts:
            raise ValueError(f"frame vertex counts {[len(v) for v in vertices]} differ from the avatar's "
                             f"{model.vertex_counts}")
        if len(msg.stage_names) != len(msg.stage_ms):
            raise ValueError(f"{len(msg.stage_names)} stage names but {len(msg.stage_ms)} timings")
        self.frame_index = int(msg.frame_index)
        self._set_time(msg.header.stamp)
        new_topology = self.shown_model != key
        if new_topology or due(self.stamp_ns, self.last_mesh_ns, self.settings.mesh_rate_hz):
            self._log_meshes(model, vertices, new_topology)
        for stage, ms in zip(msg.stage_names, msg.stage_ms):
            if stage not in self.stages:
                self.stages.add(stage)
                self.recording.log(f"{TIMINGS}/{stage}", rr.SeriesLines(names=stage), static=True)
            self.recording.log(f"{TIMINGS}/{stage}", rr.Scalars(float(ms)))
        self.logged_frames += 1

    def _log_meshes(self, model: ModelTopology, vertices: list[np.ndarray], new_topology: bool) -> None:
        if new_topology and self.shown_model is not None:
            self.recording.log(AVATAR, rr.Clear(recursive=True))
        for path, full, lod, normals, faces, color in zip(model.paths, vertices, model.lods, model.normals,
                                                          model.faces, model.colors):
            positions = full[lod.vertex_indices]
            if new_topology:
                self.recording.log(path, rr.Mesh3D(vertex_positions=positions, triangle_indices=faces,
                                                   vertex_normals=normals(positions), albedo_factor=color))
            else:  # the topology logged before still holds: send only what moves
                self.recording.log(path, rr.Mesh3D.from_fields(vertex_positions=positions,
                                                               vertex_normals=normals(positions)))
        self.shown_model = model.key
        self.last_mesh_ns = self.stamp_ns
        self.logged_meshes += 1

    # --- build products and diagnostics ------------------------------------------------

    def keyframes(self, msg) -> None:
        count = len(msg.yaw)
        if len(msg.images) != count or len(msg.reasons) != count:
            raise ValueError(f"KeyframeSet has {len(msg.images)} images, {count} yaws and "
                             f"{len(msg.reasons)} reasons; they must match")
        self._set_time(msg.header.stamp)
        if count and self.settings.log_images:
            thumbs = [downscale(image_to_array(image), KEYFRAME_THUMB_SIDE) for image in msg.images]
            height = max(thumb.shape[0] for thumb in thumbs)
            strip = np.concatenate([np.pad(thumb, ((0, height - thumb.shape[0]), (0, 2), (0, 0))) for thumb in thumbs],
                                   axis=1)
            self.recording.log(f"{KEYFRAMES}/images", jpeg_image(strip, self.settings.jpeg_quality))
            if not self.has_keyframes:
                self.has_keyframes = True
                self._send_blueprint()
        self._log_text(DIAGNOSTICS, rr.TextLog(f"viewer: {count} keyframes, left to right: " + "; ".join(
            f"yaw {math.degrees(yaw):.0f} deg ({reason})" for yaw, reason in zip(msg.yaw, msg.reasons)), level="INFO"))

    def labelled_mesh(self, msg) -> None:
        mesh = mesh_from_msg(msg)
        if mesh.labels is None:
            raise ValueError("labelled_mesh carries no labels")
        colors = label_colors(mesh.labels, mesh.class_names)
        self._set_time(msg.header.stamp)
        self.recording.log(f"{CANONICAL}/labelled_mesh", rr.Mesh3D(
            vertex_positions=mesh.vertices, triangle_indices=mesh.faces.astype(np.uint32), vertex_colors=colors))
        if not self.has_canonical:
            self.has_canonical = True
            self._send_blueprint()

    def diagnostics(self, msg) -> None:
        """Text-log lines for statuses whose level or message changed; build progress to `status`.
        Logged at the session's latest stamp (nodes off sim time stamp diagnostics with the wall clock)."""
        self._set_time()
        for status in msg.status:
            level = int.from_bytes(status.level, "little") if isinstance(status.level, bytes) else int(status.level)
            values = {item.key: item.value for item in status.values}
            progress = build_progress(values)
            if progress is not None and self.real_avatar is None:
                self.build_stages[status.name] = progress
                self._status("building avatar: " + ", ".join(self.build_stages.values()))
            if self.diagnostic_states.get(status.name) == (level, status.message):
                continue
            self.diagnostic_states[status.name] = (level, status.message)
            self._log_text(DIAGNOSTICS, rr.TextLog(f"{status.name}: {status.message}",
                                                       level=DIAGNOSTIC_LEVELS.get(level, "INFO")))


def mb_per_minute(size_bytes: int, seconds: float) -> float:
    """Recording rate in MB (1e6 bytes) per minute; 0 before any time has passed."""
    return 60.0 * size_bytes / 1e6 / seconds if seconds > 0 else 0.0
