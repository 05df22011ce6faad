"""dynamics node: animates the current avatar's body and garments with each frame's body parameters.

Topics: sub `avatar` (cha_msgs/AvatarModel, LATCHED), sub `body_params` (cha_msgs/BodyParams,
NEWEST_ONLY), sub `camera/camera_info` (sensor_msgs/CameraInfo, NEWEST_ONLY: the image size of
pinhole body parameters' camera, the viewer whose out-of-view garments the planner skips);
pub `avatar_frame` (cha_msgs/AvatarFrame, NEWEST_ONLY: posed body + garments,
per-stage ms, the effects planner's decisions and the quality tier), pub `preview_avatar`
(cha_msgs/AvatarModel, LATCHED: the body-only model of the frames streamed before any avatar
exists) and pub `avatar_marker` (visualization_msgs/Marker TRIANGLE_LIST, decimated preview at
`marker_rate_hz`).

The algorithm is cha_core.dynamics.runtime.GarmentAnimator (solver `skinning`, `network`,
`network+global` or `reference`; for the network solvers the deadline controller of
cha_core.dynamics.tiers picks the quality tier per frame from the callback's measured time); this
node converts messages, reports on /diagnostics (the tier, per effect how often the planner
dropped it and the ms that saved; WARN while a frame takes longer than the frame time: newest-only
input then drops frames, which the animator bridges) and logs the planner's decisions and tier
whenever they change.

Before the first avatar arrives, every frame's body is posed on `preview_body_avatar`'s body (the
person's body streams from the first frame while the avatar is built): AvatarFrames of the
body-only model published on `preview_avatar` (avatar_id `preview:<body>`), no garments.
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from rclpy.node import Node
from sensor_msgs.msg import CameraInfo

from cha_core.avatar.model import load_avatar
from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator
from cha_ros.conversions import (avatar_frame_to_msg, avatar_from_msg, avatar_to_msg, body_params_from_msg,
                                 get_message, stamp_to_ns, viewer_camera)
from cha_ros.marker import MarkerMirror
from cha_ros.node_tools import (LATCHED, NEWEST_ONLY, REPO, Diagnostics, declare, declare_config, declare_torch_threads,
                               guarded, repo_path, run_node)

NO_AVATAR_WARN_PERIOD_S = 2.0
OVERHEAD_SMOOTHING = 0.2  # weight of a new frame in the running estimate of the callback's own ms
BEHIND_WARN_PERIOD_S = 5.0
READY_MESSAGE = "ready: waiting for `avatar` and `body_params`"


class DynamicsNode(Node):
    def __init__(self, **node_options):
        super().__init__("dynamics", **node_options)
        config = declare_config(self, AnimatorConfig, skip=("checkpoint",))
        checkpoint = repo_path(declare(self, "checkpoint", str(Path(config.checkpoint).relative_to(REPO)),
                                       "dynamics network checkpoint (network solvers), relative to the repo"))
        config = replace(config, checkpoint=checkpoint)
        self.marker = MarkerMirror(self)
        self.default_frame_id = declare(self, "frame_id", "world",
                                        "frame_id of the output when body_params carry none")
        declare_torch_threads(self)
        self.diagnostics = Diagnostics(self)
        try:
            self.animator = GarmentAnimator(config)
        except FileNotFoundError as error:
            self.get_logger().fatal(str(error))
            raise SystemExit(2) from error
        self.preview: GarmentAnimator | None = None
        self.preview_frames = 0
        self.received_frames = 0
        self.published_frames = 0
        self.missed_frames = 0
        self.restarts = 0
        self.camera_info: CameraInfo | None = None
        self.last_no_avatar_warning = -float("inf")
        self.last_behind_warning = -float("inf")
        self.frame_publisher = self.create_publisher(get_message("cha_msgs/AvatarFrame"), "avatar_frame",
                                                     NEWEST_ONLY)
        self.preview_publisher = self.create_publisher(get_message("cha_msgs/AvatarModel"), "preview_avatar", LATCHED)
        preview_source = declare(self, "preview_body_avatar", "bags/demo_avatar.npz",
                                 "avatar .npz whose body streams before the first avatar arrives, relative to the "
                                 "repo (default: the body the demo graph pins; '' = the anny mean body, built in "
                                 "the background in ~15 s; 'none' = no preview)")
        if preview_source != "none":
            threading.Thread(target=self._load_preview, args=(preview_source,), name="preview", daemon=True).start()
        self.create_subscription(get_message("cha_msgs/AvatarModel"), "avatar",
                                 guarded(self.diagnostics, "avatar", self.on_avatar), LATCHED)
        self.create_subscription(get_message("cha_msgs/BodyParams"), "body_params",
                                 guarded(self.diagnostics, "body_params", self.on_body_params), NEWEST_ONLY)
        self.create_subscription(CameraInfo, "camera/camera_info",
                                 guarded(self.diagnostics, "camera_info", self.on_camera_info), NEWEST_ONLY)
        self.get_logger().info(f"solver {config.solver}" + (f", checkpoint {config.checkpoint}"
                                                             if config.uses_network else ""))
        self.get_logger().info(READY_MESSAGE)

    @property
    def avatar_key(self) -> tuple[str, int] | None:
        return self.animator.avatar_key

    def _load_preview(self, source: str) -> None:
        """Pose bodies on the preview body from now on (until the first avatar): load or build it."""
        try:
            if source:
                body = load_avatar(repo_path(source))
            else:
                from cha_core.avatar.body_avatar import make_body_avatar

                body = make_body_avatar(None, "mean_body")
            preview = replace(body, avatar_id=f"preview:{body.avatar_id}", version=0, garments=[])
            animator = GarmentAnimator(AnimatorConfig(solver="skinning", up=self.animator.config.up))
            animator.set_avatar(preview)
        except (OSError, ValueError) as error:
            self.diagnostics.warn(f"no body preview ({source or 'anny mean body'}): {error}")
            return
        self.preview_publisher.publish(avatar_to_msg(preview))
        self.preview = animator
        self.get_logger().info(f"body preview ready: {preview.avatar_id!r}, {len(preview.body.vertices)} vertices "
                               f"(streams until the first avatar)")

    def on_avatar(self, msg) -> None:
        if (msg.avatar_id, int(msg.version)) == self.avatar_key:
            return
        started = time.perf_counter()
        avatar = avatar_from_msg(msg)
        self.animator.set_avatar(avatar)
        triangles = self.marker.set_avatar(avatar)
        self.get_logger().info(
            f"avatar {avatar.avatar_id!r} v{avatar.version}: {len(avatar.body.vertices)} body vertices, garments "
            f"{[(g.name, len(g.mesh.vertices)) for g in avatar.garments]}, marker "
            f"{triangles} triangles, ready in {time.perf_counter() - started:.2f} s")
        self.diagnostics.ok("avatar received", avatar_id=avatar.avatar_id, avatar_version=avatar.version)

    def on_camera_info(self, msg: CameraInfo) -> None:
        if msg.width == 0 or msg.height == 0:
            raise ValueError(f"camera info has zero size {msg.width}x{msg.height}")
        self.camera_info = msg

    def on_body_params(self, msg) -> None:
        started = time.perf_counter()
        frame_index = self.received_frames
        self.received_frames += 1
        animator = self.animator if self.animator.avatar is not None else self.preview
        if animator is None:
            now = time.monotonic()
            if now - self.last_no_avatar_warning >= NO_AVATAR_WARN_PERIOD_S:
                self.last_no_avatar_warning = now
                self.diagnostics.warn(f"no avatar yet: dropping body_params frame {frame_index} "
                                      f"(waiting for `avatar`; the body preview is not ready)")
            return
        params = body_params_from_msg(msg)
        frame = animator.animate(params, stamp_to_ns(msg.header.stamp) * 1e-9, viewer_camera(msg, self.camera_info))
        if animator is self.animator and (frame.plan_changed or frame.restarted):
            self.get_logger().info(f"frame {frame_index} effects:\n  " + "\n  ".join(frame.effects))
        frame_id = msg.header.frame_id or self.default_frame_id
        stage_ms = dict(frame.stage_ms)
        stage_ms["dynamics"] = stage_ms.get("dynamics", 0.0) + 1e3 * (time.perf_counter() - started) - sum(
            frame.stage_ms.values())  # message conversion counts to the node's own stage
        out = avatar_frame_to_msg(animator.avatar, frame_index, frame.body, frame.garments, list(stage_ms),
                                  list(stage_ms.values()), msg.header.stamp, frame_id, frame.effects)
        self.frame_publisher.publish(out)
        if animator is self.preview:
            self.preview_frames += 1
            if self.marker.builder is None:
                self.marker.set_avatar(self.preview.avatar)
        else:
            self.published_frames += 1
            self.missed_frames += frame.missed_frames
            self.restarts += int(frame.restarted)
        self.marker.offer(frame.body, frame.garments, msg.header.stamp, frame_id)
        elapsed_ms = 1e3 * (time.perf_counter() - started)
        overhead = elapsed_ms - sum(frame.stage_ms.values())
        animator.extra_frame_ms += OVERHEAD_SMOOTHING * (overhead - animator.extra_frame_ms)
        self._report(elapsed_ms, frame.tier)

    def _report(self, elapsed_ms: float, tier: str | None) -> None:
        frame_ms = 1e3 * self.animator.config.frame_time_s
        values = dict(frames=self.published_frames, preview_frames=self.preview_frames, last_ms=f"{elapsed_ms:.2f}",
                      solver=self.animator.config.solver, tier=tier or "-", missed_frames=self.missed_frames,
                      restarts=self.restarts)
        for effect, savings in (self.animator.effect_savings if self.animator.avatar is not None else {}).items():
            values[f"skipped_{effect}"] = savings.skipped
            values[f"saved_ms_{effect}"] = f"{savings.saved_ms:.1f}"
        if elapsed_ms <= frame_ms:
            self.diagnostics.ok("streaming" if self.animator.avatar is not None else
                                "streaming the body preview (no avatar yet)", **values)
            return
        now = time.monotonic()
        if now - self.last_behind_warning >= BEHIND_WARN_PERIOD_S:
            self.last_behind_warning = now
            self.diagnostics.ok("streaming", **values)
            self.diagnostics.warn(
                f"falling behind: {elapsed_ms:.0f} ms per frame > {frame_ms:.0f} ms frame time; newest-only input "
                f"drops frames ({self.missed_frames} missed so far, bridged by skinning)")


def main(argv: list[str] | None = None) -> int:
    return run_node(DynamicsNode, argv)


if __name__ == "__main__":
    sys.exit(main())
