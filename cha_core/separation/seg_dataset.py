"""A `cha data seg` set loaded for training (images, label maps, subjects) and its split by subject."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cha_core.data import storage


@dataclass
class SegImages:
    """All images of a seg set: rgb (N, H, W, 3) uint8, labels (N, H, W) uint8, subject (N,) int."""

    rgb: np.ndarray
    labels: np.ndarray
    subject: np.ndarray
    index: dict = field(default_factory=dict)

    def select(self, keep: np.ndarray) -> "SegImages":
        return SegImages(self.rgb[keep], self.labels[keep], self.subject[keep], self.index)


def load_seg_images(directory: str | Path, progress: bool = False) -> SegImages:
    """Every (pose, view) image of a `cha data seg` set directory, in memory."""
    directory = Path(directory)
    index = storage.read_index(directory, "seg")
    rgb, labels, subject = [], [], []
    for number, entry in enumerate(tqdm(index["items"], desc="load seg", unit="subject", disable=not progress)):
        arrays = storage.read_npz(directory / entry["file"])
        images = arrays["rgb"].reshape(-1, *arrays["rgb"].shape[-3:])
        rgb.append(images)
        labels.append(arrays["labels"].reshape(-1, *arrays["labels"].shape[-2:]))
        subject.append(np.full(len(images), number, np.int64))
    if not rgb:
        raise ValueError(f"{directory} holds no subjects")
    return SegImages(np.concatenate(rgb), np.concatenate(labels), np.concatenate(subject), index)


def split_by_subject(images: SegImages, validation_subjects: int) -> tuple[SegImages, SegImages | None]:
    """(train, validation): the last `validation_subjects` subjects are held out."""
    subjects = np.unique(images.subject)
    if validation_subjects <= 0:
        return images, None
    if validation_subjects >= len(subjects):
        raise ValueError(f"cannot hold out {validation_subjects} of {len(subjects)} subjects")
    held_out = np.isin(images.subject, subjects[-validation_subjects:])
    return images.select(~held_out), images.select(held_out)
