"""avatar_store node: loads a saved avatar and publishes it latched on `avatar`, saves every
new avatar (id, version) seen on `avatar` to a folder, and applies clothing edits.

Topics: pub `avatar` (cha_msgs/AvatarModel, LATCHED) when `load` is set or `edits` is on;
sub `avatar` (LATCHED) when `save_dir` is set or `edits` is on (the avatar to edit);
sub `avatar_edit` (std_msgs/String) when `edits` is on: one JSON (or YAML) edit command, e.g.
{"op": "material", "garment": "tshirt", "preset": "denim"},
{"op": "resize", "garment": "pants", "looser_m": 0.01, "longer_m": 0.05} or
{"op": "swap", "garment": "dress", "from": "other_avatar_v1.npz"}
(cha_core.editing.operations.apply_edit). The edited avatar (version + 1) is published latched on
`avatar` (and saved, with `save_dir`); a bad command is logged, reported on /diagnostics and
ignored. A command is a flat mapping of strings and numbers of at most MAX_EDIT_CHARS
characters, without YAML aliases (no YAML bombs) or deep nesting.

Avatar files lie in the store directory `store_dir` (`load` and `save_dir` must lie in it when
it is set; by default it is `save_dir`, else the folder of `load`): a swap's `from` is a file
name (or path) relative to it, and one that leaves it (`..`, an absolute path elsewhere, a
symlink out) is refused. Saved file names keep only [A-Za-z0-9_.-] of the avatar id.
"""
from __future__ import annotations

import re
import sys
import zipfile
from pathlib import Path

import yaml
from rclpy.node import Node

from cha_core.avatar import Avatar, load_avatar, save_avatar
from cha_ros.conversions import avatar_from_msg, avatar_to_msg, get_message
from cha_ros.node_tools import LATCHED, Diagnostics, declare, guarded, run_node

MAX_EDIT_CHARS = 10_000
MAX_EDIT_NESTING = 4
AVATAR_FILE_ERRORS = (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError)
"""What a missing, truncated or foreign .npz file raises from load_avatar."""


def read_avatar_file(path: str | Path) -> Avatar:
    """load_avatar, with every way a file can be bad turned into ValueError('cannot load PATH: ...')."""
    try:
        if Path(path).is_file() and not zipfile.is_zipfile(path):
            raise ValueError("not a complete .npz (zip) archive: truncated, or another format")
        return load_avatar(path)
    except AVATAR_FILE_ERRORS as error:
        raise ValueError(f"cannot load {path}: {type(error).__name__}: {error}") from error


def avatar_file_name(avatar_id: str, version: int) -> str:
    """`<avatar_id>_v<version>.npz` with characters outside [A-Za-z0-9_.-] replaced by '_'."""
    safe_id = re.sub(r"[^A-Za-z0-9_.-]", "_", avatar_id) or "avatar"
    return f"{safe_id}_v{version}.npz"


class EditCommandLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses aliases: an edit command never needs them, and a YAML bomb
    (billion laughs) is made of them."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in an edit command",
                                              self.peek_event().start_mark)
        return super().compose_node(parent, index)


def parse_edit_command(text: str) -> dict:
    """The edit command in a JSON/YAML string as a dict of strings and numbers; ValueError when it
    is longer than MAX_EDIT_CHARS, nests brackets deeper than MAX_EDIT_NESTING, is not JSON/YAML,
    not a flat mapping, or uses aliases."""
    if len(text) > MAX_EDIT_CHARS:
        raise ValueError(f"edit command has {len(text)} characters, more than {MAX_EDIT_CHARS}")
    # PyYAML takes time quadratic in the nesting depth (0.5 s at 600 levels): refuse deep nesting first.
    depth = deepest = 0
    for character in text:
        depth += (character in "[{") - (character in "]}")
        deepest = max(deepest, depth)
    if deepest > MAX_EDIT_NESTING:
        raise ValueError(f"edit command is not JSON/YAML of a flat mapping: brackets nested {deepest} deep")
    try:
        command = yaml.load(text, Loader=EditCommandLoader)
    except (yaml.YAMLError, RecursionError) as error:
        raise ValueError(f"edit command is not JSON/YAML: {str(error)[:200]}") from error
    if not isinstance(command, dict):
        raise ValueError(f"edit command must be a mapping like {{\"op\": \"material\", ...}}, got {text[:80]!r}")
    bad = [key for key, value in command.items()
           if not isinstance(key, str) or not isinstance(value, (str, int, float, type(None)))]
    if bad:
        raise ValueError(f"edit command values must be strings or numbers; {len(bad)} entries are not "
                         f"(keys {[str(key)[:40] for key in bad[:5]]})")
    return command


