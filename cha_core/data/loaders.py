"""Readers of the generated sets for the training issues (torch Dataset-like: __len__, __getitem__).

Items are dicts of numpy arrays (see cha_core.data.sets for the keys) plus "meta", the
item's index entry. They work with torch.utils.data.DataLoader as map-style datasets.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cha_core.avatar.model import Avatar, load_avatar
from cha_core.data import storage


class _IndexedSet:
    set_name = ""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.index = storage.read_index(self.directory, self.set_name)
        self.entries = self.index["items"]
        self._cached: tuple[int, dict[str, np.ndarray]] | None = None

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, item: int) -> dict:
        """One file's arrays plus its index entry under "meta"."""
        self._check(item)
        return {**self._arrays(item), "meta": self.entries[item]}

    def _check(self, item: int) -> None:
        if not 0 <= item < len(self):
            raise IndexError(f"item {item} outside a set of {len(self)}")

    def _arrays(self, item: int) -> dict[str, np.ndarray]:
        """Decompressed arrays of one file, keeping the last one (consecutive views share it)."""
        if self._cached is None or self._cached[0] != item:
            self._cached = (item, storage.read_npz(self.directory / self.entries[item]["file"]))
        return self._cached[1]


class ReconDataset(_IndexedSet):
    """One item per subject: canonical clothed mesh with labels, posed meshes, SMPL-X,
    cameras and all image channels (P poses x N views)."""

    set_name = "recon"


class SegDataset(_IndexedSet):
    """One item per image (subject, pose, view): rgb (H, W, 3) uint8, labels (H, W) uint8,
    mask (H, W) bool, visibility (V,) bool with vertex_labels (V,), the camera
    (intrinsics, rotation, translation) and the pose's SMPL-X parameters."""

    set_name = "seg"

    def __init__(self, directory: str | Path):
        super().__init__(directory)
        config = self.index["config"]
        self.views, self.poses = int(config["views"]), int(config["poses"]) + 1

    def __len__(self) -> int:
        return len(self.entries) * self.poses * self.views

    def __getitem__(self, item: int) -> dict:
        self._check(item)
        subject, rest = divmod(item, self.poses * self.views)
        pose, view = divmod(rest, self.views)
        arrays = self._arrays(subject)
        sample = {key: arrays[key][pose, view] for key in (
            "rgb", "labels", "mask", "visibility", "camera_intrinsics", "camera_rotation", "camera_translation")}
        sample |= {key: arrays[key][pose] for key in ("smplx_global_orient", "smplx_body_pose", "smplx_transl")}
        sample |= {"vertex_labels": arrays["vertex_labels"], "part_counts": arrays["part_counts"],
                   "meta": {**self.entries[subject], "pose": pose, "view": view}}
        return sample


class DynamicsDataset(_IndexedSet):
    """One item per sequence: posed body vertices (T, N_body, 3), garment rest mesh, material,
    SMPL-X motion, fps (and garment_simulated when a simulator was plugged in)."""

    set_name = "dynamics"

    def avatar(self, item: int) -> Avatar:
        """The sequence's avatar (body + the garment, canonical rest state, skin weights)."""
        return load_avatar(self.directory / self.entries[item]["avatar"])
