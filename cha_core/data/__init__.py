"""Synthetic data engine: clothed subjects, the recon / seg / dynamics sets, their loaders.

- `subjects`: make_subject(seed) -> Subject (phenotype, outfit, materials, appearance, labels).
- `frames`: poses from motion clips, orbit cameras, rendered channels of a subject.
- `sets`: generate_frame_set("recon" | "seg", ...), generate_dynamics(...), Simulator plug point.
- `loaders`: ReconDataset, SegDataset, DynamicsDataset.
- `preview`: contact sheet PNG.  `cli`: `cha data recon|seg|dynamics|preview`.
"""
from cha_core.data.loaders import DynamicsDataset, ReconDataset, SegDataset
from cha_core.data.sets import (DynamicsConfig, FrameSetConfig, SetReport, Simulator, generate_dynamics,
                                generate_frame_set, item_seed)
from cha_core.data.subjects import Subject, SubjectConfig, make_subject

__all__ = ["DynamicsConfig", "DynamicsDataset", "FrameSetConfig", "ReconDataset", "SegDataset", "SetReport",
           "Simulator", "Subject", "SubjectConfig", "generate_dynamics", "generate_frame_set", "item_seed",
           "make_subject"]
