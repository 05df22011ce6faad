"""segmenter and recovery nodes, in-process, and the LatestWorker they run on: a canonical mesh is
paired with its keyframe set by stamp and separated into an inner body and typed garments; the
recovery node turns a separated avatar into rest-state garments within the vertex budget;
malformed messages are dropped with an ERROR on /diagnostics while the nodes keep serving."""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import trimesh


from helpers import REPO, demo_keyframe_set, is_monotone_to_100, published_progress, spin_until  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from cha_core.avatar import MeshData, load_avatar  # noqa: E402
from cha_ros.conversions import avatar_from_msg, avatar_to_msg, get_message, mesh_from_msg, mesh_to_msg  # noqa: E402
from cha_ros.node_tools import LATCHED, BuildProgress, Diagnostics, LatestWorker  # noqa: E402
from cha_ros.recovery_node import RecoveryNode  # noqa: E402
from cha_ros.separation_node import SegmenterNode  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

KeyframeSet = get_message("cha_msgs/KeyframeSet")
TriangleMesh = get_message("cha_msgs/TriangleMesh")
AvatarModel = get_message("cha_msgs/AvatarModel")
DEMO_AVATAR = REPO / "bags" / "demo_avatar.npz"


def merged_demo_mesh() -> MeshData:
    """The demo avatar's body and garments as one canonical mesh (a stand-in reconstruction)."""
    avatar = load_avatar(DEMO_AVATAR)
    meshes = [avatar.body] + [garment.mesh for garment in avatar.garments]
    offsets = np.cumsum([0] + [len(mesh.vertices) for mesh in meshes[:-1]])
    return MeshData(vertices=np.concatenate([mesh.vertices for mesh in meshes]),
                    faces=np.concatenate([mesh.faces + offset for mesh, offset in zip(meshes, offsets)]))


class Probe:
    def __init__(self, context, executor, node_name: str):
        self.node = Node("probe", context=context)
        executor.add_node(self.node)
        self.node_name = node_name
        self.received, self.diagnostics = {}, []
        self.publishers = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, 50)

    def publisher(self, topic: str, msg_type):
        self.publishers[topic] = self.node.create_publisher(msg_type, topic, LATCHED)
        return self.publishers[topic]

    def listen(self, topic: str, msg_type) -> None:
        self.received[topic] = []
        self.node.create_subscription(msg_type, topic, self.received[topic].append, LATCHED)

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.diagnostics += [(s.level, s.message, {v.key: v.value for v in s.values}) for s in msg.status
                             if s.name.endswith(self.node_name)]

    def said(self, text: str, level=None) -> bool:
        return any(text in message and (level is None or lvl == level) for lvl, message, _ in self.diagnostics)


def test_latest_worker_runs_the_newest_item_after_it_settles_and_survives_errors():
    ran, errors, started = [], [], threading.Event()
    release = threading.Event()

    def work(_, item):
        if item == "boom":
            raise RuntimeError("bad item")
        started.set()
        release.wait(5.0)
        ran.append(item)

    worker = LatestWorker("test", work, errors.append, settle_s=0.2)
    try:
        assert worker.submit("first") is False
        assert started.wait(2.0) and worker.busy
        assert worker.submit("second") is False
        assert worker.submit("third") is True and worker.pending == "third"   # replaced while waiting
        release.set()
        deadline = time.monotonic() + 5.0
        while len(ran) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ran == ["first", "third"] and worker.pending is None
        worker.submit("boom")
        while not errors and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [str(error) for error in errors] == ["bad item"]
        submitted = time.monotonic()
        worker.submit("after the error")
        while len(ran) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ran[-1] == "after the error" and time.monotonic() - submitted >= 0.2   # settled first
    finally:
        worker.stop()
    with pytest.raises(ValueError, match="settle_s"):
        LatestWorker("bad", work, errors.append, settle_s=-1.0)


def test_build_progress_reports_on_diagnostics_at_most_four_times_a_second_and_always_at_100(rclpy_context,
                                                                                             executor):
    node = Node("builder", context=rclpy_context)
    executor.add_node(node)
    probe = Probe(rclpy_context, executor, "builder")
    progress = BuildProgress(Diagnostics(node), "recon")
    assert spin_until(executor, lambda: probe.node.count_publishers("/diagnostics") > 0
                      and node.count_subscribers("/diagnostics") > 0)
    progress("normals", 0.0)        # published at once
    progress("surface", 40.7)       # within 0.25 s of the last report: kept for the next one
    progress("skinning", 100.0)     # the end is always published
    assert spin_until(executor, lambda: len(probe.diagnostics) >= 2)
    (_, first, first_values), (_, last, last_values) = probe.diagnostics[:2]
    assert (first, first_values["step"], first_values["progress"]) == ("building: recon 0 %", "normals", "0")
    assert (last, last_values["stage"], last_values["progress"]) == ("building: recon 100 %", "recon", "100")
    progress("surface", 99.9)       # rounded down: 100 means done
    assert spin_until(executor, lambda: any(message == "building: recon 99 %" for _, message, _ in probe.diagnostics),
                      timeout=3.0)   # the 1 Hz report


