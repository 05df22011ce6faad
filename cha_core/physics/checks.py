"""Input checks shared by the energies, the solver and the metrics (kaolin style: fail early,
name the input)."""
from __future__ import annotations

import numpy as np
import torch


def check_finite(name: str, value: torch.Tensor | np.ndarray) -> None:
    """Raise ValueError naming `name` when `value` holds NaN or inf."""
    finite = torch.isfinite(value).all() if isinstance(value, torch.Tensor) else np.isfinite(value).all()
    if not bool(finite):
        raise ValueError(f"{name} contains NaN or inf")


def check_positions(name: str, value: torch.Tensor, vertex_count: int) -> None:
    """Positions must be a finite (B, V, 3) floating tensor with V = vertex_count."""
    if not isinstance(value, torch.Tensor) or not value.is_floating_point():
        raise ValueError(f"{name} must be a floating torch tensor, got {type(value).__name__}")
    if value.ndim != 3 or value.shape[1] != vertex_count or value.shape[2] != 3:
        raise ValueError(f"{name} must have shape (B, {vertex_count}, 3), got {tuple(value.shape)}")
    check_finite(name, value)


def check_batch_scalar(name: str, value: torch.Tensor, batch: int) -> None:
    """Per-batch parameters must be finite with shape (B,) or (1,)."""
    if value.ndim != 1 or value.shape[0] not in (1, batch):
        raise ValueError(f"{name} must have shape ({batch},) or (1,), got {tuple(value.shape)}")
    check_finite(name, value)
