"""Silhouette and keypoint residuals of a projected body, with Jacobians (numpy, float64).

A SilhouetteTarget holds one image's person mask as what the residuals need: the distance
transform outside the mask (pixels to the nearest person pixel, 0 inside), its gradient, and a
fixed sample of contour pixels. For body points X (M, 3) in the camera frame with Jacobians
dX/dp (M, 3, P) with respect to any P parameters:

- inside residuals (M,): distance_outside(project(X)) / sigma (zero for points inside the mask);
- coverage residuals (C,): distance from each contour sample to the nearest projected point
  / sigma (the mask is covered by the body);
- keypoint residuals (2K,): weighted pixel offsets of projected keypoints from observed ones / sigma.

Each returns (residuals, (rows, P) Jacobian). The shape estimate (cha_core.hps.shape) and the
per-frame pose refinement (cha_core.hps.refine) stack them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

MIN_DEPTH_M = 1e-2
"""Depths below this are clamped (points behind the camera land far away instead of NaN)."""


@dataclass
class SilhouetteTarget:
    """A person mask prepared for the silhouette residuals.

    intrinsics (3, 3) K; distance_outside (H, W) pixels; gradient (2, H, W) d/du, d/dv of it;
    contour (C, 2) (u, v) contour pixels; mask (H, W) bool.
    """

    intrinsics: np.ndarray
    distance_outside: np.ndarray
    gradient: np.ndarray
    contour: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_mask(cls, mask: np.ndarray, intrinsics: np.ndarray, contour_samples: int = 400,
                  threshold: float = 0.5, seed: int = 0) -> "SilhouetteTarget":
        """From an (H, W) bool mask or probability map (> threshold is the person)."""
        mask = np.asarray(mask)
        if mask.ndim != 2 or min(mask.shape) < 8:
            raise ValueError(f"mask must be (H, W) with both sides >= 8, got {mask.shape}")
        person = mask if mask.dtype == bool else mask > threshold
        intrinsics = np.asarray(intrinsics, np.float64)
        if intrinsics.shape != (3, 3) or intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
            raise ValueError("intrinsics must be a (3, 3) K with positive focal lengths")
        distance = ndimage.distance_transform_edt(~person).astype(np.float64)
        gradient_v, gradient_u = np.gradient(distance)
        rng = np.random.default_rng(seed)
        return cls(intrinsics, distance, np.stack([gradient_u, gradient_v]),
                   mask_contour(person, contour_samples, rng), person)


def mask_contour(mask: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(<= count, 2) (u, v) pixels on the boundary of a bool mask (person pixels with an outside 4-neighbour)."""
    boundary = mask & ~ndimage.binary_erosion(mask)
    v, u = np.nonzero(boundary)
    if len(u) == 0:
        raise ValueError("the person mask is empty")
    pick = rng.choice(len(u), size=min(count, len(u)), replace=False)
    return np.stack([u[pick], v[pick]], 1).astype(np.float64)