def test_segmenter_pairs_the_mesh_with_its_keyframes_and_drops_bad_meshes(rclpy_context, executor, one_torch_thread):
    probe = Probe(rclpy_context, executor, "segmenter")
    keyframes = probe.publisher("keyframes", KeyframeSet)
    meshes = probe.publisher("canonical_mesh", TriangleMesh)
    probe.listen("segmented_avatar", AvatarModel)
    probe.listen("labelled_mesh", TriangleMesh)
    node = SegmenterNode(context=rclpy_context, parameter_overrides=[
        Parameter("body_avatar", value=str(DEMO_AVATAR)), Parameter("inner_body.poisson_depth", value=7)])
    executor.add_node(node)
    assert spin_until(executor, lambda: meshes.get_subscription_count() > 0, timeout=10.0)

    mesh = merged_demo_mesh()
    nan_mesh = mesh_to_msg(MeshData(vertices=np.where(np.arange(len(mesh.vertices))[:, None] == 0, np.nan,
                                                      mesh.vertices).astype(np.float32), faces=mesh.faces))
    meshes.publish(nan_mesh)
    assert spin_until(executor, lambda: probe.said("NaN", DiagnosticStatus.ERROR))
    bad_faces = mesh_to_msg(mesh)
    bad_faces.faces[0] = len(mesh.vertices) + 5
    meshes.publish(bad_faces)
    assert spin_until(executor, lambda: probe.said("face indices", DiagnosticStatus.ERROR))

    keyframe_set = demo_keyframe_set(4)
    keyframe_set.header.stamp.sec = 42
    good = mesh_to_msg(mesh)
    good.header.stamp.sec = 42
    meshes.publish(good)                     # before its keyframe set: it waits for it
    assert spin_until(executor, lambda: node.waiting_mesh is not None)
    spin_until(executor, lambda: probe.received["segmented_avatar"], timeout=1.0)
    assert not probe.received["segmented_avatar"] and node.worker.pending is None
    keyframes.publish(keyframe_set)
    assert spin_until(executor, lambda: probe.received["segmented_avatar"], timeout=120.0), "no segmented avatar"
    avatar = avatar_from_msg(probe.received["segmented_avatar"][-1])
    assert avatar.avatar_id == "reconstructed-1" and avatar.version == 1
    kinds = {garment.garment_type for garment in avatar.garments}
    assert kinds & {"tshirt", "longsleeve", "tanktop"} and kinds & {"pants", "shorts", "skirt"}
    assert trimesh.Trimesh(avatar.body.vertices, avatar.body.faces, process=False).is_watertight
    assert spin_until(executor, lambda: probe.received["labelled_mesh"])
    labelled = mesh_from_msg(probe.received["labelled_mesh"][-1])
    assert labelled.labels.shape == (len(mesh.vertices),) and "upper_garment" in labelled.class_names
    assert spin_until(executor, lambda: any(values.get("separations") == "1" and "seconds_inner_body" in values
                                            for _, _, values in probe.diagnostics))
    assert is_monotone_to_100(published_progress(probe.diagnostics, "separation"))


def test_recovery_node_rests_the_garments_within_the_budget_and_drops_bad_avatars(rclpy_context, executor,
                                                                                  one_torch_thread):
    probe = Probe(rclpy_context, executor, "recovery")
    segmented = probe.publisher("segmented_avatar", AvatarModel)
    probe.listen("avatar", AvatarModel)
    node = RecoveryNode(context=rclpy_context, parameter_overrides=[
        Parameter("target_vertex_count", value=600), Parameter("recovery.max_iterations", value=8)])
    executor.add_node(node)
    assert spin_until(executor, lambda: segmented.get_subscription_count() > 0, timeout=10.0)

    segmented.publish(AvatarModel())
    assert spin_until(executor, lambda: probe.said("no skeleton", DiagnosticStatus.ERROR))
    avatar = load_avatar(DEMO_AVATAR)
    bare = avatar_to_msg(avatar)
    bare.garments = []
    segmented.publish(bare)
    assert spin_until(executor, lambda: probe.said("no garments", DiagnosticStatus.ERROR))
    nan_garment = avatar_to_msg(avatar)
    nan_garment.garments[0].mesh.vertices[4] = math.inf
    segmented.publish(nan_garment)
    assert spin_until(executor, lambda: probe.said("NaN or inf", DiagnosticStatus.ERROR))

    segmented.publish(avatar_to_msg(avatar))
    assert spin_until(executor, lambda: probe.received["avatar"], timeout=180.0), "no recovered avatar"
    rested = avatar_from_msg(probe.received["avatar"][-1])
    assert [g.name for g in rested.garments] == [g.name for g in avatar.garments]
    assert all(len(g.mesh.vertices) <= 600 and np.isfinite(g.mesh.vertices).all() for g in rested.garments)
    assert (rested.avatar_id, rested.version) == (avatar.avatar_id, avatar.version)
    assert spin_until(executor, lambda: any(values.get("recoveries") == "1" for _, _, values in probe.diagnostics))
    values = next(values for _, _, values in reversed(probe.diagnostics) if values.get("recoveries") == "1")
    assert all(f"{g.name}_wrinkle_energy_removed" in values for g in avatar.garments)
    # the run's progress, from 0 to 100 (8 Newton iterations per garment, throttled to 4 reports a second)
    progress = published_progress(probe.diagnostics, "recovery")
    assert progress[0] == 0 and is_monotone_to_100(progress) and len(set(progress)) >= 3
    assert values["progress"] == "100"
