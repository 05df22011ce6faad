"""ε_g: Chamfer distance between a garment and its ground truth."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from cha_core.physics.checks import check_finite


def chamfer_distance(points: np.ndarray, reference: np.ndarray) -> float:
    """Symmetric Chamfer distance in the points' units (metres for garment states):

        ε_g = ½ (mean_p min_q ‖p − q‖ + mean_q min_p ‖q − p‖)

    over the vertex sets points (P, 3) and reference (Q, 3) (unsquared distances; the mean of
    the two directed means, as in the ICON/ECON evaluators but without their ×100).
    """
    points = np.asarray(points, np.float64)
    reference = np.asarray(reference, np.float64)
    for name, value in (("points", points), ("reference", reference)):
        if value.ndim != 2 or value.shape[1] != 3 or len(value) == 0:
            raise ValueError(f"{name} must have shape (N, 3) with N > 0, got {value.shape}")
        check_finite(name, value)
    forward = cKDTree(reference).query(points)[0].mean()
    backward = cKDTree(points).query(reference)[0].mean()
    return float(0.5 * (forward + backward))