def bilinear(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(N,) values of an (H, W) image at (N, 2) (u, v) pixels, clamped to the border."""
    height, width = image.shape
    u = np.clip(pixels[:, 0], 0.0, width - 1.001)
    v = np.clip(pixels[:, 1], 0.0, height - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv


def project(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) of camera-frame points (M, 3) and d pixel / d point (M, 2, 3)."""
    fx, skew, cx = intrinsics[0]
    fy, cy = intrinsics[1, 1], intrinsics[1, 2]
    x, y = points[:, 0], points[:, 1]
    z = np.maximum(points[:, 2], MIN_DEPTH_M)
    pixels = np.stack([(fx * x + skew * y) / z + cx, fy * y / z + cy], 1)
    jacobian = np.zeros((len(points), 2, 3))
    jacobian[:, 0, 0] = fx / z
    jacobian[:, 0, 1] = skew / z
    jacobian[:, 0, 2] = -(fx * x + skew * y) / z ** 2
    jacobian[:, 1, 1] = fy / z
    jacobian[:, 1, 2] = -fy * y / z ** 2
    return pixels, jacobian


def inside_residuals(points: np.ndarray, point_jacobian: np.ndarray, target: SilhouetteTarget,
                     sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Outside-the-mask distances of projected points / sigma_px: ((M,), (M, P))."""
    pixels, pixel_jacobian = project(points, target.intrinsics)
    values = bilinear(target.distance_outside, pixels)
    slope = np.stack([bilinear(target.gradient[0], pixels), bilinear(target.gradient[1], pixels)], 1)
    jacobian = np.einsum("ma,mab,mbp->mp", slope, pixel_jacobian, point_jacobian)
    return values / sigma_px, jacobian / sigma_px


def coverage_residuals(points: np.ndarray, point_jacobian: np.ndarray, target: SilhouetteTarget,
                       sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Contour-sample to nearest projected point distances / sigma_px: ((C,), (C, P))."""
    pixels, pixel_jacobian = project(points, target.intrinsics)
    distance, nearest = cKDTree(pixels).query(target.contour)
    direction = (pixels[nearest] - target.contour) / np.maximum(distance, 1e-9)[:, None]
    jacobian = np.einsum("ca,cab,cbp->cp", direction, pixel_jacobian[nearest], point_jacobian[nearest])
    return distance / sigma_px, jacobian / sigma_px


def keypoint_residuals(points: np.ndarray, point_jacobian: np.ndarray, observed: np.ndarray, weights: np.ndarray,
                       intrinsics: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted pixel offsets of projected keypoints (K, 3) from observed (K, 2) / sigma_px: ((2K,), (2K, P))."""
    pixels, pixel_jacobian = project(points, intrinsics)
    scale = (np.asarray(weights, np.float64) / sigma_px)[:, None]
    residuals = (pixels - observed) * scale
    jacobian = np.einsum("kab,kbp->kap", pixel_jacobian, point_jacobian) * scale[:, :, None]
    return residuals.ravel(), jacobian.reshape(-1, point_jacobian.shape[-1])


def soft_l1_cost(residuals: np.ndarray) -> float:
    """sum 2 (sqrt(1 + r^2) - 1): quadratic for small residuals, linear for outliers."""
    return float(2.0 * (np.sqrt(1.0 + residuals ** 2) - 1.0).sum())


def robust_gauss_newton(evaluate, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray, iterations: int,
                        damping: float = 1e-3) -> tuple[np.ndarray, float]:
    """Minimise soft_l1_cost(r(x)) within box bounds by damped, iteratively reweighted Gauss-Newton.

    evaluate(x) -> (residuals (R,), Jacobian (R, P)); x0, lower, upper (P,). Steps are clipped to
    the box; a step that raises the cost is retried with 10x the damping. The normal matrix is
    P x P, so the cost per iteration is one evaluation and a P x P solve. Returns (x, cost).
    """
    x = np.clip(np.asarray(x0, np.float64), lower, upper)
    residuals, jacobian = evaluate(x)
    cost = soft_l1_cost(residuals)
    for _ in range(iterations):
        weights = 1.0 / np.sqrt(1.0 + residuals ** 2)
        weighted = jacobian * weights[:, None]
        normal = np.einsum("ri,rj->ij", weighted, jacobian)
        gradient = weighted.T @ residuals
        diagonal = np.diag(np.maximum(np.diagonal(normal), 1e-9))
        while True:
            candidate = np.clip(x - np.linalg.solve(normal + damping * diagonal, gradient), lower, upper)
            candidate_residuals, candidate_jacobian = evaluate(candidate)
            candidate_cost = soft_l1_cost(candidate_residuals)
            if candidate_cost < cost or damping > 1e6:
                break
            damping *= 10.0
        if candidate_cost >= cost:
            break
        improvement = (cost - candidate_cost) / max(cost, 1e-12)
        x, residuals, jacobian, cost = candidate, candidate_residuals, candidate_jacobian, candidate_cost
        damping = max(damping / 3.0, 1e-9)
        if improvement < 1e-5:
            break
    return x, cost
