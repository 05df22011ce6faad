"""Helpers shared by several test files (fixtures live in conftest.py): the repository's paths,
spinning an executor until a condition holds, small avatars, a demo keyframe set and a recorder
of progress reports."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from cha_core.avatar import Avatar, GarmentData, MeshData
from cha_core.body.kinematics import Skeleton
from cha_core.body.smplx_layout import SmplxParams
from cha_core.drive.mesh_ops import VertexNormals
from cha_core.drive.poser import AvatarPoser

REPO = Path(__file__).resolve().parent.parent
PYTHON = str(REPO / ".venv" / "bin" / "python")


def spin_until(executor, predicate, timeout: float = 10.0) -> bool:
    """Spin the executor until predicate() holds or the timeout passes; returns predicate()."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=0.02)
    return predicate()


class ProgressLog(list):
    """A cha_core.progress callback that keeps every (step, percent) call."""

    def __call__(self, step: str, percent: float) -> None:
        self.append((step, percent))

    @property
    def steps(self) -> list[str]:
        """Step names in the order they first reported."""
        return list(dict.fromkeys(step for step, _ in self))

    @property
    def percents(self) -> list[float]:
        return [percent for _, percent in self]


def published_progress(statuses, stage: str) -> list[int]:
    """The `progress` values (percent) of a build stage in /diagnostics statuses given as
    (level, message, {key: value}), in the order they were received."""
    return [int(values["progress"]) for _, _, values in statuses if values.get("stage") == stage]


def is_monotone_to_100(percents) -> bool:
    """Never decreasing, within [0, 100], and 100 at the end."""
    percents = list(percents)
    return (bool(percents) and all(0.0 <= p <= 100.0 for p in percents) and percents[-1] == 100.0
            and all(b >= a for a, b in zip(percents, percents[1:])))


SHOULDER, ELBOW, WRIST = 0.0, 0.30, 0.55
ARM_END = 0.70


def cylinder(x_start: float, x_end: float, radius: float, rings: int = 15, segments: int = 12):
    """Open tube along +x: (rings*segments, 3) vertices and its (M, 3) faces, outward normals."""
    x = np.linspace(x_start, x_end, rings)
    angle = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    vertices = np.stack([np.repeat(x, segments), radius * np.tile(np.cos(angle), rings),
                         radius * np.tile(np.sin(angle), rings)], axis=1).astype(np.float32)
    faces = []
    for ring in range(rings - 1):
        for seg in range(segments):
            a, b = ring * segments + seg, ring * segments + (seg + 1) % segments
            c, d = a + segments, b + segments
            faces += [[a, b, d], [a, d, c]]
    return vertices, np.asarray(faces, np.int64)


def arm_weights(x: np.ndarray, blend: float = 0.03):
    """Two influences per vertex: hard upper arm / forearm / hand with linear blends at the joints."""
    bones = np.zeros((len(x), 2), np.int64)
    weights = np.zeros((len(x), 2), np.float32)
    for joint, (parent, child) in ((ELBOW, (0, 1)), (WRIST, (1, 2))):
        t = np.clip((x - joint + blend) / (2 * blend), 0.0, 1.0)
        region = (x > (ELBOW + WRIST) / 2) if joint == WRIST else (x <= (ELBOW + WRIST) / 2)
        bones[region] = (parent, child)
        weights[region, 0] = 1.0 - t[region]
        weights[region, 1] = t[region]
    return bones, weights


def make_arm_avatar() -> Avatar:
    """A 3-bone arm (upper arm, forearm, hand along +x) with a skin tube and a sleeve garment."""
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[:, 0, 3] = (SHOULDER, ELBOW, WRIST)
    skeleton = Skeleton(["upperarm", "forearm", "hand"], np.array([-1, 0, 1]), rest)
    vertices, faces = cylinder(SHOULDER, ARM_END, 0.04)
    bones, weights = arm_weights(vertices[:, 0])
    sleeve_vertices, sleeve_faces = cylinder(0.05, 0.45, 0.05, rings=9)
    sleeve_bones, sleeve_weights = arm_weights(sleeve_vertices[:, 0])
    sleeve = GarmentData("sleeve", "longsleeve", MeshData(sleeve_vertices, sleeve_faces, skin_bones=sleeve_bones,
                                                          skin_weights=sleeve_weights))
    return Avatar("arm", skeleton, MeshData(vertices, faces, skin_bones=bones, skin_weights=weights),
                  garments=[sleeve])


ARM_FRAME_BASE_NS = 1_700_000_000_000_000_000


def arm_frame(avatar: Avatar, index: int):
    """cha_msgs/AvatarFrame `index` of make_arm_avatar's avatar (or a body-only copy): the forearm bent
    0.1 rad per frame, stamped at 30 Hz from ARM_FRAME_BASE_NS, stages hps and body_driver."""
    from cha_core.drive.poser import AvatarSkinner
    from cha_ros.conversions import avatar_frame_to_msg, ns_to_stamp

    rotations = np.tile(np.eye(3), (3, 1, 1))
    angle = 0.1 * index
    rotations[1] = [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]]
    body, garments = AvatarSkinner(avatar).skin(rotations, np.array([0.0, 0.0, 0.01 * index]))
    return avatar_frame_to_msg(avatar, index, body, garments, ["hps", "body_driver"], [20.0 + index, 1.5],
                               ns_to_stamp(ARM_FRAME_BASE_NS + index * 33_333_333))


