"""Similarity alignment (Umeyama): Procrustes-aligned joint errors and rigid fits."""
from __future__ import annotations

import numpy as np


def similarity_transform(source: np.ndarray, target: np.ndarray,
                         weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity (scale, R (3, 3), t (3,)) with target ≈ scale R source + t.

    source, target: (N, 3), N >= 3 non-collinear points; weights (N,) >= 0 or None.
    """
    source = np.asarray(source, np.float64)
    target = np.asarray(target, np.float64)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, np.float64)
    total = w.sum()
    if total <= 1e-12:
        raise ValueError("similarity_transform needs positive total weight")
    mu_s = (w[:, None] * source).sum(0) / total
    mu_t = (w[:, None] * target).sum(0) / total
    s0, t0 = source - mu_s, target - mu_t
    covariance = (w[:, None] * t0).T @ s0 / total
    u, sigma, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(u @ vt)) or 1.0
    d = np.array([1.0, 1.0, sign])
    rotation = u @ np.diag(d) @ vt
    variance = (w * (s0 ** 2).sum(1)).sum() / total
    scale = float((sigma * d).sum() / max(variance, 1e-12))
    return scale, rotation, mu_t - scale * rotation @ mu_s


def similarity_align(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """points (..., 3) mapped by the similarity that best fits reference (..., 3), all points together."""
    scale, rotation, translation = similarity_transform(points.reshape(-1, 3), reference.reshape(-1, 3))
    return (scale * points.reshape(-1, 3) @ rotation.T + translation).reshape(points.shape)
