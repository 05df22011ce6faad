"""reconstructor node, in-process: a keyframe set made of bags/demo frames becomes a latched,
closed, skinned canonical mesh around the demo body; malformed keyframe sets are dropped with an
ERROR on /diagnostics while the node keeps serving; a newer set during a run is run next."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import trimesh


from helpers import REPO, demo_keyframe_set, is_monotone_to_100, published_progress, spin_until  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from cha_core.avatar import load_avatar  # noqa: E402
from cha_ros.conversions import get_message, keyframe_inputs_from_msg, mesh_from_msg  # noqa: E402
from cha_ros.node_tools import LATCHED  # noqa: E402
from cha_ros.recon_node import ReconstructorNode, select_evenly, shipped_implicit_path  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

KeyframeSet = get_message("cha_msgs/KeyframeSet")
TriangleMesh = get_message("cha_msgs/TriangleMesh")
DEMO_BAG = REPO / "bags" / "demo"
DEMO_AVATAR = REPO / "bags" / "demo_avatar.npz"
STEPS = ("keyframes", "normals", "image_features", "surface", "skinning")


@pytest.fixture(scope="module")
def demo_keyframes():
    return demo_keyframe_set()


class Probe:
    def __init__(self, context, executor):
        self.node = Node("probe", context=context)
        executor.add_node(self.node)
        self.meshes, self.diagnostics = [], []
        self.keyframes = self.node.create_publisher(KeyframeSet, "keyframes", LATCHED)
        self.node.create_subscription(TriangleMesh, "canonical_mesh", self.meshes.append, LATCHED)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, 50)

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.diagnostics += [(s.level, s.message, {v.key: v.value for v in s.values}) for s in msg.status
                             if s.name.endswith("reconstructor")]

    def errors(self, text: str) -> bool:
        return any(level == DiagnosticStatus.ERROR and text in message for level, message, _ in self.diagnostics)


def test_keyframe_inputs_crop_square_around_the_body(demo_keyframes):
    inputs = keyframe_inputs_from_msg(demo_keyframes)
    assert inputs.images.shape == (3, 256, 256, 3) and inputs.body_pose.shape == (3, 21, 3)
    for camera, transl in zip(inputs.cameras, inputs.transl):
        (u, v), = camera.project(transl[None].astype(np.float64))[0]
        assert 32 <= u < 224 and 0 <= v < 256  # the body root lies inside the crop, away from its sides


def test_reconstructs_a_closed_mesh_around_the_clothed_body_and_drops_bad_sets(rclpy_context, executor,
                                                                               demo_keyframes, one_torch_thread):
    probe = Probe(rclpy_context, executor)
    node = ReconstructorNode(context=rclpy_context, parameter_overrides=[
        Parameter("extraction.resolution", value=128), Parameter("body_avatar", value=str(DEMO_AVATAR))])
    executor.add_node(node)
    assert spin_until(executor, lambda: probe.keyframes.get_subscription_count() > 0, timeout=10.0)

    probe.keyframes.publish(KeyframeSet())
    assert spin_until(executor, lambda: probe.errors("no images"))
    mismatched = copy.deepcopy(demo_keyframes)
    mismatched.camera_infos.pop()
    probe.keyframes.publish(mismatched)
    assert spin_until(executor, lambda: probe.errors("differ in length"))
    nan_params = copy.deepcopy(demo_keyframes)
    nan_params.body_params[1].transl[0] = math.nan
    probe.keyframes.publish(nan_params)
    assert spin_until(executor, lambda: probe.errors("transl contains NaN"))
    blank = copy.deepcopy(demo_keyframes)
    blank.images[0].width = 0
    probe.keyframes.publish(blank)
    assert spin_until(executor, lambda: probe.errors("zero size"))
    assert not probe.meshes and node.worker.pending is None and node.reconstructions == 0

    probe.keyframes.publish(demo_keyframes)
    assert spin_until(executor, lambda: probe.meshes, timeout=300.0), "no canonical mesh"
    mesh = mesh_from_msg(probe.meshes[-1], bone_count=node.body.bone_count)
    assert np.isfinite(mesh.vertices).all() and len(mesh.faces) > 10_000
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight
    assert np.allclose(mesh.skin_weights.sum(axis=1), 1.0, atol=1e-3)
    # the box of the demo avatar's body and garments (the t-shirt and pants reach behind the back)
    avatar = load_avatar(DEMO_AVATAR)
    clothed = np.concatenate([avatar.body.vertices] + [garment.mesh.vertices for garment in avatar.garments])
    np.testing.assert_allclose(mesh.vertices.min(axis=0), clothed.min(axis=0), atol=0.02)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), clothed.max(axis=0), atol=0.02)
    assert spin_until(executor, lambda: any(values.get("reconstructions") == "1" for _, _, values in probe.diagnostics))
    timing = next(values for _, _, values in reversed(probe.diagnostics) if values.get("reconstructions") == "1")
    assert set(STEPS) <= {key[len("seconds_"):] for key in timing if key.startswith("seconds_")}
    assert all(float(timing[f"seconds_{step}"]) >= 0.0 for step in STEPS)
    assert timing["frames_used"] == "3" and timing["dropped"] == "4"
    progress = published_progress(probe.diagnostics, "recon")
    assert progress[0] == 0 and is_monotone_to_100(progress) and len(set(progress)) >= 3
    assert timing["stage"] == "recon" and timing["progress"] == "100"


def test_a_newer_set_during_a_run_runs_next_and_replaces_a_waiting_one(rclpy_context, executor, one_torch_thread):
    probe = Probe(rclpy_context, executor)
    node = ReconstructorNode(context=rclpy_context, parameter_overrides=[
        Parameter("extraction.resolution", value=64), Parameter("extraction.coarse", value=16),
        Parameter("body_avatar", value=str(DEMO_AVATAR))])
    executor.add_node(node)
    assert spin_until(executor, lambda: probe.keyframes.get_subscription_count() > 0, timeout=10.0)
    probe.keyframes.publish(demo_keyframe_set(3))
    assert spin_until(executor, lambda: any(values.get("busy") == "True" for _, _, values in probe.diagnostics))
    # the subscription callback itself: the middleware (depth 1) could drop the middle set before it
    node.on_keyframes(demo_keyframe_set(4))   # waits, then is replaced by the next one
    assert node.worker.pending is not None and len(node.worker.pending[0].images) == 4
    node.on_keyframes(demo_keyframe_set(2))
    assert spin_until(executor, lambda: len(probe.meshes) >= 2, timeout=300.0)
    assert spin_until(executor, lambda: any(values.get("reconstructions") == "2" for _, _, values in probe.diagnostics))
    used = {values["reconstructions"]: values["frames_used"] for _, _, values in probe.diagnostics
            if values.get("busy") == "False" and "frames_used" in values}
    assert used == {"1": "3", "2": "2"}
    spin_until(executor, lambda: len(probe.meshes) > 2, timeout=2.0)
    assert len(probe.meshes) == 2 and node.worker.pending is None



def test_bad_parameters_are_refused(rclpy_context):
    with pytest.raises(ValueError, match="fusion"):
        ReconstructorNode(context=rclpy_context, parameter_overrides=[Parameter("fusion", value="max")])
    with pytest.raises(ValueError, match="coarse"):
        ReconstructorNode(context=rclpy_context, parameter_overrides=[Parameter("extraction.resolution", value=100)])
    with pytest.raises(ValueError, match="trained with attention fusion"):
        ReconstructorNode(context=rclpy_context, parameter_overrides=[
            Parameter("fusion", value="average"),
            Parameter("implicit_weights", value=str(shipped_implicit_path("attention")))])
    average = ReconstructorNode(context=rclpy_context, parameter_overrides=[
        Parameter("fusion", value="average"), Parameter("body_avatar", value=str(DEMO_AVATAR))])
    assert average.reconstructor.implicit.config.fusion == "average"
    average.destroy_node()


def test_select_evenly():
    assert select_evenly(7, 0) == list(range(7))
    assert select_evenly(7, 3) == [0, 3, 6]
    assert select_evenly(2, 5) == [0, 1]
