"""Node `reconstructor`: turns the latched cha_msgs/KeyframeSet into the canonical clothed
avatar mesh (cha_core.recon) and publishes it latched as cha_msgs/TriangleMesh, with
per-vertex skin weights from the nearest body vertex.

A reconstruction takes tens of seconds to minutes on a CPU, so it runs in a worker thread
(node_tools.LatestWorker): the node keeps validating messages and publishing /diagnostics
meanwhile, and its progress there (node_tools.BuildProgress, stage `recon`). A keyframe set that
arrives during a run replaces any set still waiting; the newest one runs next, once it has stood
`settle_s` unreplaced.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from cha_msgs.msg import KeyframeSet, TriangleMesh
from rclpy.node import Node

from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG
from cha_core.avatar import MeshData
from cha_core.avatar.model import load_avatar
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.recon.model import FUSIONS, load_implicit, load_normal_net
from cha_core.recon.reconstruct import WEIGHTS_DIR, BodyPrior, Reconstructor, make_keyframes
from cha_core.recon.surface import ExtractionConfig
from cha_core.render import Renderer
from cha_ros.conversions import KeyframeInputs, keyframe_inputs_from_msg, mesh_to_msg
from cha_ros.node_tools import (LATCHED, BuildProgress, Diagnostics, LatestWorker, declare, declare_config,
                               declare_torch_threads, guarded, run_node)

def shipped_implicit_path(fusion: str) -> Path:
    return WEIGHTS_DIR / ("implicit.pt" if fusion == "attention" else f"implicit_{fusion}.pt")


class ReconstructorNode(Node):
    def __init__(self, **node_options):
        super().__init__("reconstructor", **node_options)
        fusion = declare(self, "fusion", "attention",
                         "frame fusion of the implicit network: attention or average (selects the shipped weights)")
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
        normal_weights = declare(self, "normal_weights", "",
                                 "NormalNet weights or checkpoint; empty: the shipped "
                                 "cha_core/recon/weights/normal_net.pt")
        implicit_weights = declare(self, "implicit_weights", "",
                                   "ImplicitReconstructor weights; empty: the shipped file for `fusion`")
        extraction = declare_config(self, ExtractionConfig, prefix="extraction.")
        self.max_frames = declare(self, "max_frames", 0, "keyframes used (evenly spread over the set); 0 = all")
        self.image_size = declare(self, "image_size", 128, "working resolution of the networks, px "
                                  "(the shipped weights were trained at 128)")
        body_avatar = declare(self, "body_avatar", "",
                              "avatar .npz whose anny body the clothing is reconstructed around; empty: the mean body")
        if self.max_frames < 0 or self.image_size < 16:
            raise ValueError(f"need max_frames >= 0 and image_size >= 16, got {self.max_frames}, {self.image_size}")
        declare_torch_threads(self)
        implicit_path = Path(implicit_weights) if implicit_weights else shipped_implicit_path(fusion)
        normal_path = Path(normal_weights) if normal_weights else WEIGHTS_DIR / "normal_net.pt"
        implicit = load_implicit(implicit_path)
        if implicit.config.fusion != fusion:
            raise ValueError(f"{implicit_path} was trained with {implicit.config.fusion} fusion, not {fusion}")
        self.assumed_vertical_fov_deg = declare(
            self, "assumed_vertical_fov_deg", DEFAULT_VERTICAL_FOV_DEG,
            "vertical field of view (degrees) of keyframes without camera info or pinhole parameters (as hps assumes)")
        self.reconstructor = Reconstructor(load_normal_net(normal_path), implicit, extraction,
                                           padding=declare(self, "padding", 0.15,
                                                           "metres around the body box searched for clothing"))
        avatar = load_avatar(body_avatar) if body_avatar else make_body_avatar(None, "mean_body")
        self.body = BodyPrior.from_avatar(avatar)
        settle_s = declare(self, "settle_s", 1.0, "seconds a keyframe set must stand unreplaced before its "
                           "reconstruction starts (the frame selector improves a set in quick bursts)")
        self.diagnostics = Diagnostics(self)
        self.publisher = self.create_publisher(TriangleMesh, "canonical_mesh", LATCHED)
        self.create_subscription(KeyframeSet, "keyframes",
                                 guarded(self.diagnostics, "keyframes", self.on_keyframes), LATCHED)
        self.reconstructions = 0
        self.diagnostics.ok("waiting for keyframes", reconstructions=0, busy=False)
        self.worker = LatestWorker("reconstructor", self.reconstruct, self.on_failure, settle_s, Renderer)

    def on_keyframes(self, msg: KeyframeSet) -> None:
        inputs = keyframe_inputs_from_msg(msg, self.assumed_vertical_fov_deg)
        replaced = self.worker.submit((inputs, msg.header.stamp))
        self.get_logger().info(f"queued {len(inputs.images)} keyframes"
                               + (" (replacing a set still waiting)" if replaced else ""))

    def on_failure(self, error: Exception) -> None:
        self.diagnostics.drop("keyframes", f"{type(error).__name__}: {error}")
        self.diagnostics.ok(busy=False)

    def reconstruct(self, renderer: Renderer, item: tuple[KeyframeInputs, object]) -> None:
        inputs, stamp = item
        selected = select_evenly(len(inputs.images), self.max_frames)
        self.diagnostics.ok("reconstructing", busy=True)
        progress = BuildProgress(self.diagnostics, "recon")
        progress("keyframes", 0.0)
        log = self.get_logger()
        log.info(f"reconstructing from {len(selected)} of {len(inputs.images)} keyframes, "
                 f"grid {self.reconstructor.extraction.resolution}")
        started = time.perf_counter()
        frames = make_keyframes(renderer, self.body, inputs.images[selected], [inputs.cameras[i] for i in selected],
                                inputs.global_orient[selected], inputs.body_pose[selected], inputs.transl[selected],
                                self.image_size)
        seconds = {"keyframes": time.perf_counter() - started}
        mesh = self.reconstructor.reconstruct(frames, self.body, progress)
        seconds.update(mesh.seconds)
        log.info("steps: " + ", ".join(f"{step} {value:.2f} s" for step, value in seconds.items()))
        msg = mesh_to_msg(MeshData(vertices=mesh.vertices, faces=mesh.faces, skin_bones=mesh.skin_bones,
                                   skin_weights=mesh.skin_weights), frame_id="canonical", stamp=stamp)
        if self.worker.stopping:
            return
        self.publisher.publish(msg)
        self.reconstructions += 1
        total = sum(seconds.values())
        log.info(f"published canonical mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
                 f"{mesh.evaluations} SDF evaluations, {total:.1f} s in all")
        self.diagnostics.ok("published canonical mesh", busy=False, reconstructions=self.reconstructions,
                            vertices=len(mesh.vertices), faces=len(mesh.faces), frames_used=len(selected),
                            seconds_total=f"{total:.2f}",
                            **{f"seconds_{step}": f"{value:.2f}" for step, value in seconds.items()})
        self.diagnostics.publish()  # the timing of this run, before the next run starts

    def destroy_node(self) -> None:
        self.worker.stop()
        super().destroy_node()


def select_evenly(count: int, wanted: int) -> list[int]:
    """`wanted` indices spread evenly over range(count) (all of them if wanted is 0 or >= count)."""
    if wanted <= 0 or wanted >= count:
        return list(range(count))
    return sorted({round(i * (count - 1) / max(wanted - 1, 1)) for i in range(wanted)})


def main(argv: list[str] | None = None) -> int:
    return run_node(ReconstructorNode, argv)


if __name__ == "__main__":
    sys.exit(main())
