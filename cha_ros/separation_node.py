"""Node `segmenter`: the cloth-separation stage (cha_core.separation.separate). It pairs the
reconstructor's canonical mesh with the keyframe set it was built from (same header stamp),
separates the garments from the body by multi-frame joint segmentation (Eq. 8), builds the
inner body, and publishes the result latched: an AvatarModel whose body is the inner body and
whose garments are the raw garment regions (the recovery stage turns them into rest-state
templates), plus the labelled canonical mesh for viewers.

Topics: sub `keyframes` (cha_msgs/KeyframeSet, latched), `canonical_mesh` (cha_msgs/TriangleMesh,
latched); pub `segmented_avatar` (cha_msgs/AvatarModel, latched), `labelled_mesh`
(cha_msgs/TriangleMesh with labels + class_names, latched). Seconds per step on /diagnostics, and
the progress of a run while it works (node_tools.BuildProgress, stage `separation`).
Each separation gets a new avatar id `<avatar_id_prefix>-<n>` (version 1), so edits of one
avatar (version + 1) never collide with the next reconstruction.
"""
from __future__ import annotations

import sys
import time
from collections import OrderedDict
from pathlib import Path

from cha_msgs.msg import AvatarModel, KeyframeSet, TriangleMesh
from rclpy.node import Node

from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG
from cha_core.avatar import MeshData
from cha_core.avatar.model import load_avatar
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.separation.segmentation import DEFAULT_WEIGHTS, Segmenter
from cha_core.separation.separate import SeparationConfig, keyframes_from_arrays, separate_clothing
from cha_core.render import SEMANTIC_CLASSES, Renderer
from cha_ros.conversions import KeyframeInputs, avatar_to_msg, keyframe_inputs_from_msg, mesh_from_msg, mesh_to_msg, stamp_to_ns
from cha_ros.node_tools import (LATCHED, BuildProgress, Diagnostics, LatestWorker, declare, declare_config,
                               declare_torch_threads, guarded, run_node)