def confined_path(store_dir: Path | None, path: str | Path) -> Path:
    """`path` (relative to store_dir, or absolute), resolved; ValueError unless it lies inside store_dir."""
    if store_dir is None:
        raise ValueError(f"no store directory (set `store_dir`, `save_dir` or `load`) to read {str(path)[:200]!r} from")
    root = store_dir.resolve()
    resolved = (root / path).resolve()
    if not resolved.is_relative_to(root):
        raise ValueError(f"{str(path)[:200]!r} is outside the store directory {root}")
    return resolved


class AvatarStore(Node):
    def __init__(self, **node_options):
        super().__init__("avatar_store", **node_options)
        self.load_path = declare(self, "load", "", "saved avatar .npz to publish latched on `avatar` "
                                                    "at start ('' = publish nothing)")
        self.save_dir = declare(self, "save_dir", "", "folder to save each new avatar id/version "
                                                      "from `avatar` into ('' = do not save)")
        self.edits = declare(self, "edits", True, "apply the edit commands on `avatar_edit` to the current "
                                                  "avatar and publish the result on `avatar`")
        self.frame_id = declare(self, "frame_id", "canonical", "frame_id of the published AvatarModel")
        store_dir = declare(self, "store_dir", "", "folder the avatar files lie in: swap edits read from it, `load` "
                                                   "and `save_dir` must lie in it ('' = save_dir, else the folder "
                                                   "of load, unchecked)")
        for path in (self.load_path, self.save_dir) if store_dir else ():
            if path:
                confined_path(Path(store_dir), Path(path).absolute())
        store_dir = store_dir or self.save_dir or (str(Path(self.load_path).parent) if self.load_path else "")
        self.store_dir = Path(store_dir) if store_dir else None
        self.diagnostics = Diagnostics(self)
        self.saved: dict[tuple[str, int], Path] = {}
        self.current: Avatar | None = None
        self.edits_applied = 0
        avatar_type = get_message("cha_msgs/AvatarModel")
        if self.load_path or self.edits:
            self.publisher = self.create_publisher(avatar_type, "avatar", LATCHED)
        if self.save_dir or self.edits:
            self.create_subscription(avatar_type, "avatar", guarded(self.diagnostics, "avatar", self.on_avatar),
                                     LATCHED)
        if self.edits:
            self.create_subscription(get_message("std_msgs/String"), "avatar_edit",
                                     guarded(self.diagnostics, "edit", self.on_edit), 10)
        if self.load_path:
            self.publish_file(self.load_path)
        if not self.load_path and not self.save_dir and not self.edits:
            self.diagnostics.warn("neither `load`, `save_dir` nor `edits` is set: nothing to do")

    def publish_avatar(self, avatar: Avatar) -> None:
        self.current = avatar
        self.publisher.publish(avatar_to_msg(avatar, self.get_clock().now().to_msg(), self.frame_id))

    def publish_file(self, path: str) -> None:
        try:
            avatar = read_avatar_file(path)
        except ValueError as error:
            self.diagnostics.drop("avatar file", str(error))
            return
        self.publish_avatar(avatar)
        self.get_logger().info(f"published avatar {avatar.avatar_id!r} v{avatar.version} from {path} "
                               f"({len(avatar.body.vertices)} body vertices, {len(avatar.garments)} garments)")
        self.diagnostics.ok("published", avatar_id=avatar.avatar_id, version=avatar.version, file=path)

    def on_avatar(self, msg) -> None:
        key = (msg.avatar_id, int(msg.version))
        current = None if self.current is None else (self.current.avatar_id, int(self.current.version))
        if key == current and (not self.save_dir or key in self.saved):
            return
        avatar = avatar_from_msg(msg)
        self.current = avatar
        if not self.save_dir or key in self.saved:
            return
        path = confined_path(self.store_dir, Path(self.save_dir).absolute() / avatar_file_name(*key))
        try:
            save_avatar(avatar, path)
        except OSError as error:
            self.diagnostics.drop("avatar", f"cannot save to {path}: {error}")
            return
        self.saved[key] = path
        self.get_logger().info(f"saved avatar {key[0]!r} v{key[1]} to {path}")
        self.diagnostics.ok("saved", saved=len(self.saved), last_file=str(path))

    def on_edit(self, msg) -> None:
        from cha_core.editing.operations import apply_edit

        command = parse_edit_command(msg.data)
        if self.current is None:
            raise ValueError("no avatar to edit yet (set `load`, or publish one on `avatar`)")
        edited = apply_edit(self.current, command,
                            load_source=lambda path: read_avatar_file(confined_path(self.store_dir, path)))
        self.publish_avatar(edited)
        self.edits_applied += 1
        self.get_logger().info(f"edit {command.get('op')} on {command.get('garment')!r}: published avatar "
                               f"{edited.avatar_id!r} v{edited.version}")
        self.diagnostics.ok("edited", edits=self.edits_applied, avatar_id=edited.avatar_id,
                            version=edited.version)


def main(argv: list[str] | None = None) -> int:
    return run_node(AvatarStore, argv)


if __name__ == "__main__":
    sys.exit(main())
