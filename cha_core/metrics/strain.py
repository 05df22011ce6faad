"""Strain statistics of a garment state against its rest shape."""
from __future__ import annotations

import numpy as np
import torch

from cha_core.physics.checks import check_finite
from cha_core.physics.strain import deformation_gradient
from cha_core.physics.topology import ClothTopology


def principal_stretch(positions: np.ndarray | torch.Tensor, topology: ClothTopology) -> np.ndarray:
    """(F',) largest principal stretch − 1 per non-degenerate triangle (0 at rest, 0.1 = 10 %
    stretched): the square root of the largest eigenvalue of FᵀF, minus one."""
    x = torch.as_tensor(np.asarray(positions, np.float64) if not isinstance(positions, torch.Tensor)
                        else positions.double())
    check_finite("positions", x)
    if tuple(x.shape) != (topology.vertex_count, 3):
        raise ValueError(f"positions must have shape ({topology.vertex_count}, 3), got {tuple(x.shape)}")
    topology = topology.to(torch.float64)
    active = topology.rest_area > 0
    gradient = deformation_gradient(x[topology.faces[active]], topology.dm_inverse[active])
    right_cauchy_green = gradient.transpose(-1, -2) @ gradient
    largest = torch.linalg.eigvalsh(right_cauchy_green)[:, -1].clamp(min=0.0)
    return (torch.sqrt(largest) - 1.0).numpy()


def strain_percentiles(positions: np.ndarray | torch.Tensor, topology: ClothTopology,
                       percentiles: tuple[float, ...] = (50.0, 90.0, 99.0, 100.0)) -> dict[float, float]:
    """{percentile: principal stretch − 1} over the triangles (unweighted), e.g. {99: 0.05}
    means 1 % of triangles are stretched by more than 5 %."""
    stretch = principal_stretch(positions, topology)
    return {float(q): float(np.percentile(stretch, q)) for q in percentiles}