class SegmenterNode(Node):
    def __init__(self, **node_options):
        super().__init__("segmenter", **node_options)
        weights = declare(self, "segmentation_weights", "",
                          "clothing segmentation checkpoint; empty: the shipped cha_core/separation/weights/segmentation.pt")
        body_avatar = declare(self, "body_avatar", "", "avatar .npz whose anny body and skeleton the person was "
                              "reconstructed around (its garments are ignored); empty: the mean body")
        self.avatar_id_prefix = declare(self, "avatar_id_prefix", "reconstructed",
                                        "id of each separated avatar: <prefix>-<n>")
        self.config = declare_config(self, SeparationConfig)
        self.config.validate()
        self.keyframe_sets_kept = declare(self, "keyframe_sets_kept", 4,
                                          "recent keyframe sets kept to pair with a late canonical mesh")
        if self.keyframe_sets_kept < 1:
            raise ValueError(f"keyframe_sets_kept must be >= 1, got {self.keyframe_sets_kept}")
        declare_torch_threads(self)
        self.assumed_vertical_fov_deg = declare(
            self, "assumed_vertical_fov_deg", DEFAULT_VERTICAL_FOV_DEG,
            "vertical field of view (degrees) of keyframes without camera info or pinhole parameters (as hps assumes)")
        self.segmenter = Segmenter.load(Path(weights) if weights else DEFAULT_WEIGHTS)
        self.body_avatar = load_avatar(body_avatar) if body_avatar else make_body_avatar(None, "mean_body")
        self.keyframe_sets: OrderedDict[int, KeyframeInputs] = OrderedDict()
        self.waiting_mesh: tuple[MeshData, object] | None = None
        self.separations = 0
        self.diagnostics = Diagnostics(self)
        self.avatar_publisher = self.create_publisher(AvatarModel, "segmented_avatar", LATCHED)
        self.labels_publisher = self.create_publisher(TriangleMesh, "labelled_mesh", LATCHED)
        self.create_subscription(KeyframeSet, "keyframes",
                                 guarded(self.diagnostics, "keyframes", self.on_keyframes), LATCHED)
        self.create_subscription(TriangleMesh, "canonical_mesh",
                                 guarded(self.diagnostics, "canonical_mesh", self.on_mesh), LATCHED)
        self.diagnostics.ok("waiting for a canonical mesh", separations=0, busy=False)
        self.worker = LatestWorker("segmenter", self.separate, self.on_failure, context=Renderer)

    def on_keyframes(self, msg: KeyframeSet) -> None:
        self.keyframe_sets[stamp_to_ns(msg.header.stamp)] = keyframe_inputs_from_msg(msg, self.assumed_vertical_fov_deg)
        while len(self.keyframe_sets) > self.keyframe_sets_kept:
            self.keyframe_sets.popitem(last=False)
        self.start_if_paired()

    def on_mesh(self, msg: TriangleMesh) -> None:
        mesh = mesh_from_msg(msg, self.body_avatar.skeleton.bone_count)
        self.waiting_mesh = (mesh, msg.header.stamp)
        self.start_if_paired()

    def start_if_paired(self) -> None:
        if self.waiting_mesh is None:
            return
        mesh, stamp = self.waiting_mesh
        inputs = self.keyframe_sets.get(stamp_to_ns(stamp))
        if inputs is None:
            waiting = f"canonical mesh waits for its keyframe set (stamp {stamp.sec}.{stamp.nanosec:09d})"
            self.get_logger().info(waiting)
            self.diagnostics.ok(waiting)
            return
        self.waiting_mesh = None
        self.worker.submit((mesh, inputs, stamp))

    def on_failure(self, error: Exception) -> None:
        self.diagnostics.drop("canonical_mesh", f"{type(error).__name__}: {error}")
        self.diagnostics.ok(busy=False)

    def separate(self, renderer: Renderer, item: tuple[MeshData, KeyframeInputs, object]) -> None:
        mesh, inputs, stamp = item
        self.diagnostics.ok("separating", busy=True)
        progress = BuildProgress(self.diagnostics, "separation")
        progress("start", 0.0)
        log = self.get_logger()
        log.info(f"separating garments of a {len(mesh.vertices)}-vertex canonical mesh over {len(inputs.images)} keyframes")
        started = time.perf_counter()
        keyframes = keyframes_from_arrays(inputs.images, inputs.cameras, inputs.global_orient, inputs.body_pose,
                                          inputs.transl)
        result = separate_clothing(self.body_avatar, mesh.vertices, mesh.faces, keyframes, self.segmenter,
                                   renderer, self.config, progress)
        if self.worker.stopping:
            return
        self.separations += 1
        avatar = result.avatar
        avatar.avatar_id, avatar.version = f"{self.avatar_id_prefix}-{self.separations}", 1
        labelled = MeshData(vertices=mesh.vertices, faces=mesh.faces, labels=result.labels.astype("int32"),
                            class_names=list(SEMANTIC_CLASSES))
        self.labels_publisher.publish(mesh_to_msg(labelled, frame_id="canonical", stamp=stamp))
        self.avatar_publisher.publish(avatar_to_msg(avatar, stamp))
        total = time.perf_counter() - started
        garments = ", ".join(f"{garment.name} ({len(garment.mesh.vertices)} vertices, {garment.material_preset})"
                             for garment in avatar.garments) or "none"
        log.info(f"published {avatar.avatar_id}: inner body {len(avatar.body.vertices)} vertices, garments: "
                 f"{garments}; " + ", ".join(f"{step} {seconds:.2f} s" for step, seconds in result.seconds.items()))
        self.diagnostics.ok("published segmented avatar", busy=False, separations=self.separations,
                            avatar_id=avatar.avatar_id, garments=len(avatar.garments), seconds_total=f"{total:.2f}",
                            **{f"seconds_{step}": f"{value:.2f}" for step, value in result.seconds.items()})
        if not avatar.garments:
            self.diagnostics.warn("no garment class found on the canonical mesh: the avatar has only its body")
        self.diagnostics.publish()

    def destroy_node(self) -> None:
        self.worker.stop()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(SegmenterNode, argv)


if __name__ == "__main__":
    sys.exit(main())
