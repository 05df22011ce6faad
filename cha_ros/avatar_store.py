"""avatar_store node: loads a saved avatar and publishes it latched on `avatar`,
and/or saves every new avatar (id, version) seen on `avatar` to a folder.

Topics: pub `avatar` (cha_msgs/AvatarModel, LATCHED) when `load` is set;
sub `avatar` (LATCHED) when `save_dir` is set.
"""
from __future__ import annotations

import re
import sys
import zipfile
from pathlib import Path

from rclpy.node import Node

from cha_core.avatar import load_avatar, save_avatar
from cha_ros.conversions import avatar_from_msg, avatar_to_msg, get_message
from cha_ros.node_tools import LATCHED, Diagnostics, declare, guarded, run_node

AVATAR_FILE_ERRORS = (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError)
"""What a missing, truncated or foreign .npz file raises from load_avatar."""


def avatar_file_name(avatar_id: str, version: int) -> str:
    """`<avatar_id>_v<version>.npz` with characters outside [A-Za-z0-9_.-] replaced by '_'."""
    safe_id = re.sub(r"[^A-Za-z0-9_.-]", "_", avatar_id) or "avatar"
    return f"{safe_id}_v{version}.npz"


class AvatarStore(Node):
    def __init__(self, **node_options):
        super().__init__("avatar_store", **node_options)
        self.load_path = declare(self, "load", "", "saved avatar .npz to publish latched on `avatar` "
                                                    "at start ('' = publish nothing)")
        self.save_dir = declare(self, "save_dir", "", "folder to save each new avatar id/version "
                                                      "from `avatar` into ('' = do not save)")
        self.frame_id = declare(self, "frame_id", "canonical", "frame_id of the published AvatarModel")
        self.diagnostics = Diagnostics(self)
        self.saved: dict[tuple[str, int], Path] = {}
        avatar_type = get_message("cha_msgs/AvatarModel")
        if self.load_path:
            self.publisher = self.create_publisher(avatar_type, "avatar", LATCHED)
            self.publish_file(self.load_path)
        if self.save_dir:
            self.create_subscription(avatar_type, "avatar", guarded(self.diagnostics, "avatar", self.on_avatar),
                                     LATCHED)
        if not self.load_path and not self.save_dir:
            self.diagnostics.warn("neither `load` nor `save_dir` is set: nothing to do")

    def publish_file(self, path: str) -> None:
        try:
            if Path(path).is_file() and not zipfile.is_zipfile(path):
                raise ValueError("not a complete .npz (zip) archive: truncated, or another format")
            avatar = load_avatar(path)
        except AVATAR_FILE_ERRORS as error:
            self.diagnostics.drop("avatar file", f"cannot load {path}: {type(error).__name__}: {error}")
            return
        self.publisher.publish(avatar_to_msg(avatar, self.get_clock().now().to_msg(), self.frame_id))
        self.get_logger().info(f"published avatar {avatar.avatar_id!r} v{avatar.version} from {path} "
                               f"({len(avatar.body.vertices)} body vertices, {len(avatar.garments)} garments)")
        self.diagnostics.ok("published", avatar_id=avatar.avatar_id, version=avatar.version, file=path)

    def on_avatar(self, msg) -> None:
        key = (msg.avatar_id, int(msg.version))
        if key in self.saved:
            return
        avatar = avatar_from_msg(msg)
        path = Path(self.save_dir) / avatar_file_name(*key)
        try:
            save_avatar(avatar, path)
        except OSError as error:
            self.diagnostics.drop("avatar", f"cannot save to {path}: {error}")
            return
        self.saved[key] = path
        self.get_logger().info(f"saved avatar {key[0]!r} v{key[1]} to {path}")
        self.diagnostics.ok("saved", saved=len(self.saved), last_file=str(path))


def main(argv: list[str] | None = None) -> int:
    return run_node(AvatarStore, argv)


if __name__ == "__main__":
    sys.exit(main())