def rrd_rows(path, entity: str, column: str) -> list:
    """Non-null rows of one component column of an entity in an .rrd, in log order (static first);
    a row of one instance as that instance."""
    import rerun as rr

    rows = []
    for chunk in rr.chunk.RrdReader(str(path)).store().stream().to_chunks():
        batch = chunk.to_record_batch()
        if chunk.entity_path != entity or column not in batch.schema.names:
            continue
        times = batch.column("log_time").cast("int64").to_pylist() if "log_time" in batch.schema.names \
            else [-1] * batch.num_rows
        rows += [(time, value) for time, value in zip(times, batch.column(column).to_pylist()) if value is not None]
    return [value[0] if len(value) == 1 else value for _, value in sorted(rows, key=lambda row: row[0])]


def tight_top(avatar: Avatar) -> GarmentData:
    """A garment made of the body's torso faces pushed 1 cm out along the normals, same skin weights."""
    body = avatar.body
    y = body.vertices[:, 1]
    torso = (y > 0.0) & (y < 0.45) & (np.abs(body.vertices[:, 0]) < 0.2)
    faces = body.faces[torso[body.faces].all(axis=1)]
    used = np.unique(faces)
    remap = np.full(len(body.vertices), -1)
    remap[used] = np.arange(len(used))
    normals = VertexNormals(body.faces, len(body.vertices))(body.vertices)
    mesh = MeshData((body.vertices[used] + 0.01 * normals[used]).astype(np.float32), remap[faces],
                    skin_bones=body.skin_bones[used], skin_weights=body.skin_weights[used])
    return GarmentData("top", "tshirt", mesh)


def demo_keyframe_set(count: int = 3):
    """A KeyframeSet of `count` demo-bag frames (image, camera info and recorded body parameters paired by stamp)."""
    from cha_ros.bag import BagReader
    from cha_ros.conversions import get_message, stamp_to_ns
    from cha_ros.recon_node import select_evenly

    by_topic: dict[str, dict[int, object]] = {}
    for topic, type_name, _, raw in BagReader(REPO / "bags" / "demo").messages(
            ["/camera/image_raw", "/camera/camera_info", "/recorded/body_params"]):
        msg = BagReader.deserialize(type_name, raw)
        by_topic.setdefault(topic, {})[stamp_to_ns(msg.header.stamp)] = msg
    stamps = sorted(set.intersection(*(set(messages) for messages in by_topic.values())))
    msg = get_message("cha_msgs/KeyframeSet")()
    for index in select_evenly(len(stamps), count):
        stamp = stamps[index]
        msg.images.append(by_topic["/camera/image_raw"][stamp])
        msg.camera_infos.append(by_topic["/camera/camera_info"][stamp])
        msg.body_params.append(by_topic["/recorded/body_params"][stamp])
        msg.source_indices.append(index)
        msg.yaw.append(0.0)
        msg.reasons.append("test")
    return msg


def walking_motion(avatar, frames: int) -> list[tuple[SmplxParams, list[np.ndarray]]]:
    """`frames` frames: (params, garments) with a walking-like pose and garments that deviate from
    their skinned pose by a smooth swing (up to 4 cm), 1.5 mm wrinkles and 20 vertices 6 cm astray."""
    poser = AvatarPoser(avatar)
    motion = []
    for frame in range(frames):
        rng = np.random.default_rng(7)  # the same wrinkles and stray vertices on every frame
        phase = 0.2 * frame
        body_pose = np.zeros((21, 3), np.float32)
        body_pose[0, 0], body_pose[1, 0] = 0.5 * np.sin(phase), -0.5 * np.sin(phase)
        body_pose[15, 2], body_pose[16, 2] = -0.9, 0.9
        params = SmplxParams(global_orient=np.array([0.0, 0.3 * phase, 0.0], np.float32), body_pose=body_pose,
                             transl=np.array([0.05 * frame, 0.0, 2.0], np.float32))
        _, skinned = poser.pose(params)
        garments = []
        for garment, rest in zip(skinned, (g.mesh.vertices for g in avatar.garments)):
            swing = 0.04 * np.sin(3.0 * rest[:, 1:2] + phase) * np.array([1.0, 0.3, 0.6])
            noise = rng.normal(0.0, 1.5e-3, garment.shape)
            jumps = np.zeros_like(garment)
            jumps[rng.choice(len(garment), 20, replace=False)] = 0.06 * rng.normal(size=(20, 3))
            garments.append((garment + swing + noise + jumps).astype(np.float32))
        motion.append((params, garments))
    return motion
