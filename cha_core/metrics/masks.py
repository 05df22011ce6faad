"""Reference masks of real footage for scoring overlays: chroma-key person masks, colour-cluster garments.

chroma_key_mask: a generic green-screen key in HSV (hue band around green, minimum saturation and
value), cleaned by a morphological opening and closing, the largest connected component kept and
its holes filled. Nothing in it is tuned to one clip: the thresholds are the usual keying ones.

garment_masks: k-means on the person's pixels described by CIE Lab colour (lightness at half
weight: shading changes it across one garment) and the image row (garments are compact and
stacked; one person height spans `row_weight` x 100 Lab units); the two clusters with the
most pixels are the garments (skin, hair and shoes cover less of a clothed person), the one
whose pixels lie higher in the image is the top, the other the bottom. Each garment mask is
cleaned like the person mask, keeping every component of at least a fifth of the largest
(two trouser legs apart), without hole filling. When the largest cluster spans more than
max_single_span of the person's height (a top and a bottom of similar colour, seen from the
side), it is split in two stacked clusters instead.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage


def _check_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    return image


def largest_component(mask: np.ndarray, keep_fraction: float = 1.0) -> np.ndarray:
    """(H, W) bool: the largest 8-connected component of a bool mask, and every other component
    with at least keep_fraction of its pixels (empty stays empty)."""
    labels, count = ndimage.label(mask, structure=np.ones((3, 3)))
    if count == 0:
        return np.zeros_like(mask, bool)
    sizes = np.bincount(labels.ravel())[1:]
    kept = np.flatnonzero(sizes >= keep_fraction * sizes.max()) + 1
    return np.isin(labels, kept)


def chroma_key_mask(image: np.ndarray, hue_deg: tuple[float, float] = (70.0, 170.0), min_saturation: float = 0.2,
                    min_value: float = 0.15, cleanup_px: int = 1) -> np.ndarray:
    """(H, W) bool person (foreground) mask of an RGB image shot in front of a green screen.

    A pixel is screen when its hue lies in hue_deg (degrees, green is 120), its saturation is at
    least min_saturation and its value at least min_value (dark or grey pixels are never screen).
    """
    import cv2

    image = _check_rgb(image)
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV_FULL).astype(np.float64)
    hue = hsv[..., 0] * 360.0 / 256.0
    saturation, value = hsv[..., 1] / 255.0, hsv[..., 2] / 255.0
    screen = (hue >= hue_deg[0]) & (hue <= hue_deg[1]) & (saturation >= min_saturation) & (value >= min_value)
    person = ~screen
    if cleanup_px > 0:
        structure = np.ones((2 * cleanup_px + 1,) * 2, bool)
        person = ndimage.binary_closing(ndimage.binary_opening(person, structure), structure)
    return ndimage.binary_fill_holes(largest_component(person))


def _kmeans(features: np.ndarray, clusters: int, seed: int) -> np.ndarray:
    """(N,) cluster index of each (N, D) float32 feature row (OpenCV k-means++, 3 attempts)."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.5)
    cv2.setRNGSeed(seed)
    _, assignment, _ = cv2.kmeans(np.ascontiguousarray(features), clusters, None, criteria, 3, cv2.KMEANS_PP_CENTERS)
    return assignment.ravel()


def garment_masks(image: np.ndarray, person: np.ndarray, clusters: int = 3, row_weight: float = 0.4,
                  max_single_span: float = 0.75, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(top, bottom) (H, W) bool masks inside a person mask by colour clustering (module docstring)."""
    import cv2

    image = _check_rgb(image)
    person = np.asarray(person, bool)
    if person.shape != image.shape[:2]:
        raise ValueError(f"person mask {person.shape} does not match the image {image.shape[:2]}")
    if np.count_nonzero(person) < 4 * clusters:
        raise ValueError("the person mask has too few pixels to cluster")
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32)[person]
    rows = np.nonzero(person)[0]
    height = max(float(np.ptp(rows)), 1.0)
    features = np.concatenate([lab * np.array([0.5, 1.0, 1.0], np.float32),
                               (100.0 * row_weight * rows / height).astype(np.float32)[:, None]], 1)
    assignment = _kmeans(features, clusters, seed)
    largest = np.argsort(np.bincount(assignment, minlength=clusters))[::-1][:2]
    spanned = float(np.subtract(*np.percentile(rows[assignment == largest[0]], [98, 2]))) / height
    if spanned > max_single_span:
        # Top and bottom of similar colour fell into one cluster: split it into two stacked parts.
        inside = assignment == largest[0]
        stacked = features[inside] * np.array([1.0, 1.0, 1.0, 2.0], np.float32)
        assignment = np.full(len(rows), -1)
        assignment[inside] = _kmeans(stacked, 2, seed)
        largest = np.array([0, 1])
    mean_rows = [rows[assignment == cluster].mean() for cluster in largest]
    masks = []
    for cluster in (largest[int(np.argmin(mean_rows))], largest[int(np.argmax(mean_rows))]):
        mask = np.zeros(person.shape, bool)
        mask[person] = assignment == cluster
        masks.append(largest_component(ndimage.binary_closing(ndimage.binary_opening(mask, np.ones((3, 3), bool)),
                                                                  np.ones((5, 5), bool)) & person, 0.2))
    return masks[0], masks[1]


def mask_iou(predicted: np.ndarray, reference: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1 when both are empty)."""
    predicted, reference = np.asarray(predicted, bool), np.asarray(reference, bool)
    if predicted.shape != reference.shape:
        raise ValueError(f"masks differ in shape: {predicted.shape} vs {reference.shape}")
    union = np.count_nonzero(predicted | reference)
    return 1.0 if union == 0 else np.count_nonzero(predicted & reference) / union
