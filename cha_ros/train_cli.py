"""`cha train NAME`: training commands of the networks the method needs (trained here, on data this
project generates)."""
from __future__ import annotations

from pathlib import Path

from cha_ros.cli import dispatch

TRAINERS: dict[str, tuple[str, str]] = {
    "dynamics": ("cha_ros.train_dynamics_cli", "dual-layer KNN graph cloth network, physics self-supervision"),
    "recon": ("cha_ros.train_recon_cli", "normal network + multi-frame implicit SDF of the canonical avatar"),
    "seg": ("cha_ros.train_seg_cli", "2D clothing segmentation U-Net on the seg set's renders"),
}


def main(argv: list[str]) -> int:
    return dispatch(TRAINERS, argv, "cha train NAME [options]")


def resume_state(checkpoint: Path) -> dict | None:
    """The training state saved in `checkpoint` to resume from, or None (and why) when it is missing."""
    if not checkpoint.exists():
        print(f"no checkpoint to resume at {checkpoint}")
        return None
    import torch

    return torch.load(checkpoint, map_location="cpu", weights_only=False)
