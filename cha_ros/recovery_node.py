"""Node `recovery`: the cloth-recovery stage (cha_core.recovery.rest_state.recover_avatar). It takes
the segmenter's avatar (inner body + raw reconstructed garments), remeshes each garment by
C = L × K edge collapse, recovers its rest state by static equilibrium on the inner body
(Eq. 9–13), and publishes the animatable avatar latched on `avatar`, where the dynamics node
(and the avatar store, which saves it) take it.

Topics: sub `segmented_avatar` (cha_msgs/AvatarModel, latched); pub `avatar` (cha_msgs/AvatarModel,
latched). Per garment: vertices, wrinkle energy before/after and seconds on /diagnostics, and the
progress of a run while it works (node_tools.BuildProgress, stage `recovery`).
"""
from __future__ import annotations

import sys
import time

from cha_msgs.msg import AvatarModel
from rclpy.node import Node

from cha_core.avatar import Avatar
from cha_core.recovery.rest_state import AvatarRecoveryConfig, recover_avatar
from cha_ros.conversions import avatar_from_msg, avatar_to_msg
from cha_ros.node_tools import (LATCHED, BuildProgress, Diagnostics, LatestWorker, declare, declare_config,
                               declare_torch_threads, guarded, run_node)


class RecoveryNode(Node):
    def __init__(self, **node_options):
        super().__init__("recovery", **node_options)
        self.config = declare_config(self, AvatarRecoveryConfig, skip=("recovery.material",))
        self.config.validate()
        declare_torch_threads(self)
        self.frame_id = declare(self, "frame_id", "canonical", "frame_id of the published AvatarModel")
        self.recoveries = 0
        self.diagnostics = Diagnostics(self)
        self.publisher = self.create_publisher(AvatarModel, "avatar", LATCHED)
        self.create_subscription(AvatarModel, "segmented_avatar",
                                 guarded(self.diagnostics, "segmented_avatar", self.on_segmented), LATCHED)
        self.diagnostics.ok("waiting for a segmented avatar", recoveries=0, busy=False)
        self.worker = LatestWorker("recovery", self.recover, self.on_failure)

    def on_segmented(self, msg: AvatarModel) -> None:
        avatar = avatar_from_msg(msg)
        if not avatar.garments:
            raise ValueError(f"avatar {avatar.avatar_id!r} has no garments to recover")
        self.worker.submit((avatar, msg.header.stamp))

    def on_failure(self, error: Exception) -> None:
        self.diagnostics.drop("segmented_avatar", f"{type(error).__name__}: {error}")
        self.diagnostics.ok(busy=False)

    def recover(self, _, item: tuple[Avatar, object]) -> None:
        avatar, stamp = item
        self.diagnostics.ok("recovering", busy=True)
        progress = BuildProgress(self.diagnostics, "recovery")
        progress("start", 0.0)
        log = self.get_logger()
        log.info(f"recovering the rest state of {len(avatar.garments)} garments of {avatar.avatar_id}")
        started = time.perf_counter()
        rested, reports = recover_avatar(avatar, self.config, progress)
        if self.worker.stopping:
            return
        self.publisher.publish(avatar_to_msg(rested, stamp, self.frame_id))
        self.recoveries += 1
        values = {}
        for report in reports:
            log.info(f"{report.name}: {report.vertices_before} -> {report.vertices_after} vertices, wrinkle energy "
                     f"{report.wrinkle_energy_before:.3g} -> {report.wrinkle_energy_after:.3g} J, "
                     f"{report.iterations} iterations{'' if report.converged else ' (not converged)'}, remesh "
                     f"{report.remesh_seconds:.1f} s, recovery {report.recovery_seconds:.1f} s")
            values[f"{report.name}_vertices"] = report.vertices_after
            values[f"{report.name}_wrinkle_energy_removed"] = (
                f"{1.0 - report.wrinkle_energy_after / max(report.wrinkle_energy_before, 1e-12):.1%}")
            values[f"{report.name}_seconds"] = f"{report.remesh_seconds + report.recovery_seconds:.2f}"
        total = time.perf_counter() - started
        log.info(f"published avatar {rested.avatar_id} v{rested.version} in {total:.1f} s")
        self.diagnostics.ok("published avatar", busy=False, recoveries=self.recoveries, avatar_id=rested.avatar_id,
                            seconds_total=f"{total:.2f}", **values)
        unconverged = [report.name for report in reports if not report.converged]
        if unconverged:
            self.diagnostics.warn(f"recovery stopped short of its tolerance on {unconverged} "
                                  f"(max_iterations {self.config.recovery.max_iterations})")
        self.diagnostics.publish()

    def destroy_node(self) -> None:
        self.worker.stop()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(RecoveryNode, argv)


if __name__ == "__main__":
    sys.exit(main())
